"""Evaluation episodes: every evaluation keeps each episode's return and length (and, on
a HalfCheetah body, its share of steps upside down) as the run evaluates; runs trained
before that get their final evaluation's episodes from `mddpg db backfill`, marked with
the CPU that re-simulated them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mddpg_cli import runner as training
from mddpg_cli.cli import app
from mddpg_cli.cost import cpu
from mddpg_cli.store import Store
from tests.conftest import connected, tiny_config

cli = CliRunner()


def _trained(db: Path, env: str, **settings: object) -> int:
    config = tiny_config(algo="ddpg", env=env, **settings)
    run_id, _ = training.execute(config, str(db))
    return run_id


def test_each_evaluation_episode_is_kept_with_the_evaluation_it_belongs_to(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    run_id = _trained(db, "Pendulum-v1", steps=400, eval_every=200, eval_episodes=3)
    store = Store(str(db))
    episodes = store.eval_episodes(run_id)
    for evaluation in store.evaluations(run_id):
        mine = [e for e in episodes if e.evaluation == evaluation.index]
        assert [e.episode for e in mine] == [0, 1, 2]
        assert np.mean([e.episode_return for e in mine]) == pytest.approx(evaluation.mean_return)
        assert {e.length for e in mine} == {200}  # Pendulum's own time limit
    assert {(e.upside_down, e.backfill_cpu) for e in episodes} == {(None, None)}


def test_a_halfcheetah_evaluation_records_the_share_of_steps_on_its_back(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    run_id = _trained(db, "HalfCheetah-v5", steps=300, eval_episodes=2)
    (first, second) = Store(str(db)).eval_episodes(run_id)
    for episode in (first, second):
        assert episode.length == 1000
        assert episode.upside_down is not None and 0.0 <= episode.upside_down <= 1.0
        assert (episode.upside_down * 1000) == pytest.approx(round(episode.upside_down * 1000))


def _forget_episodes(db: Path) -> None:
    """The database as a run trained before revision 3 left it: no evaluation episodes."""
    with connected(db) as con:
        con.execute("delete from eval_episodes")


def test_backfill_replays_each_final_policy_on_its_evaluation_seeds_once(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    run_id = _trained(db, "Pendulum-v1", steps=400, eval_every=200, eval_episodes=2)
    recorded = [e.episode_return for e in Store(str(db)).eval_episodes(run_id)[-2:]]
    _forget_episodes(db)
    result = cli.invoke(app, ["db", "backfill", "--db", str(db)])
    assert result.exit_code == 0, result.output
    assert (
        f"backfilled 1 run(s) of {db}: 2 evaluation episode(s) simulated on {cpu()}"
        in result.stdout
    )
    (first, second) = Store(str(db)).eval_episodes(run_id)
    last = Store(str(db)).evaluations(run_id)[-1].index
    assert (first.evaluation, second.evaluation) == (last, last)
    assert {first.backfill_cpu, second.backfill_cpu} == {cpu()}
    # One episode at a time instead of side by side: the same seeds, the same policy.
    assert [first.episode_return, second.episode_return] == pytest.approx(recorded, rel=1e-3)
    again = cli.invoke(app, ["db", "backfill", "--db", str(db)])
    assert "backfilled 0 run(s)" in again.stdout
    assert len(Store(str(db)).eval_episodes(run_id)) == 2


def test_backfill_records_a_halfcheetah_policys_share_on_its_back(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    run_id = _trained(db, "HalfCheetah-v5", steps=300, eval_episodes=1)
    _forget_episodes(db)
    assert cli.invoke(app, ["db", "backfill", "--db", str(db)]).exit_code == 0
    (episode,) = Store(str(db)).eval_episodes(run_id)
    assert episode.length == 1000 and episode.upside_down is not None


CHEETAH_STUDY = """
name = "cheetah"
seeds = 2

[env."HalfCheetah-v5"]
steps = 20000

[methods]
ddpg = { algo = "ddpg" }
multi = { algo = "multi" }
"""


def test_the_on_its_back_table_reads_the_stored_shares_and_simulates_nothing(
    tmp_path: Path,
) -> None:
    """The shares are the stored ones, so the table is the same on any CPU: here no
    policy is stored at all, so a table that simulated anything could not be made."""
    from mddpg_cli import study as studies
    from mddpg_cli.curves import EnvGroup
    from mddpg_cli.records import EvalRecord
    from mddpg_cli.study_report import on_its_back

    (tmp_path / "study.toml").write_text(CHEETAH_STUDY)
    study = studies.load(tmp_path / "study.toml")
    store = Store(str(tmp_path / "runs.db"))
    shares = {("ddpg", 0): [0.9, 0.7], ("ddpg", 1): [0.1, 0.0], ("multi", 0): [0.0, 0.2]}
    methods = {}
    for (algo, seed), share in shares.items():
        config = tiny_config(algo=algo, env="HalfCheetah-v5", seed=seed, steps=1000)
        run_id = store.create_run(config.to_dict(), device="cpu", group="g")
        sink = store.sink(run_id)
        sink.evaluation(EvalRecord(0, 500, 500, 1.0, [1.0, 2.0], [1000, 1000], [0.5, 0.5]))
        sink.evaluation(EvalRecord(1, 1000, 1000, 2.0, [1.0, 2.0], [1000, 1000], share))
        sink.end("finished", None)
        methods[run_id] = algo
    lines = on_its_back(study, EnvGroup("HalfCheetah-v5", store, "g", methods))
    assert "| ddpg | 80% | 5% | 1/2 |" in lines  # the last evaluation's episodes, averaged
    assert "| multi | 10% | - | 0/1 |" in lines
    assert any("recorded as each run evaluated" in line for line in lines)
