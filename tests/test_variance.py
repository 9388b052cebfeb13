"""The variance tables: spread over seeds, its ratio's bootstrap, and dips within runs.

The stores are written through the store's own sink with hand-chosen evaluation returns
(so every spread and dip is known exactly); one test trains real tiny runs on
Pendulum-v1 and checks the tables read their scores as the store has them.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from mddpg_cli import stats
from mddpg_cli import study as studies
from mddpg_cli.curves import EnvGroup, groups_of_runs
from mddpg_cli.records import EvalRecord
from mddpg_cli.runner import execute_pack
from mddpg_cli.store import Store
from mddpg_cli.variance import (
    VarianceRow,
    dip_fraction,
    ratio_interval,
    ratio_of_spreads,
    spread,
    variance_lines,
    variance_records,
    variance_rows,
)
from tests.conftest import tiny_config

ENV = "Pendulum-v1"  # threshold -200, random_return -1207.6 in its settings file
RANDOM = -1207.6
BUDGET = 800

STUDY = f"""
name = "variance"
seeds = 5

[settings]
hidden = 16
batch_size = 32
learning_starts = 64

[env."{ENV}"]
steps = {BUDGET}

[methods]
ddpg-param = {{ algo = "ddpg-param" }}
multi = {{ algo = "multi", agents = 3 }}

[compare]
challenger = "multi"
"""

# The first curve dips twice after it reaches -200 at its second evaluation: at -700
# (below -1207.6 + 0.5 (-150 + 1207.6) = -678.8) and at -900, of 4 later evaluations.
DIPPING = [-1000.0, -180.0, -150.0, -700.0, -160.0, -900.0, -175.0, -150.0]
MULTI_FINALS = [-150.0, -160.0, -170.0, -180.0, -165.0]
DDPG_FINALS = [-150.0, -400.0, -900.0, -200.0, -300.0]


def _run(store: Store, algo: str, seed: int, curve: list[float], status: str = "finished") -> int:
    config = tiny_config(algo=algo, env=ENV, seed=seed, steps=BUDGET)
    run_id = store.create_run(config.to_dict(), device="cpu", group="g")
    sink = store.sink(run_id)
    for i, y in enumerate(curve):
        at = BUDGET * (i + 1) // len(curve)
        sink.evaluation(EvalRecord(i, at, at // config.agents, float(i), [y - 1.0, y + 1.0]))
    sink.end(status, None)
    return run_id


def _curve(final: float, dip: bool = False) -> list[float]:
    """8 evaluations ending on `final`; the last quarter is its last two."""
    if dip:
        return [*DIPPING[:-1], final]
    return [-1000.0, -600.0, -300.0, -190.0, -185.0, -180.0, final + 10.0, final]


@pytest.fixture(scope="module")
def group(tmp_path_factory: pytest.TempPathFactory) -> EnvGroup:
    """multi: 5 seeds, none dips; ddpg-param: 5 seeds, the first two dip (2/4 later
    evaluations each), the third never reaches -200; a sixth ddpg-param seed failed."""
    store = Store(str(tmp_path_factory.mktemp("variance") / "runs.db"))
    methods = {_run(store, "multi", s, _curve(f)): "multi" for s, f in enumerate(MULTI_FINALS)}
    for seed, final in enumerate(DDPG_FINALS):
        curve = _curve(final, dip=seed < 2)
        if seed == 2:
            curve = [-1100.0, -1000.0, -950.0, final]
        methods[_run(store, "ddpg-param", seed, curve)] = "ddpg-param"
    methods[_run(store, "ddpg-param", 9, [-100.0], status="failed")] = "ddpg-param"
    return EnvGroup(ENV, store, "g", methods)


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> studies.Study:
    path = tmp_path_factory.mktemp("study") / "study.toml"
    path.write_text(STUDY)
    return studies.load(path)


def _rows(group: EnvGroup, thresholds: dict[str, float] | None = None) -> dict[str, VarianceRow]:
    return {r.method: r for r in variance_rows({ENV: group}, "multi", thresholds)}


def test_spread_is_the_sample_std_and_the_linear_interquartile_range() -> None:
    assert np.std([0.1] * 7, ddof=1) > 0  # the float mean of seven 0.1 is not 0.1
    assert spread(np.array([0.1] * 7), "std") == 0.0  # equal values do not spread
    values = np.array(DDPG_FINALS)
    assert spread(values, "std") == pytest.approx(np.sqrt(np.sum((values + 390) ** 2) / 4))
    # sorted -900, -400, -300, -200, -150: the quartiles are the 2nd and 4th values
    assert spread(values, "iqr") == pytest.approx(-200 - -400)
    assert spread(np.array([[1.0, 2.0, 3.0], [4.0, 4.0, 4.0]]), "iqr").tolist() == [1.0, 0.0]


def test_final_and_last_quarter_spreads_are_over_the_finished_seeds(group: EnvGroup) -> None:
    rows = _rows(group)
    ddpg = rows["ddpg-param"]
    assert ddpg.seeds == (0, 1, 2, 3, 4)  # the failed seed 9 is not a seed of the table
    assert ddpg.scores["final"] == tuple(DDPG_FINALS)
    assert ddpg.scores["last_quarter"][3] == pytest.approx(np.mean([-190.0, -200.0]))
    assert ddpg.scores["last_quarter"][2] == -900.0  # 4 evaluations: the last one alone
    assert ddpg.spreads[("final", "iqr")] == pytest.approx(200.0)
    multi = rows["multi"]
    assert multi.spreads[("final", "std")] == pytest.approx(np.std(MULTI_FINALS, ddof=1))


def test_the_ratio_is_challenger_over_method_with_a_seedless_interval(group: EnvGroup) -> None:
    ratio = _rows(group)["ddpg-param"].ratios[("final", "std")]
    assert ratio.value == pytest.approx(np.std(MULTI_FINALS, ddof=1) / np.std(DDPG_FINALS, ddof=1))
    assert ratio.value is not None and ratio.low is not None and ratio.high is not None
    assert ratio.low < ratio.value < ratio.high < 1  # multi's seeds agree more, clearly
    assert ratio_interval(np.array(MULTI_FINALS), np.array(DDPG_FINALS), "std") == ratio
    # 5 seeds a side: every resample is counted, so the rng seed is not used
    assert ratio_interval(np.array(MULTI_FINALS), np.array(DDPG_FINALS), "std", seed=1) == ratio
    assert _rows(group)["multi"].ratios == {}  # the challenger is not compared with itself


@pytest.mark.parametrize("kind", ["std", "iqr"])
def test_the_counted_interval_is_where_many_resamples_settle(kind: str) -> None:
    rng = np.random.default_rng(3)
    ours, theirs = rng.normal(0.0, 1.0, 4), rng.normal(0.0, 2.0, 7)
    counted = ratio_interval(ours, theirs, kind)
    resampled = np.concatenate(
        [
            stats.resampled([ours, theirs], lambda s: ratio_of_spreads(s[0], s[1], kind), seed)
            for seed in range(5)
        ]
    )  # 1,000,000 resamples
    low, high = stats.percentile_interval(resampled[~np.isnan(resampled)])  # 0 / 0 left out
    assert counted.low == pytest.approx(low, rel=0.01)
    assert counted.high == pytest.approx(high, rel=0.01)


def test_beyond_ten_seeds_a_side_the_interval_is_resampled_with_a_fixed_seed() -> None:
    rng = np.random.default_rng(4)
    ours, theirs = rng.normal(0.0, 1.0, 12), rng.normal(0.0, 2.0, 12)
    ratio = ratio_interval(ours, theirs, "std")
    assert ratio_interval(ours, theirs, "std") == ratio
    other = ratio_interval(ours, theirs, "std", seed=1)
    assert other != ratio and other.high == pytest.approx(ratio.high, rel=0.01)


def test_a_method_whose_seeds_all_agree_leaves_the_ratio_unbounded_above() -> None:
    ratio = ratio_interval(np.array([1.0, 2.0, 3.0]), np.array([5.0, 5.0, 5.0]), "std")
    assert ratio.value == math.inf and ratio.high == math.inf
    some = ratio_interval(np.array([1.0, 2.0, 3.0, 4.0]), np.array([5.0, 5.0, 6.0, 7.0]), "iqr")
    assert some.value == pytest.approx(1.5 / 1.25)
    assert some.low is not None and some.value is not None
    assert some.low < some.value and some.high == math.inf


def test_resamples_where_neither_method_spreads_are_left_out_and_their_share_said() -> None:
    ratio = ratio_interval(np.array([1.0, 1, 1, 1, 2]), np.array([5.0, 5, 5, 5, 6]), "std")
    # a side's resample is all equal (all ones, or all twos) with probability 0.8^5 + 0.2^5
    assert ratio.dropped == pytest.approx((0.8**5 + 0.2**5) ** 2, rel=1e-9)
    assert ratio.value == pytest.approx(1.0)
    # distinct values: a side draws one value only in n of its n^n resamples
    distinct = ratio_interval(np.array([0.1, 0.2, 0.3, 0.4]), np.arange(7.0) / 10, "std")
    assert distinct.dropped == pytest.approx(4**-3 * 7**-6, rel=1e-9)
    same = ratio_interval(np.array([3.0, 3.0, 3.0]), np.array([5.0, 5.0, 5.0]), "std")
    assert same.value is None and same.low is None and same.dropped == pytest.approx(1.0)


def test_below_three_seeds_a_ratio_has_no_interval() -> None:
    ratio = ratio_interval(np.array([1.0, 2.0]), np.array([1.0, 5.0]), "std")
    assert ratio.value == pytest.approx(0.25) and ratio.low is None and ratio.high is None


def test_a_dip_is_below_half_of_the_way_from_the_random_return_to_the_best_so_far() -> None:
    y = np.array(DIPPING[:6])
    assert dip_fraction(y, -200.0, RANDOM) == 0.5
    # half of the best itself (-75) would call every later evaluation a dip
    assert dip_fraction(y, -200.0, 0.0) is None  # -180 is below a random return of 0
    assert dip_fraction(np.array([-900.0, -950.0]), -200.0, RANDOM) is None  # never reached
    assert dip_fraction(np.array([-900.0, -150.0]), -200.0, RANDOM) is None  # no later one
    assert dip_fraction(np.array([0.0, 120.0, 50.0, 70.0, 140.0, 60.0]), 100.0, 0.0) == 0.5


def test_per_method_the_mean_dip_share_and_the_runs_that_ever_dip(group: EnvGroup) -> None:
    rows = _rows(group)
    ddpg, multi = rows["ddpg-param"], rows["multi"]
    assert (ddpg.reached, len(ddpg.dips), ddpg.dipped) == (4, 4, 2)
    # seeds 0 and 1: -700 and -900 dip among 6 later evaluations (the final ones do not)
    assert ddpg.dips[:2] == (2 / 6, 2 / 6) and ddpg.mean_dip == pytest.approx(1 / 6)
    assert (multi.reached, multi.dipped, multi.mean_dip) == (5, 0, 0.0)


def test_the_studys_threshold_replaces_the_settings_files(group: EnvGroup) -> None:
    ddpg = _rows(group, thresholds={ENV: -155.0})["ddpg-param"]
    assert ddpg.threshold == -155.0
    # reached at -150 (the third evaluation): -700 and -900 dip among the 5 after it
    assert ddpg.dips[:2] == (2 / 5, 2 / 5)


def test_the_report_has_a_table_per_env_and_plain_json_records(
    group: EnvGroup, study: studies.Study
) -> None:
    lines = variance_lines(study, {ENV: group})
    assert f"### {ENV}" in lines
    table = [line for line in lines if line.startswith("| ")]
    assert len(table) == 3 and "final std" in table[0] and "multi/method IQR" in table[0]
    ddpg = next(line for line in table if line.startswith("| ddpg-param |"))
    assert "| 4/5 |" in ddpg and "| 0.17 [4] |" in ddpg and "| 2/4 |" in ddpg
    records = variance_records(study, {ENV: group})
    json.dumps(records, allow_nan=False)  # report.json: no NaN or infinity
    r = next(r for r in records if r["algo"] == "ddpg-param")
    assert r["table"] == "variance" and r["final_iqr"] == pytest.approx(200.0)
    ratio = _rows(group)["ddpg-param"].ratios[("final", "std")]
    assert r["final_std_ratio"] == pytest.approx(ratio.value)
    assert isinstance(r["final_iqr_ratio_ci_high_unbounded"], bool)


def test_an_unbounded_ratio_is_null_and_flagged_in_the_records(
    study: studies.Study, tmp_path: Path
) -> None:
    store = Store(str(tmp_path / "flat.db"))
    methods = {_run(store, "multi", s, [-150.0 - 10 * s]): "multi" for s in range(3)}
    methods |= {_run(store, "ddpg-param", s, [-300.0]): "ddpg-param" for s in range(3)}
    groups = {ENV: EnvGroup(ENV, store, "g", methods)}
    (r,) = [r for r in variance_records(study, groups) if r["algo"] == "ddpg-param"]
    json.dumps(r, allow_nan=False)
    assert r["final_std_ratio"] is None and r["final_std_ratio_unbounded"] is True
    assert r["final_std_ratio_ci_high"] is None and r["final_std_ratio_ci_high_unbounded"]
    ddpg = next(line for line in variance_lines(study, groups) if line.startswith("| ddpg"))
    assert "| inf [inf, inf] |" in ddpg


def test_real_runs_scores_are_their_stored_final_returns(tmp_path: Path) -> None:
    db = str(tmp_path / "real.db")
    configs = [
        tiny_config(algo=algo, env=ENV, seed=seed, steps=400, eval_every=200, **extra)
        for algo, extra in (("ddpg-param", {}), ("multi", {"agents": 2}))
        for seed in (0, 1, 2)
    ]
    execute_pack(configs, db, names=[None] * len(configs), group="real")
    store = Store(db, create=False)
    runs = store.runs()
    rows = {r.method: r for r in variance_rows(groups_of_runs(store, runs), "multi")}
    assert set(rows) == {"ddpg-param", "multi"} and rows["multi"].seeds == (0, 1, 2)
    for method, row in rows.items():
        finals = [r.final_return for r in sorted(runs, key=lambda r: r.seed) if r.algo == method]
        assert None not in finals
        assert list(row.scores["final"]) == finals
        stored = np.array(finals, dtype=float)
        assert row.spreads[("final", "std")] == pytest.approx(np.std(stored, ddof=1))
    ratio = rows["ddpg-param"].ratios[("last_quarter", "std")]
    assert ratio.low is not None and ratio.high is not None and ratio.low <= ratio.high
