"""The run store on real SQLite files."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from mddpg_cli.database import SCHEMA_REVISION, database_url
from mddpg_cli.errors import MddpgError
from mddpg_cli.models import Base
from mddpg_cli.records import EpisodeRecord, EvalRecord, PolicySnapshot
from mddpg_cli.store import RunFilter, Store, read_frame
from tests.conftest import connected, tiny_config


def _store(db_url: str) -> tuple[Store, int]:
    store = Store(db_url)
    config = tiny_config(algo="multi", steps=600).to_dict()
    return store, store.create_run(config, device="cpu", name="t")


def _episode(index: int, returns: list[float]) -> EpisodeRecord:
    return EpisodeRecord(
        index=index,
        env_steps=600 * (index + 1),
        agent_steps=200 * (index + 1),
        wall_s=1.0 + index,
        selected_agent=int(np.argmax(returns)),
        sigma=0.1,
        distance=0.3,
        critic_loss=1.5,
        actor_loss=-2.0,
        returns=returns,
        lengths=[200, 200, 200],
    )


def test_sqlite_runs_with_wal_foreign_keys_and_a_busy_timeout(tmp_path: Path) -> None:
    store, _ = _store(str(tmp_path / "runs.db"))
    with store.engine.connect() as con:
        assert con.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert con.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert con.exec_driver_sql("PRAGMA busy_timeout").scalar() == 30000


def test_episode_rows_and_run_totals_are_written_together(db_url: str) -> None:
    store, run_id = _store(db_url)
    sink = store.sink(run_id)
    sink.episode(_episode(0, [-300.0, -100.0, -200.0]))
    sink.episode(_episode(1, [-50.0, -60.0, -70.0]))
    store.flush_episodes()
    episodes = store.episodes(run_id)
    assert [(e.selected_agent, e.episode_return) for e in episodes] == [(1, -100.0), (0, -50.0)]
    agents = read_frame(store, "agents", [run_id]).sort_values(["episode", "agent"])
    rows = agents[["episode", "agent", "episode_return"]].itertuples(index=False, name=None)
    assert list(rows)[:3] == [
        (0, 0, -300.0),
        (0, 1, -100.0),
        (0, 2, -200.0),
    ]
    run = store.get_run(run_id)
    assert (run.episodes, run.env_steps, run.agent_steps) == (2, 1200, 400)


def test_episode_rows_wait_at_most_a_second_and_go_before_any_other_write(
    db_url: str,
) -> None:
    store, run_id = _store(db_url)
    sink = store.sink(run_id)
    sink.episode(_episode(0, [-300.0, -100.0, -200.0]))
    assert store.episodes(run_id) == []  # queued: a pack of short episodes writes in bulk
    sink.evaluation(EvalRecord(0, 600, 200, 1.0, [-500.0]))
    assert len(store.episodes(run_id)) == 1  # written before the evaluation
    sink.episode(_episode(1, [-50.0, -60.0, -70.0]))
    time.sleep(1.05)
    sink.episode(_episode(2, [-40.0, -60.0, -70.0]))
    assert len(store.episodes(run_id)) == 3  # a second on, the queue went out


def test_evaluations_keep_final_and_best_returns(db_url: str) -> None:
    store, run_id = _store(db_url)
    sink = store.sink(run_id)
    sink.evaluation(EvalRecord(0, 300, 100, 1.0, [-500.0, -300.0]))
    sink.evaluation(EvalRecord(1, 600, 200, 2.0, [-900.0, -700.0]))
    (first, second) = store.evaluations(run_id)
    assert (first.mean_return, first.std_return, first.min_return, first.max_return) == (
        -400.0,
        100.0,
        -500.0,
        -300.0,
    )
    run = store.get_run(run_id)
    assert (run.final_return, run.best_return) == (-800.0, -400.0)
    assert second.episodes == 2


def test_policies_round_trip_as_float32_with_their_layout(db_url: str) -> None:
    store, run_id = _store(db_url)
    params = np.random.default_rng(0).normal(size=1234).astype(np.float32)
    store.sink(run_id).policy(PolicySnapshot("best", 300, -10.0, params, {"obs_dim": 3}))
    store.sink(run_id).policy(PolicySnapshot("best", 600, -5.0, params * 2, {"obs_dim": 3}))
    row = store.policy(run_id, "best")
    assert row.env_steps == 600 and row.layout == {"obs_dim": 3}
    np.testing.assert_array_equal(row.array(), params * 2)
    with pytest.raises(MddpgError, match="no stored final policy"):
        store.policy(run_id, "final")


def test_finishing_a_run_records_status_message_and_end_time(db_url: str) -> None:
    store, run_id = _store(db_url)
    assert store.get_run(run_id).status == "running"
    store.finish_run(run_id, "diverged", "critic loss is NaN")
    run = store.get_run(run_id)
    assert (run.status, run.message) == ("diverged", "critic loss is NaN")
    assert run.ended_at is not None and run.config["agents"] == 3
    assert run.versions["torch"] and run.pid > 0


def test_the_store_expects_the_newest_migration() -> None:
    from mddpg_cli import migrations

    assert migrations.head() == SCHEMA_REVISION


def test_a_new_database_is_made_by_the_migrations_and_matches_the_models(db_url: str) -> None:
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    store = Store(db_url)
    with store.engine.connect() as con:
        assert compare_metadata(MigrationContext.configure(con), Base.metadata) == []
        revision = con.exec_driver_sql("select version_num from alembic_version").scalar()
        meta = con.exec_driver_sql("select value from meta where key = 'schema_version'")
        assert (revision, meta.scalar()) == (SCHEMA_REVISION, SCHEMA_REVISION)


def test_a_database_of_a_newer_revision_is_refused(tmp_path: Path) -> None:
    _store(str(tmp_path / "runs.db"))
    with connected(tmp_path / "runs.db") as con:
        con.execute("update alembic_version set version_num = '99'")
    with pytest.raises(MddpgError, match="revision 99, newer than this mddpg"):
        Store(str(tmp_path / "runs.db"))


def test_episodes_record_whether_the_budget_cut_them_off(db_url: str) -> None:
    from mddpg_cli import runner

    # Pendulum's episodes are 200 steps: a budget of 500 ends inside the third.
    run_id, _ = runner.execute(tiny_config(algo="ddpg", steps=500), db_url)
    episodes = Store(db_url).episodes(run_id)
    assert [(e.length, e.complete) for e in episodes] == [(200, True), (200, True), (100, False)]


def test_runs_trained_alone_have_no_pack_and_the_runs_of_a_pack_share_one(db_url: str) -> None:
    from mddpg_cli import runner

    alone, _ = runner.execute(tiny_config(algo="ddpg", steps=200), db_url)  # as `mddpg train`
    packs = [  # as the workers of `mddpg compare` train their cells
        runner.execute_pack(
            [tiny_config(algo=algo, seed=seed, steps=200) for algo in ("ddpg", "multi")],
            db_url,
            names=[None, None],
            group="g",
        )
        for seed in (0, 1)
    ]
    store = Store(db_url)
    assert store.get_run(alone).pack is None
    first, second = [{store.get_run(run_id).pack for run_id, _ in pack} for pack in packs]
    assert len(first) == len(second) == 1 and None not in first | second
    assert first != second


def test_paths_become_sqlite_urls_and_urls_pass_through(tmp_path: Path) -> None:
    assert database_url(str(tmp_path / "a.db")) == f"sqlite:///{tmp_path / 'a.db'}"
    assert database_url("postgresql://u@localhost/db") == "postgresql://u@localhost/db"
    with pytest.raises(MddpgError, match="is a directory"):
        database_url(str(tmp_path))
    with pytest.raises(MddpgError, match="does not exist"):
        database_url(str(tmp_path / "missing" / "a.db"))


def test_filters_select_runs(db_url: str) -> None:
    store = Store(db_url)
    for algo in ("ddpg", "multi", "multi"):
        store.create_run(tiny_config(algo=algo).to_dict(), device="cpu")
    assert [r.algo for r in store.runs()] == ["ddpg", "multi", "multi"]
    assert len(store.runs(RunFilter(algo="multi"))) == 2
    assert [r.id for r in store.runs(RunFilter(limit=2))] == [2, 3]


def test_an_evaluation_keeps_each_episode_and_a_resume_rewrites_them(db_url: str) -> None:
    store, run_id = _store(db_url)
    sink = store.sink(run_id)
    sink.evaluation(EvalRecord(0, 300, 100, 1.0, [-500.0, -300.0], [200, 150]))
    sink.evaluation(EvalRecord(1, 600, 200, 2.0, [-900.0, -700.0], [200, 200]))
    rows = [
        (e.evaluation, e.episode, e.episode_return, e.length) for e in store.eval_episodes(run_id)
    ]
    assert rows == [
        (0, 0, -500.0, 200),
        (0, 1, -300.0, 150),
        (1, 0, -900.0, 200),
        (1, 1, -700.0, 200),
    ]
    assert {(e.upside_down, e.backfill_cpu) for e in store.eval_episodes(run_id)} == {(None, None)}
    counters = {"episodes": 0, "evals": 1, "eval_history": [-400.0], "env_steps": 300}
    store.rewind(run_id, {**counters, "agent_steps": 100}, None)
    assert [e.evaluation for e in store.eval_episodes(run_id)] == [0, 0]
