"""The statistics at few seeds: bootstrap intervals that no rng seed moves in the second
decimal, the exact permutation test beside P(X > Y), success-rate tests, and the
last-quarter score."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy import stats as sps

from mddpg_cli import stats
from mddpg_cli.scores import last_quarter_mean
from mddpg_cli.stats import (
    aggregate_improvement,
    aggregate_iqm,
    exact_split_count,
    fisher_exact_p,
    mean_ci,
    permutation_p_value,
    probability_of_improvement,
    probability_of_improvement_ci,
    wilson_interval,
)

# five seeds of two methods on InvertedDoublePendulum-like returns: overlapping samples
MULTI = [9346.9, 9352.1, 9339.8, 9355.4, 9311.0]
DDPG = [9320.5, 9348.0, 9290.3, 9335.7, 9301.2]
SEEDS = range(5)


def _quantile_of_law(values: list[float], weights: list[float]) -> tuple[float, float]:
    """Percentile interval of a discrete law, straight from its definition: the least value
    whose CDF exceeds 0.025 (and 0.975)."""
    pairs = sorted(zip(values, weights, strict=True))
    ends = []
    for q in (0.025, 0.975):
        cdf = 0.0
        for v, w in pairs:
            cdf += w
            if cdf > q + 1e-12:
                ends.append(v)
                break
    return ends[0], ends[1]


def _spread(intervals: list[tuple[float, float]]) -> float:
    """How far either end moves between the intervals."""
    return float(np.ptp(np.array(intervals), axis=0).max())


# ------------------------------------------------------------------ intervals of P(X > Y)
def test_the_p_interval_ends_are_stable_to_a_hundredth_across_resampling_seeds() -> None:
    intervals = [probability_of_improvement_ci(MULTI, DDPG, seed=s) for s in SEEDS]
    assert _spread(intervals) < 0.005
    low, high = intervals[0]
    assert low < probability_of_improvement(MULTI, DDPG) < high


def test_a_resampled_p_interval_of_17_vs_17_is_stable_to_half_a_hundredth() -> None:
    rng = np.random.default_rng(4)
    x, y = rng.normal(0.2, 1.0, 17), rng.normal(0.0, 1.0, 17)
    assert x.size * y.size > stats.EXACT_PAIRS  # so it is resampled, not counted
    assert _spread([probability_of_improvement_ci(x, y, seed=s) for s in SEEDS]) < 0.005


def test_the_exact_bootstrap_law_of_p_counts_every_resample() -> None:
    x, y = np.array([1.0, 5.0, 3.0, 2.0]), np.array([2.0, 4.0, 4.0])  # ties within and across
    law: dict[float, float] = {}
    for ix in itertools.product(range(x.size), repeat=x.size):
        for iy in itertools.product(range(y.size), repeat=y.size):
            p = round(probability_of_improvement(x[list(ix)], y[list(iy)]), 9)
            law[p] = law.get(p, 0.0) + 1 / (x.size**x.size * y.size**y.size)
    values, probabilities = stats._improvement_law(x, y)
    counted = {round(float(v), 9): float(w) for v, w in zip(values, probabilities, strict=True)}
    assert {v: w for v, w in counted.items() if w > 1e-15} == pytest.approx(law, abs=1e-12)
    assert probability_of_improvement_ci(x, y) == pytest.approx(
        _quantile_of_law(list(law), list(law.values())), abs=1e-9
    )


def test_the_exact_p_interval_is_where_many_resamples_settle(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rng = np.random.default_rng(2)
    x, y = rng.normal(0.3, 1.0, 6), rng.normal(0.0, 1.0, 6)
    exact = probability_of_improvement_ci(x, y)
    monkeypatch.setattr(stats, "EXACT_PAIRS", 0)  # resample instead
    resampled = probability_of_improvement_ci(x, y)
    assert exact == pytest.approx(resampled, abs=1 / 36 + 1e-9)  # within one step of P


def test_the_p_interval_with_fewer_than_2_values_on_a_side_is_the_point() -> None:
    assert probability_of_improvement_ci([3.0], [1.0, 2.0, 4.0]) == (2 / 3, 2 / 3)
    assert probability_of_improvement_ci([1.0, 2.0], [1.5]) == (0.5, 0.5)


def test_the_p_interval_is_the_same_for_the_same_inputs(monkeypatch: pytest.MonkeyPatch) -> None:
    assert probability_of_improvement_ci(MULTI, DDPG) == probability_of_improvement_ci(MULTI, DDPG)
    monkeypatch.setattr(stats, "EXACT_PAIRS", 0)
    assert probability_of_improvement_ci(MULTI, DDPG, seed=3) == probability_of_improvement_ci(
        MULTI, DDPG, seed=3
    )


# ------------------------------------------------------------------ intervals of the mean
def test_the_mean_interval_of_3_values_is_the_quantile_of_all_27_resamples() -> None:
    values = np.array([1.0, 4.0, 10.0])
    means = [float(values[list(i)].mean()) for i in itertools.product(range(3), repeat=3)]
    assert mean_ci(values) == pytest.approx(_quantile_of_law(means, [1 / 27] * 27))


def test_every_distinct_resample_of_3_values_is_counted_once_with_its_probability() -> None:
    rows, probabilities = stats.exact_resamples([3.0, 1.0, 2.0])
    drawn = sorted(tuple(sorted(r)) for r in itertools.product([1.0, 2.0, 3.0], repeat=3))
    distinct = sorted(set(drawn))  # the 27 ordered draws fall into 10 multisets
    assert sorted(tuple(r) for r in rows.tolist()) == distinct
    for row, p in zip(rows.tolist(), probabilities, strict=True):
        assert p == pytest.approx(drawn.count(tuple(row)) / 27)


def test_an_interval_end_that_touches_a_plus_inf_resample_is_plus_inf() -> None:
    values = np.concatenate([np.arange(100.0), np.full(3, np.inf)])  # 2.9% at +inf
    low, high = stats.percentile_interval(values)
    assert high == math.inf  # numpy's interpolation alone gives nan here
    assert low == pytest.approx(np.quantile(np.arange(103.0), 0.025))
    finite = stats.percentile_interval(np.arange(100.0))
    assert tuple(finite) == pytest.approx(np.quantile(np.arange(100.0), [0.025, 0.975]))


@pytest.mark.parametrize("size", [8, 30])  # counted exactly, and resampled
def test_the_mean_interval_agrees_with_scipy_bootstraps_percentile_interval(size: int) -> None:
    values = np.random.default_rng(size).normal(9340.0, 15.0, size)
    reference = sps.bootstrap(
        (values,),
        np.mean,
        n_resamples=200_000,
        method="percentile",
        rng=np.random.default_rng(1),
    ).confidence_interval
    low, high = mean_ci(values)
    width = reference.high - reference.low
    assert abs(low - reference.low) < 0.01 * width
    assert abs(high - reference.high) < 0.01 * width


def test_a_resampled_mean_interval_is_stable_across_resampling_seeds() -> None:
    values = np.random.default_rng(7).normal(0.0, 1.0, 20)  # sd 1: drift in sds
    assert values.size > stats.EXACT_VALUES
    assert _spread([mean_ci(values, seed=s) for s in SEEDS]) < 0.01


def test_the_mean_interval_of_one_value_or_equal_values_is_the_point() -> None:
    assert mean_ci([7.0]) == (7.0, 7.0)
    assert mean_ci([2.5, 2.5, 2.5, 2.5]) == (2.5, 2.5)


@pytest.mark.parametrize("seeds", [3, 10, 12])  # counted exactly, and resampled
def test_a_curve_s_interval_at_each_point_is_the_mean_interval_of_its_values_there(
    seeds: int,
) -> None:
    curves = np.random.default_rng(seeds).normal(-140.0, 20.0, (seeds, 40))  # [seeds, points]
    curves[:, 5] = 1000.0  # every seed at a return cap: no spread, the point itself
    curves[: seeds // 2, 6] = 1000.0  # half the seeds at the cap: ties across resamples
    assert stats.BLOCK < 40  # more points than one block
    low, high = stats.mean_ci_columns(curves)
    for point in range(40):
        alone = mean_ci(curves[:, point])
        assert (low[point], high[point]) == pytest.approx(alone, rel=1e-12, abs=1e-9), point
    assert low[5] == high[5] == 1000.0


# ---------------------------------------------------------------- aggregates over envs
def test_the_vectorized_iqm_is_scipys_trim_mean_row_by_row() -> None:
    for size in range(1, 14):
        rows = np.random.default_rng(size).normal(size=(5, size))
        expected = [sps.trim_mean(r, 0.25) for r in rows]
        assert stats._iqm_rows(rows) == pytest.approx(expected, rel=1e-12)


def test_the_aggregate_iqm_interval_is_stable_across_resampling_seeds() -> None:
    rng = np.random.default_rng(5)
    per_env = [rng.normal(0.8, 0.1, 10) for _ in range(4)]
    intervals = [aggregate_iqm(per_env, seed=s)[1:] for s in SEEDS]
    assert _spread(intervals) < 0.001  # type: ignore[arg-type]


def test_the_exact_aggregate_improvement_is_where_stratified_resampling_settles(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rng = np.random.default_rng(6)
    pairs = [(rng.normal(0.8, 0.1, n), rng.normal(0.75, 0.1, m)) for n, m in [(5, 5), (4, 6)]]
    exact = aggregate_improvement(pairs)
    monkeypatch.setattr(stats, "EXACT_PAIRS", 0)  # the stratified bootstrap instead
    resampled = aggregate_improvement(pairs)
    assert exact[0] == resampled[0]
    assert exact[1:] == pytest.approx(resampled[1:], abs=1 / 50 + 1e-9)  # one step of 5 vs 5


# ------------------------------------------------------------------ permutation test
def _brute_force_p_value(x: list[float], y: list[float]) -> float:
    pooled, n = x + y, len(x)
    observed = abs(probability_of_improvement(x, y) - 0.5)
    hits = total = 0
    for chosen in itertools.combinations(range(len(pooled)), n):
        rest = [pooled[i] for i in range(len(pooled)) if i not in chosen]
        p = probability_of_improvement([pooled[i] for i in chosen], rest)
        hits += abs(p - 0.5) >= observed - 1e-12
        total += 1
    return hits / total


def test_the_exact_permutation_test_of_fully_separated_5_vs_5_is_2_in_252() -> None:
    assert permutation_p_value([6.0, 7.0, 8.0, 9.0, 10.0], [1.0, 2.0, 3.0, 4.0, 5.0]) == 2 / 252


def test_identical_samples_have_p_value_1() -> None:
    assert permutation_p_value(MULTI, MULTI) == 1.0


@pytest.mark.parametrize(
    ("x", "y"),
    [
        ([1.0, 2.0, 2.0, 5.0], [2.0, 3.0, 3.0]),  # 4 vs 3 with ties within and across
        ([4.0, 4.0, 4.0], [4.0, 1.0, 7.0, 4.0]),
        (MULTI, DDPG),
    ],
)
def test_the_exact_p_value_equals_a_brute_force_loop_over_all_splits(
    x: list[float], y: list[float]
) -> None:
    assert permutation_p_value(x, y) == pytest.approx(_brute_force_p_value(x, y), abs=1e-12)


def test_without_ties_the_p_value_of_10_vs_10_is_scipys_exact_mann_whitney() -> None:
    rng = np.random.default_rng(8)
    x, y = rng.normal(0.8, 1.0, 10), rng.normal(0.0, 1.0, 10)
    expected = sps.mannwhitneyu(x, y, method="exact").pvalue  # symmetric null: same p
    assert permutation_p_value(x, y) == pytest.approx(expected, rel=1e-9)


def test_beyond_int64_splits_the_p_value_is_a_seeded_monte_carlo_estimate() -> None:
    rng = np.random.default_rng(9)
    x, y = rng.normal(0.3, 1.0, 40), rng.normal(0.0, 1.0, 40)
    assert exact_split_count(40, 40) > stats.EXACT_SPLITS
    p = permutation_p_value(x, y)
    assert p == permutation_p_value(x, y)  # a fixed seed: the same estimate
    assert p == pytest.approx(sps.mannwhitneyu(x, y).pvalue, abs=0.01)


def test_the_split_count_is_the_binomial_coefficient() -> None:
    assert exact_split_count(10, 10) == 184_756
    assert exact_split_count(5, 5) == 252


# ---------------------------------------------------------------------- success rates
def test_fisher_exact_of_10_of_10_against_0_of_10_counts_both_extreme_tables() -> None:
    assert fisher_exact_p(10, 10, 0, 10) == pytest.approx(2 / math.comb(20, 10))


def test_fisher_exact_of_equal_rates_is_1() -> None:
    assert fisher_exact_p(3, 10, 3, 10) == pytest.approx(1.0)


def test_fisher_exact_refuses_more_successes_than_trials() -> None:
    with pytest.raises(ValueError):
        fisher_exact_p(11, 10, 0, 10)


def test_wilson_interval_of_0_of_10() -> None:
    low, high = wilson_interval(0, 10)
    assert low == 0.0 and high == pytest.approx(0.2775, abs=1e-4)


def test_wilson_interval_of_10_of_10() -> None:
    low, high = wilson_interval(10, 10)
    assert low == pytest.approx(0.7225, abs=1e-4) and high == 1.0


def test_wilson_interval_of_5_of_10_is_symmetric_about_a_half() -> None:
    low, high = wilson_interval(5, 10)
    assert (low, high) == pytest.approx((0.2366, 0.7634), abs=1e-4)


# ---------------------------------------------------------------------- robust score
def test_last_quarter_mean_uses_the_last_quarter_of_evaluations() -> None:
    assert last_quarter_mean(np.arange(10.0)) == 8.5  # 10 // 4 = 2: evaluations 8 and 9
    assert last_quarter_mean(np.arange(12.0)) == 10.0  # 9, 10 and 11


def test_last_quarter_mean_of_fewer_than_4_evaluations_is_the_last_one() -> None:
    assert last_quarter_mean(np.array([1.0, 2.0, 30.0])) == 30.0
