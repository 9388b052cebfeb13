"""Verdict words: exact tests under Holm's correction within a family, and the seeds an
undecided comparison would need."""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mddpg_cli import stats, verdicts
from mddpg_cli.verdicts import Comparison


def test_holm_multiplies_the_kth_smallest_p_by_m_minus_k_and_keeps_the_order() -> None:
    adjusted = verdicts.holm([0.01, 0.04, 0.03, 0.2])
    assert adjusted == pytest.approx([0.04, 0.09, 0.09, 0.2])  # 4 x .01, max(3 x .03, ...)
    assert verdicts.holm([0.5, 0.6]) == [1.0, 1.0]  # capped at 1


def test_the_smallest_exact_p_at_n_seeds_a_side_is_2_over_2n_choose_n() -> None:
    assert verdicts.smallest_p(3, 3) == pytest.approx(0.1)
    assert verdicts.smallest_p(5, 5) == pytest.approx(2 / 252)
    # as the permutation test itself gives it for fully separated samples
    assert stats.permutation_p_value([4, 5, 6], [1, 2, 3]) == pytest.approx(0.1)


def _comparison(p_improvement: float, p_value: float, ours=(), theirs=()) -> Comparison:  # type: ignore[no-untyped-def]
    return Comparison("scores", "E", "m", p_improvement, p_value, ours, theirs)


def test_a_word_follows_the_holm_adjusted_exact_p_never_the_interval_alone() -> None:
    family = [
        _comparison(0.9, 0.001),  # 0.004 after Holm: better
        _comparison(0.1, 0.012),  # 0.036: worse
        _comparison(0.8, 0.03),  # alone below 0.05, 0.06 after Holm: undecided
        _comparison(0.6, 0.5),
    ]
    verdicts.decide(family, "multi")
    assert [c.word for c in family] == [
        "multi better", "multi worse", "no clear difference", "no clear difference",
    ]  # fmt: skip
    for c in family:
        assert (c.adjusted is not None and c.adjusted < verdicts.ALPHA) == (
            c.word != "no clear difference"
        )
    # two decided: the others would next be tested at 0.05 / 2
    assert [c.level for c in family] == pytest.approx([0.05 / 4, 0.05 / 3, 0.025, 0.025])


def test_families_are_corrected_apart() -> None:
    scores = [_comparison(0.9, 0.02), _comparison(0.9, 0.9)]
    sparse = Comparison("sparse", "S", "m", 0.9, 0.02)
    verdicts.decide([*scores, sparse], "multi")
    assert scores[0].adjusted == pytest.approx(0.04) and sparse.adjusted == pytest.approx(0.02)


def test_an_undecided_comparison_says_the_seeds_for_80_percent_power() -> None:
    rng = np.random.default_rng(1)
    ours, theirs = rng.normal(1.0, 1.0, 10), rng.normal(0.0, 1.0, 10)
    needed = verdicts.seeds_for_power(ours, theirs, 0.05)
    assert needed is not None and 10 <= needed <= 60
    assert verdicts.power(ours, theirs, needed, 0.05) >= verdicts.POWER
    smaller = [n for n in verdicts.SEED_COUNTS if n < needed]
    assert all(verdicts.power(ours, theirs, n, 0.05) < verdicts.POWER for n in smaller)
    same = rng.normal(0.0, 1.0, 10)
    assert verdicts.seeds_for_power(same, same, 0.05) is None  # no effect: never


def test_three_seeds_cannot_reach_the_level_and_the_line_says_so() -> None:
    c = _comparison(1.0, 0.1, (4.0, 5.0, 6.0), (1.0, 2.0, 3.0))
    verdicts.decide([c], "multi")
    assert c.word == "no clear difference" and c.unreachable
    assert "3 seeds cannot reach p < 0.0500 whatever the scores" in verdicts.power_text(c)


def test_the_stratified_permutation_p_counts_every_within_env_split() -> None:
    rng = np.random.default_rng(2)
    pairs = [(rng.normal(0.5, 1, 3), rng.normal(0, 1, 4)), (rng.normal(0, 1, 3), [0.0, 0.0, 1.0])]

    def mean_p(split: list[tuple[np.ndarray, np.ndarray]]) -> float:
        return float(np.mean([stats.probability_of_improvement(x, y) for x, y in split]))

    observed = abs(mean_p([(np.asarray(x), np.asarray(y)) for x, y in pairs]) - 0.5)
    ways = []
    for x, y in pairs:
        pooled = np.concatenate([x, y])
        ways.append(
            [
                (pooled[list(idx)], np.delete(pooled, list(idx)))
                for idx in itertools.combinations(range(pooled.size), len(x))
            ]
        )
    splits = list(itertools.product(*ways))
    far = sum(abs(mean_p(list(split)) - 0.5) >= observed - 1e-12 for split in splits)
    assert stats.stratified_permutation_p_value(pairs) == pytest.approx(far / len(splits))


LOOP_STUDY = """
name = "loop"
seeds = 5

[settings]
learning_starts = 100

[env."Pendulum-v1"]
steps = 900

[methods]
ddpg = { algo = "ddpg" }
multi = { algo = "multi", agents = 3 }
"""


def test_a_row_says_when_its_verdict_differs_on_the_loop_counter(tmp_path: Path) -> None:
    """multi's loop counter runs ahead of its env steps / 3 (as on an env whose episodes
    end early): at 300 agent steps it has its final return 100 against ddpg's 50, on
    the loop counter the point moves to 450, where ddpg has 200."""
    from mddpg_cli import study as studies
    from mddpg_cli.records import EvalRecord
    from mddpg_cli.report import compare_runs
    from mddpg_cli.store import Store
    from mddpg_cli.study_report import enrich, env_table, judge
    from tests.conftest import tiny_config

    (tmp_path / "study.toml").write_text(LOOP_STUDY)
    study = studies.load(tmp_path / "study.toml")
    store = Store(str(tmp_path / "runs.db"))
    curves = {
        "multi": [(300, 150, 0.0), (600, 300, 0.0), (900, 450, 100.0)],  # env, loop, return
        "ddpg": [(100, 100, 50.0), (300, 300, 50.0), (450, 450, 200.0)],
    }
    methods = {}
    for algo, points in curves.items():
        for seed in range(5):
            agents = 3 if algo == "multi" else 1
            config = tiny_config(algo=algo, env="Pendulum-v1", seed=seed, steps=900, agents=agents)
            run_id = store.create_run(config.to_dict(), device="cpu", group="g")
            sink = store.sink(run_id)
            for k, (env_steps, loop, y) in enumerate(points):
                sink.evaluation(EvalRecord(k, env_steps, loop, float(k), [y + seed * 1e-3]))
            sink.end("finished", None)
            methods[run_id] = algo

    def reports(clocks: tuple[str, ...]) -> dict[str, dict[str, Any]]:
        out = {}
        for clock in clocks:
            report = compare_runs(store, "g", methods, clock, challenger="multi")
            enrich(store, report, "multi")
            out[clock] = report
        return {"Pendulum-v1": out}

    built = reports(("env_steps", "agent_steps"))
    judge(study, built, [], reports(("loop_steps",)))
    agent = next(r for r in built["Pendulum-v1"]["agent_steps"].records if r["algo"] == "ddpg")
    assert (agent["at"], agent["loop_at"]) == (300, 450)
    assert agent["verdict"] == "multi better" and agent["loop_verdict"] == "multi worse"
    env = next(r for r in built["Pendulum-v1"]["env_steps"].records if r["algo"] == "ddpg")
    assert env["verdict"] == "multi worse" and "loop_verdict" not in env
    row = next(
        line
        for line in env_table(study, built["Pendulum-v1"]["agent_steps"], "Pendulum-v1")
        if line.startswith("| ddpg |")
    )
    assert "multi better (on the loop counter: multi worse, Holm p" in row


def test_a_p_value_below_the_last_decimal_reads_as_less_than_it_never_zero() -> None:
    assert verdicts.p_text(5e-7) == "<0.001" and verdicts.p_text(5e-7, 4) == "<0.0001"
    assert verdicts.p_text(0.0143) == "0.014" and verdicts.p_text(1.0, 4) == "1.0000"
    assert verdicts.p_text(None) == "-" and verdicts.p_text(float("nan")) == "-"
