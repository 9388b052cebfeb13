"""The sparse-task tables: success rates and steps to the first reward, from real stores.

Most stores here are written through the store's own sink with hand-chosen returns, so
every success, first reward and censored time is known exactly; one test trains real
tiny runs on mddpg/SparsePendulum-v1 and checks the tables read them as the store has them.
"""

from __future__ import annotations

import json
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from mddpg_cli import stats
from mddpg_cli import study as studies
from mddpg_cli.curves import EnvGroup, groups_of_runs
from mddpg_cli.figures import found_reward_figure
from mddpg_cli.records import EpisodeRecord, EvalRecord
from mddpg_cli.runner import execute_pack
from mddpg_cli.sparse_report import (
    SparseRow,
    final_success,
    solved_at,
    sparse_lines,
    sparse_records,
    sparse_rows,
    success_above,
)
from mddpg_cli.store import Store, read_frame
from tests.conftest import tiny_config

SPARSE = "mddpg/SparsePendulum-v1"  # success_above = 0 (an upright step pays 1), solved_at 100
BUDGET = 3000  # env steps of every run
EPISODE = 200  # steps per agent of an episode (the env's time limit)

STUDY = f"""
name = "sparse"
seeds = 3

[settings]
hidden = 16
batch_size = 32
learning_starts = 64

[env."{SPARSE}"]
steps = {BUDGET}

[env."Pendulum-v1"]
steps = 600

[methods]
ddpg-param = {{ algo = "ddpg-param" }}
multi = {{ algo = "multi", agents = 3 }}

[compare]
challenger = "multi"
"""


def _run(
    store: Store,
    algo: str,
    seed: int,
    rewarded: dict[int, int],
    evals: list[list[float]],
    *,
    env: str = SPARSE,
    agents: int = 1,
    status: str = "finished",
    episodes: bool = True,
) -> int:
    """A run of BUDGET env steps written through the sink: episode e pays 150 to agent
    rewarded[e] (0 to every other agent), then the evaluations' per-episode returns (not
    stored per episode with `episodes=False`, as before revision 3)."""
    config = tiny_config(algo=algo, env=env, seed=seed, steps=BUDGET, agents=agents)
    run_id = store.create_run(config.to_dict(), device="cpu", group="g")
    sink = store.sink(run_id)
    per_episode = EPISODE * agents
    for e in range(BUDGET // per_episode):
        returns = [150.0 if rewarded.get(e) == a else 0.0 for a in range(agents)]
        sink.episode(
            EpisodeRecord(
                index=e, env_steps=per_episode * (e + 1), agent_steps=EPISODE * (e + 1),
                wall_s=float(e), selected_agent=int(np.argmax(returns)), sigma=0.1,
                distance=0.2, critic_loss=None, actor_loss=None, returns=returns,
                lengths=[EPISODE] * agents,
            )
        )  # fmt: skip
    for i, returns in enumerate(evals):
        at = BUDGET * (i + 1) // len(evals)
        lengths = [EPISODE] * len(returns) if episodes else None
        sink.evaluation(EvalRecord(i, at, at // agents, float(i), returns, lengths))
    sink.end(status, None)
    return run_id


NOTHING = [0.0] * 5
ALL_UP = [150.0] * 5


@pytest.fixture(scope="module")
def sparse_group(tmp_path_factory: pytest.TempPathFactory) -> EnvGroup:
    """multi (3 agents, 5 episodes of 600 env steps) against ddpg-param (15 of 200):

    first reward  env steps                   agent steps (horizon 1000)
    multi         1200, 2400, never (3000)    400, 800, never (1000)
    ddpg-param    1000, 2000, never (3000)    1000, 2000 -> censored, never (1000)

    final evaluations (solved at 100 on at least half the episodes): multi 2 of 3 (the
    third has 2 of 5), ddpg-param 0 of 3 (its first seed solved it at an earlier
    evaluation, not at its final one; its third has no stored episodes); a fourth
    ddpg-param seed was interrupted."""
    store = Store(str(tmp_path_factory.mktemp("sparse") / "runs.db"))
    methods = {
        _run(store, "multi", 0, {1: 2}, [NOTHING, [0, 0, 150, 150, 150]], agents=3): "multi",
        _run(store, "multi", 1, {3: 0}, [NOTHING, [120, 130, 140, 150, 160]], agents=3): "multi",
        _run(store, "multi", 2, {}, [NOTHING, [0, 0, 0, 100, 200]], agents=3): "multi",
        _run(store, "ddpg-param", 0, {4: 0}, [ALL_UP, NOTHING]): "ddpg-param",
        _run(store, "ddpg-param", 1, {9: 0}, [NOTHING, NOTHING]): "ddpg-param",
        _run(store, "ddpg-param", 2, {}, [NOTHING, ALL_UP], episodes=False): "ddpg-param",
        _run(store, "ddpg-param", 3, {0: 0}, [ALL_UP], status="interrupted"): "ddpg-param",
    }
    return EnvGroup(SPARSE, store, "g", methods)


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> studies.Study:
    path = tmp_path_factory.mktemp("study") / "study.toml"
    path.write_text(STUDY)
    return studies.load(path)


def _rows(group: EnvGroup) -> dict[str, SparseRow]:
    return {r.method: r for r in sparse_rows({SPARSE: group}, "multi")}


def test_success_above_is_read_from_the_env_settings_file_and_none_without_it() -> None:
    assert success_above(SPARSE) == 0.0
    assert success_above("MountainCarContinuous-v0") == 0.0
    assert success_above("Pendulum-v1") is None  # a dense env: no [compare] success_above
    assert success_above("NoSuchEnv-v0") is None  # no settings file at all


@pytest.mark.parametrize(
    ("returns", "solved"),
    [
        ([100.0, 100.0, 0.0], True),  # at the milestone counts
        ([150.0, 0.0], True),  # one of two is half
        ([150.0, 99.9, 0.0], False),
        ([0.0], False),
    ],
)
def test_a_final_evaluation_solves_the_task_when_half_its_episodes_reach_the_milestone(
    returns: list[float], solved: bool
) -> None:
    assert solved_at(SPARSE) == 100.0
    assert final_success(returns, 100.0) is solved


def test_success_rate_counts_seeds_whose_final_evaluation_succeeds_with_wilson_and_fisher(
    sparse_group: EnvGroup,
) -> None:
    rows = _rows(sparse_group)
    multi, ddpg = rows["multi"], rows["ddpg-param"]
    assert (multi.successes, multi.undecided, len(multi.seeds)) == (2, 0, 3)
    # the final evaluation only; one without stored episodes is no success, and counted
    assert (ddpg.successes, ddpg.undecided, len(ddpg.seeds)) == (0, 1, 3)
    assert (multi.backfilled, ddpg.backfilled) == (0, 0)
    assert (multi.rate_low, multi.rate_high) == stats.wilson_interval(2, 3)
    assert ddpg.fisher_p == pytest.approx(stats.fisher_exact_p(2, 3, 0, 3)) == 0.4
    assert multi.fisher_p is None  # the challenger is not tested against itself


def test_runs_that_did_not_finish_are_left_out_and_counted(sparse_group: EnvGroup) -> None:
    ddpg = _rows(sparse_group)["ddpg-param"]
    assert ddpg.seeds == (0, 1, 2) and ddpg.left_out == 1


def test_the_first_reward_is_any_agents_episode_and_censored_at_the_budget(
    sparse_group: EnvGroup,
) -> None:
    rows = _rows(sparse_group)
    multi = rows["multi"].first_reward["env_steps"]
    ddpg = rows["ddpg-param"].first_reward["env_steps"]
    assert multi.horizon == ddpg.horizon == BUDGET
    assert multi.times == (1200, 2400, 3000) and multi.censored == (False, False, True)
    assert ddpg.times == (1000, 2000, 3000) and ddpg.found == 2
    assert (multi.median, multi.median_censored) == (2400, False)
    # multi sooner: 1200 beats 2000 and 3000, 2400 beats 3000, both censored tie
    assert ddpg.p_sooner == pytest.approx(3.5 / 9)
    assert ddpg.p_value == stats.permutation_p_value([1200, 2400, 3000], [1000, 2000, 3000])


def test_at_equal_agent_steps_every_run_is_censored_at_the_challengers_agent_steps(
    sparse_group: EnvGroup,
) -> None:
    rows = _rows(sparse_group)
    multi = rows["multi"].first_reward["agent_steps"]
    ddpg = rows["ddpg-param"].first_reward["agent_steps"]
    assert multi.horizon == ddpg.horizon == BUDGET // 3
    assert multi.times == (400, 800, 1000)
    assert ddpg.times == (1000, 1000, 1000) and ddpg.censored == (False, True, True)
    assert (ddpg.median, ddpg.median_censored) == (1000, True)
    assert ddpg.p_sooner == pytest.approx(7.5 / 9)


def test_the_report_has_one_table_per_sparse_env_and_marks_a_censored_median(
    sparse_group: EnvGroup, study: studies.Study, tmp_path: Path
) -> None:
    dense = Store(str(tmp_path / "dense.db"))
    run = _run(dense, "ddpg", 0, {}, [[-300.0]], env="Pendulum-v1")
    groups = {SPARSE: sparse_group, "Pendulum-v1": EnvGroup("Pendulum-v1", dense, "g", {run: "x"})}
    lines = sparse_lines(study, sparse_rows(groups, "multi", study.clocks))
    assert sum(line.startswith("### ") for line in lines) == 1
    assert f"### {SPARSE}: solved at 100, reward above 0" in lines
    assert any("ddpg-param: 1 final evaluation(s) without stored episodes" in x for x in lines)
    table = [line for line in lines if line.startswith("| ")]
    assert len(table) == 3  # head, ddpg-param, multi
    ddpg = next(line for line in table if line.startswith("| ddpg-param |"))
    assert "3 (1 unfinished left out)" in ddpg and "0/3 = 0.00" in ddpg
    assert "| >= 1,000 |" in ddpg and "| 0.39 |" in ddpg and "| 0.400 |" in ddpg
    multi = next(line for line in table if line.startswith("| multi |"))
    assert "2/3 = 0.67" in multi and "| 2,400 |" in multi
    assert sparse_lines(study, sparse_rows({"Pendulum-v1": groups["Pendulum-v1"]}, "multi")) == []


def test_the_records_are_plain_json_with_the_tables_numbers(
    sparse_group: EnvGroup, study: studies.Study
) -> None:
    records = sparse_records(study, sparse_rows({SPARSE: sparse_group}, "multi", study.clocks))
    json.dumps(records, allow_nan=False)  # report.json: no NaN or infinity
    ddpg = next(r for r in records if r["algo"] == "ddpg-param")
    assert ddpg["table"] == "sparse" and ddpg["env_id"] == SPARSE
    assert ddpg["fisher_p"] == pytest.approx(0.4)
    assert ddpg["env_steps_times"] == [1000, 2000, 3000]
    assert ddpg["agent_steps_median_censored"] is True


def test_the_found_reward_figure_is_a_real_png_with_a_panel_per_env_and_clock(
    sparse_group: EnvGroup, tmp_path: Path
) -> None:
    path = tmp_path / "found.png"
    assert found_reward_figure({SPARSE: sparse_group}, path, order=["ddpg-param", "multi"])
    image = iio.imread(path)
    assert image.shape[0] > 500 and image.shape[1] > 300  # two rows: env and agent steps
    assert image[..., :3].std() > 20
    one = tmp_path / "env.png"
    assert found_reward_figure({SPARSE: sparse_group}, one, "env_steps")
    assert iio.imread(one).shape[0] < image.shape[0]
    assert not found_reward_figure({}, tmp_path / "none.png")
    assert not (tmp_path / "none.png").exists()


def test_real_runs_first_rewards_are_their_first_rewarded_episodes_in_the_store(
    tmp_path: Path,
) -> None:
    db = str(tmp_path / "real.db")
    configs = [
        tiny_config(algo=algo, env=SPARSE, seed=seed, steps=800, eval_every=400, **extra)
        for algo, extra in (("ddpg-param", {}), ("multi", {"agents": 2}))
        for seed in (0, 1)
    ]
    execute_pack(configs, db, names=[None] * len(configs), group="real")
    store = Store(db, create=False)
    runs = store.runs()
    rows = {r.method: r for r in sparse_rows(groups_of_runs(store, runs), "multi")}
    assert set(rows) == {"ddpg-param", "multi"}
    for run in runs:
        first = rows[run.algo].first_reward["env_steps"]
        k = rows[run.algo].seeds.index(run.seed)
        steps = {e.index: e.env_steps for e in store.episodes(run.id)}
        agents = read_frame(store, "agents", [run.id])
        hits = agents.loc[agents["episode_return"] > 0, "episode"].tolist()
        assert first.times[k] == (steps[min(hits)] if hits else 800)
        assert first.censored[k] == (not hits)
        final = store.evaluations(run.id)[-1]
        (episode,) = [e for e in store.eval_episodes(run.id) if e.evaluation == final.index]
        assert episode.episode_return == pytest.approx(final.mean_return)
    assert sum(r.successes for r in rows.values()) == sum(
        store.evaluations(run.id)[-1].mean_return >= 100 for run in runs
    )
