"""Statistics over seeds: the bootstrap intervals of the tables and of a figure's band,
P(X > Y) and its exact tests, and the aggregates over envs.

Definitions follow rliable (Agarwal et al., 2021) where it has one: the
interquartile mean (IQM) of the runs' final scores, the probability of
improvement P(X > Y) (the Mann-Whitney U statistic over n * m), aggregates over
tasks with stratified bootstrap intervals, and percentile bootstrap confidence
intervals (the 2.5% and 97.5% quantiles of the resampled statistic, as
scipy.stats.bootstrap's "percentile" method).

At few seeds the bootstrap distribution is counted exactly (every distinct resample
with its probability: the limit of infinitely many resamples, which no rng seed moves);
beyond, it is resampled, vectorized: `RESAMPLES` resamples drawn as index matrices a
chunk at a time, the statistic computed for a whole chunk at once. Either way an
interval's ends are stable in the second decimal (see `RESAMPLES`), where 2,000
resamples let one end of P(X > Y) move by 0.12. The interval of the mean comes point
by point too (`mean_ci_columns`): a figure's band is the tables' interval at each x.

Beside P(X > Y) there is its exact permutation test (`permutation_p_value`), and for
success rates Fisher's exact test and the Wilson interval.

Intervals need seeds: below `MIN_SEEDS` there is none (the bootstrap of two seeds only
spans their min and max, which is no 95% interval), and below `FEW_SEEDS` one is rough
(the percentile bootstrap is too narrow at so few); `interval_quality` says which.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable, Iterator, Sequence
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats as sps
from scipy.special import gammaln

CONFIDENCE = 0.95
# Resampled intervals (a mean of more than EXACT_VALUES values, the aggregates' IQM, a
# P(X > Y) of more than EXACT_PAIRS pairs) are the quantiles of RESAMPLES resamples, where
# 2,000 let one end of P(X > Y) move by 0.12. Measured: the most an end moved over rng
# seeds 0..4, on 10 random data sets each: the mean of 11 or 20 values 0.007 standard
# deviations of the values; the aggregate IQM over 4 envs of 5 or 10 runs (normalized)
# 0.0006; P(X > Y) of 20 vs 20 0.0025 and its mean over 4 envs 0.0012. The exact
# intervals (below) do not move: P(X > Y) of 5 vs 5 values is the same at every seed.
RESAMPLES = 200_000
CHUNK = 4000  # resamples drawn at once: bounds the index matrices' memory
BLOCK = 32  # a curve's points bootstrapped at once: bounds their resamples' memory
LAW_CELLS = 4096  # cells an exact law's values are binned into before its quantiles
CELLS = 1_000_000  # pair comparisons held at once by P(X > Y) of a chunk
# Up to these sizes the bootstrap distribution is counted exactly instead (the limit of
# infinitely many resamples, no seed, no drift): a statistic of so few values takes few
# values, and a resampled end near a jump of its CDF flips a whole step between seeds
# (at 200,000 resamples: 0.08 standard deviations for the mean of 5 values, 0.01 for
# P(X > Y) of 10 vs 10).
EXACT_VALUES = 10  # the mean: C(2n - 1, n) resamples, 92,378 at 10 values (about 0.1 s)
EXACT_PAIRS = 256  # P(X > Y): n m pairs (16 vs 16 in under 0.1 s)
EXACT_GRID = 20_000  # the mean of P(X > Y) over envs: points of its common grid
# The exact permutation distribution is counted in int64, which holds C(n + m, n) below
# this (n + m up to 66 at even sides); beyond it the p-value is a Monte Carlo estimate.
EXACT_SPLITS = 2**63 - 1
PERMUTATIONS = 200_000  # Monte Carlo splits beyond EXACT_SPLITS
MIN_SEEDS = 3  # fewer seeds: no interval
FEW_SEEDS = 5  # fewer seeds: a rough interval, marked as such


def interval_quality(seeds: int) -> Literal["none", "rough", "ok"]:
    """What `seeds` seeds allow: no interval, a rough one, or a sound one."""
    if seeds < MIN_SEEDS:
        return "none"
    return "rough" if seeds < FEW_SEEDS else "ok"


# ------------------------------------------------------------- the vectorized bootstrap
def percentile_interval(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The percentile bootstrap interval of the resampled statistic `values` [...,
    resamples]: its central quantiles (linear interpolation, as np.percentile in
    scipy.stats.bootstrap). An end whose interpolation touches a +inf resample is +inf
    (numpy's interpolation would give nan there)."""
    alpha = (1 - CONFIDENCE) / 2
    with np.errstate(invalid="ignore"):  # inf - inf beside a +inf resample: set below
        low, high = np.quantile(values, [alpha, 1 - alpha], axis=-1)
    if np.isposinf(values).any():
        upper = np.quantile(values, [alpha, 1 - alpha], axis=-1, method="higher")
        low = np.where(np.isposinf(upper[0]), np.inf, low)
        high = np.where(np.isposinf(upper[1]), np.inf, high)
    return low, high


def _draws(rng: np.random.Generator, sizes: Sequence[int]) -> Iterator[list[np.ndarray]]:
    """RESAMPLES resamples of samples of `sizes`, a chunk at a time: per sample, the
    indices drawn [chunk, size] (a resample per row)."""
    for start in range(0, RESAMPLES, CHUNK):
        rows = min(CHUNK, RESAMPLES - start)
        yield [rng.integers(0, size, size=(rows, size)) for size in sizes]


def resampled(
    samples: Sequence[np.ndarray],
    statistic: Callable[[list[np.ndarray]], np.ndarray],
    seed: int,
) -> np.ndarray:
    """`statistic` of RESAMPLES resamples [RESAMPLES], every sample resampled with
    replacement on its own: the one resampler of every bootstrap here (and of the
    variance's ratio of spreads).

    `statistic` takes one [chunk, size] array per sample (a resample per row) and gives
    the chunk's [chunk] values. The draws depend only on `seed` and the samples' sizes,
    so the same inputs give the same resamples."""
    rng = np.random.default_rng(seed)
    draws = _draws(rng, [a.size for a in samples])
    return np.concatenate(
        [statistic([a[d] for a, d in zip(samples, chunk, strict=True)]) for chunk in draws]
    )


def _bootstrap(
    samples: Sequence[np.ndarray],
    statistic: Callable[[list[np.ndarray]], np.ndarray],
    seed: int,
) -> tuple[float, float]:
    """Percentile interval of `statistic` over the resamples of `samples` (`resampled`)."""
    low, high = percentile_interval(resampled(samples, statistic, seed))
    return float(low), float(high)


def _drawn_counts(n: int, seed: int) -> np.ndarray:
    """The RESAMPLES resamples of n values that `_bootstrap` draws with `seed`, as each
    resample's draw count of each value [RESAMPLES, n] (floats, for a product)."""
    rng = np.random.default_rng(seed)
    chunks = []
    for (draws,) in _draws(rng, [n]):
        rows = draws.shape[0]
        flat = (draws + n * np.arange(rows)[:, None]).ravel()
        chunks.append(np.bincount(flat, minlength=rows * n).reshape(rows, n))
    return np.concatenate(chunks).astype(float)


def _iqm_rows(a: np.ndarray) -> np.ndarray:
    """The IQM of every row: scipy.stats.trim_mean(row, 0.25), for all rows at once."""
    cut = int(0.25 * a.shape[1])  # trim_mean's cut: floor(0.25 n) from each end
    return np.sort(a, axis=1)[:, cut : a.shape[1] - cut].mean(axis=1)


def _improvement_rows(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) + P(X = Y) / 2 of every row pair of x [B, n] and y [B, m], a block of
    rows at a time so that no more than CELLS comparisons are held at once."""
    out = np.empty(x.shape[0])
    block = max(1, CELLS // (x.shape[1] * y.shape[1]))
    for start in range(0, x.shape[0], block):
        a = x[start : start + block, :, None]
        b = y[start : start + block, None, :]
        out[start : start + block] = (a > b).mean(axis=(1, 2)) + 0.5 * (a == b).mean(axis=(1, 2))
    return out


def mean_ci(values: ArrayLike, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap 95% interval of the mean (a point when there is one value
    or all values are equal, where every resample has the same mean).

    Up to EXACT_VALUES values the bootstrap distribution is counted exactly (`seed`
    unused); beyond, RESAMPLES resamples drawn with `seed`. It is `mean_ci_columns` of
    one column, the interval a figure's band has where a curve's runs take `values`."""
    low, high = mean_ci_columns(np.asarray(values, dtype=float)[:, None], seed)
    return float(low[0]), float(high[0])


def mean_ci_columns(values: ArrayLike, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """`mean_ci` of every column of `values` [values, columns] (a curve's runs at each
    of its points), vectorized, BLOCK columns at a time.

    Every column gets the same resamples as `mean_ci` of it alone, each resample's mean
    a product of its draw counts with the values, so the same interval up to the last
    bits of those means (BLAS may sum a block of columns in another order than one)."""
    values = np.asarray(values, dtype=float)
    n = values.shape[0]
    by_column = np.ascontiguousarray(values.T)  # a column's values in a row
    low, high = by_column.mean(axis=1), by_column.mean(axis=1)  # where no value differs
    spread = np.flatnonzero((by_column != by_column[:, :1]).any(axis=1))  # [] below 2 values
    if not spread.size:
        return low, high
    exact = n <= EXACT_VALUES
    counts, probabilities = _resample_counts(n) if exact else (_drawn_counts(n, seed), None)
    for start in range(0, len(spread), BLOCK):
        block = spread[start : start + BLOCK]
        means = by_column[block] @ counts.T / n  # [block, resamples]
        if probabilities is not None:
            low[block], high[block] = _law_intervals(means, probabilities)
        else:
            low[block], high[block] = percentile_interval(means)
    return low, high


@functools.cache
def _resample_counts(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Every distinct resample of n values, as its draw count of each value [K, n], and
    its probability (multinomial: n! / prod(c!) / n ** n). The draw counts are the
    compositions of n into n parts: stars and bars, n - 1 bars among 2n - 1 places."""
    k = math.comb(2 * n - 1, n - 1)
    flat = itertools.chain.from_iterable(itertools.combinations(range(2 * n - 1), n - 1))
    bars = np.fromiter(flat, dtype=np.int64, count=k * (n - 1)).reshape(k, n - 1)
    edges = np.concatenate([np.full((k, 1), -1), bars, np.full((k, 1), 2 * n - 1)], axis=1)
    counts = np.diff(edges, axis=1) - 1
    log_p = gammaln(n + 1) - gammaln(counts + 1).sum(axis=1) - n * math.log(n)
    counts = counts.astype(float)  # for products with values (exact: small whole numbers)
    counts.flags.writeable = False  # cached: shared by every call
    probabilities = np.exp(log_p)
    probabilities.flags.writeable = False
    return counts, probabilities


def exact_resamples(values: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Every distinct resample of `values` (up to EXACT_VALUES of them) as a row of its
    values in ascending order [K, n], with its probability [K]: the exact bootstrap
    distribution of any statistic of one sample is the statistic of these rows."""
    ordered = np.sort(np.asarray(values, dtype=float))
    n = ordered.size
    if n > EXACT_VALUES:
        raise ValueError(f"{n} values: more than {EXACT_VALUES} are resampled, not counted")
    counts, probabilities = _resample_counts(n)
    ends = np.cumsum(counts, axis=1)  # row k: its first c_1 draws are value 1, and so on
    which = (ends[:, None, :] <= np.arange(n)[None, :, None]).sum(axis=2)  # [K, n]
    return ordered[which], probabilities


def iqm(values: ArrayLike) -> float:
    """Interquartile mean: the mean of the middle 50% of the scores."""
    return float(sps.trim_mean(np.asarray(values, dtype=float), 0.25))


def probability_of_improvement(x: ArrayLike, y: ArrayLike) -> float:
    """P(X > Y) + P(X = Y) / 2 over all pairs of runs (rliable's definition, one task)."""
    x, y = np.asarray(x, dtype=float)[:, None], np.asarray(y, dtype=float)[None, :]
    return float(np.mean(x > y) + 0.5 * np.mean(x == y))


def probability_of_improvement_ci(x: ArrayLike, y: ArrayLike, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap 95% interval of P(X > Y), each sample resampled on its own
    (a point when a side has fewer than 2 values: nothing to resample there).

    P(X > Y) lives on a grid of steps 1 / (2 n m), so a resampled end sits on a step and,
    where the 2.5% or 97.5% point of the bootstrap distribution falls close to a jump of
    its CDF, flips to the next step from one rng seed to another (at 200,000 resamples,
    one step of 0.01 in 4 of 10 sets of 10 vs 10 values). Up to EXACT_PAIRS pairs the
    bootstrap distribution is therefore counted exactly instead (`_improvement_law`, the
    limit of infinitely many resamples, which needs no seed); beyond, it is resampled."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if min(x.size, y.size) < 2:
        p = probability_of_improvement(x, y)
        return p, p
    if x.size * y.size <= EXACT_PAIRS:
        values, probabilities = _improvement_law(x, y)
        return _law_quantiles(values, probabilities)
    return _bootstrap([x, y], lambda s: _improvement_rows(s[0], s[1]), seed)


def _improvement_law(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The exact bootstrap distribution of P(X > Y): its values and their probabilities.

    A resample is a count of draws of every value; its doubled U adds, per draw of an x,
    twice the y draws below it plus those equal to it. Scanning the pooled values upwards
    with the state (x draws so far, y draws so far, doubled U so far), a value's draw counts
    multiply the state's probability by the multinomial factor (share ** c / c!), and all
    values tied with one another share one step ((k / n) ** c / c! for k tied x values)."""
    n, m = x.size, y.size
    top = 2 * n * m
    _, inverse = np.unique(np.concatenate([x, y]), return_inverse=True)
    tied_x = np.bincount(inverse[:n], minlength=inverse.max() + 1)
    tied_y = np.bincount(inverse[n:], minlength=inverse.max() + 1)
    law = np.zeros((n + 1, m + 1, top + 1))  # [x draws, y draws, doubled U]
    law[0, 0, 0] = 1.0
    for kx, ky in zip(tied_x.tolist(), tied_y.tolist(), strict=True):
        step = np.zeros_like(law)
        for cy in range(m + 1) if ky else [0]:
            for cx in range(n + 1) if kx else [0]:
                weight = (kx / n) ** cx / math.factorial(cx) * (ky / m) ** cy / math.factorial(cy)
                if cx == 0:  # y draws only: U is unchanged
                    step[:, cy:, :] += weight * law[:, : m + 1 - cy, :]
                    continue
                for b in range(m + 1 - cy):  # each x draw beats the b y draws below
                    gain = cx * (2 * b + cy)
                    step[cx:, b + cy, gain:] += weight * law[: n + 1 - cx, b, : top + 1 - gain]
        law = step
    probabilities = law[n, m] * math.factorial(n) * math.factorial(m)
    return np.arange(top + 1) / top, probabilities


def _law_intervals(values: np.ndarray, probabilities: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The percentile interval of each row of `values` [rows, K], each a discrete
    distribution of K outcomes with `probabilities` [K] (`_law_quantiles`)."""
    ends = np.array([_law_quantiles(row, probabilities) for row in values])  # [rows, 2]
    return ends[:, 0], ends[:, 1]


def _law_quantiles(values: np.ndarray, probabilities: np.ndarray) -> tuple[float, float]:
    """The percentile interval of one discrete distribution: for each quantile q, the least
    value whose CDF exceeds q, which is where the resampled quantile settles as the
    resamples grow (the tolerance keeps a CDF that equals q in exact arithmetic below it).

    Without sorting all K values: they fall into LAW_CELLS equal cells between their min
    and max (in value order, ties in one cell); the cells' masses say which cell the CDF
    passes q in, and only that cell's values are sorted."""
    low, high = values.min(), values.max()
    scale = LAW_CELLS / (high - low) if high > low else 0.0
    cell = ((values - low) * scale).astype(np.intp)  # never falls as the value grows
    below = np.cumsum(np.bincount(cell, probabilities))  # the CDF at each cell's top
    alpha = (1 - CONFIDENCE) / 2
    ends = []
    for q in (alpha + 1e-12, 1 - alpha + 1e-12):
        passing = min(int(np.count_nonzero(below <= q)), below.size - 1)
        mine = np.flatnonzero(cell == passing)
        order = np.argsort(values[mine], kind="stable")
        cdf = (below[passing - 1] if passing else 0.0) + np.cumsum(probabilities[mine][order])
        first = min(int(np.searchsorted(cdf, q, side="right")), mine.size - 1)
        ends.append(float(values[mine[order[first]]]))
    return ends[0], ends[1]


# ------------------------------------------------------------ tests of a difference
def exact_split_count(n: int, m: int) -> int:
    """How many ways the pooled n + m values split into n for X and m for Y."""
    return math.comb(n + m, n)


def permutation_p_value(x: ArrayLike, y: ArrayLike) -> float:
    """Two-sided permutation p-value of P(X > Y) - 0.5 (the Mann-Whitney U, ties half).

    Under exchangeability every split of the pooled values into n for X and m for Y is
    as likely; p is the fraction of splits whose |U / (n m) - 0.5| is at least the
    observed one. U is a rank sum, and the pooled (mid)ranks are the same in every split,
    so the splits' statistics are counted exactly, all C(n + m, n) of them, by a dynamic
    programme over the doubled midranks (integers, so no float tolerance is needed): no
    enumeration, and exact up to C(n + m, n) = EXACT_SPLITS (about 9.2e18) while the
    count takes under about a second. Beyond that it is a Monte Carlo estimate over
    PERMUTATIONS random splits drawn with rng seed 0, (b + 1) / (PERMUTATIONS + 1) with b
    the splits at least as extreme (the observed split counted, so it is never 0)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.size == 0 or y.size == 0:
        raise ValueError("a permutation test needs values on both sides")
    if y.size < x.size:  # count subsets of the smaller side: |U - nm/2| is symmetric
        x, y = y, x
    n, m = x.size, y.size
    ranks = np.rint(2 * sps.rankdata(np.concatenate([x, y]))).astype(np.int64)
    centre = n * (n + 1) + n * m  # twice the rank sum of X where U = nm / 2
    observed = abs(int(ranks[:n].sum()) - centre)
    # n doubled ranks, each at most 2 (n + m), sum to at most top: the table's width
    total, top = exact_split_count(n, m), 2 * n * (n + m)
    if total > EXACT_SPLITS or (n + m) * (n + 1) * (top + 1) > 200 * CELLS:  # work bound
        return _monte_carlo_p_value(ranks, n, centre, observed)
    counts = _rank_sum_counts(ranks, n, top)
    sums = np.arange(top + 1)
    extreme = int(counts[np.abs(sums - centre) >= observed].sum())
    return extreme / total


def _rank_sum_counts(ranks: np.ndarray, n: int, top: int) -> np.ndarray:
    """How many n-subsets of the doubled `ranks` have each doubled rank sum 0..top."""
    # ways[k, t]: subsets of k of the values seen so far with doubled rank sum t
    ways = np.zeros((n + 1, top + 1), dtype=np.int64)
    ways[0, 0] = 1
    for r in ranks:
        ways[1:, r:] += ways[:-1, : top + 1 - r].copy()
    return ways[n]


def stratified_permutation_p_value(pairs: list[tuple[ArrayLike, ArrayLike]]) -> float:
    """Two-sided exact p of the mean over envs of P(X > Y) - 0.5, X's and Y's runs
    exchangeable within each env (a stratified permutation test): each env's null law of
    its P is counted as `permutation_p_value` counts it, and the mean's law is their
    convolution on the common grid of 1 / lcm(2 n m) (as `aggregate_improvement`)."""
    strata = [(np.asarray(x, float), np.asarray(y, float)) for x, y in pairs]
    observed = np.mean([probability_of_improvement(x, y) for x, y in strata])
    steps = [2 * x.size * y.size for x, y in strata]
    grid = math.lcm(*steps)
    law = np.ones(1)
    for (x, y), step in zip(strata, steps, strict=True):
        n, m = x.size, y.size
        ranks = np.rint(2 * sps.rankdata(np.concatenate([x, y]))).astype(np.int64)
        counts = _rank_sum_counts(ranks, n, 2 * n * (n + m))
        doubled_u = np.arange(counts.size) - n * (n + 1)  # 2 U = doubled rank sum - n (n + 1)
        keep = (counts > 0) & (doubled_u >= 0)
        spread = np.zeros(grid + 1)
        np.add.at(spread, doubled_u[keep] * (grid // step), counts[keep] / math.comb(n + m, n))
        law = np.convolve(law, spread)
    means = np.arange(law.size) / (len(strata) * grid)
    tolerance = 0.5 / (len(strata) * grid)  # half a grid step: the grid is exact
    far = np.abs(means - 0.5) >= abs(observed - 0.5) - tolerance
    return float(min(1.0, law[far].sum()))


def _monte_carlo_p_value(ranks: np.ndarray, n: int, centre: int, observed: int) -> float:
    """permutation_p_value's estimate from PERMUTATIONS random splits (rng seed 0)."""
    rng = np.random.default_rng(0)
    extreme = 0
    for start in range(0, PERMUTATIONS, CHUNK):
        rows = min(CHUNK, PERMUTATIONS - start)
        splits = rng.permuted(np.broadcast_to(ranks, (rows, ranks.size)), axis=1)
        extreme += int(np.count_nonzero(np.abs(splits[:, :n].sum(axis=1) - centre) >= observed))
    return (extreme + 1) / (PERMUTATIONS + 1)


def fisher_exact_p(successes_a: int, n_a: int, successes_b: int, n_b: int) -> float:
    """Two-sided Fisher exact p-value that two success rates differ (a / n_a vs b / n_b)."""
    for s, n in ((successes_a, n_a), (successes_b, n_b)):
        if not 0 <= s <= n:
            raise ValueError(f"{s} successes of {n} trials")
    table = [[successes_a, n_a - successes_a], [successes_b, n_b - successes_b]]
    return float(sps.fisher_exact(table, alternative="two-sided").pvalue)


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a success rate: unlike the normal (Wald) interval it is
    not a point at 0 or n successes, and stays within [0, 1]."""
    if n < 1 or not 0 <= successes <= n:
        raise ValueError(f"{successes} successes of {n} trials")
    z = float(sps.norm.ppf(1 - (1 - confidence) / 2))
    rate = successes / n
    scale = 1 + z * z / n
    centre = (rate + z * z / (2 * n)) / scale
    half = z * math.sqrt(rate * (1 - rate) / n + z * z / (4 * n * n)) / scale
    # at 0 or n successes an end is exactly 0 or 1; float rounding would leave 1e-17
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return low, high


# ------------------------------------------- aggregates over envs (stratified bootstrap)
def normalized(scores: np.ndarray, random_return: float, best_return: float) -> np.ndarray:
    """Scores on a scale where a random policy is 0 and the stated best return is 1."""
    return (np.asarray(scores, float) - random_return) / (best_return - random_return)


def _stratified(
    strata: Sequence[tuple[np.ndarray, ...]],
    statistic: Callable[[list[tuple[np.ndarray, ...]]], np.ndarray],
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile bootstrap 95% interval of `statistic` over tasks, resampling the runs of
    every task (and every sample in it) on their own: the stratified bootstrap of rliable.

    `statistic` takes the tasks with every sample a [chunk, runs] array (a resample per
    row) and gives the chunk's [chunk] values."""
    shape = [len(task) for task in strata]
    flat = [a for task in strata for a in task]

    def regrouped(resampled: list[np.ndarray]) -> np.ndarray:
        it = iter(resampled)
        return statistic([tuple(next(it) for _ in range(k)) for k in shape])

    return _bootstrap(flat, regrouped, seed)


def aggregate_iqm(per_env: list[np.ndarray], seed: int = 0) -> tuple[float, float, float]:
    """IQM of the normalized scores of all runs of all envs, with its stratified interval."""

    def statistic(tasks: list[tuple[np.ndarray, ...]]) -> np.ndarray:
        return _iqm_rows(np.concatenate([t[0] for t in tasks], axis=1))

    strata = [(np.asarray(v, float),) for v in per_env]
    value = iqm(np.concatenate([s[0] for s in strata]))
    return (value, *_stratified(strata, statistic, seed))


def aggregate_improvement(
    pairs: list[tuple[np.ndarray, np.ndarray]], seed: int = 0
) -> tuple[float, float, float]:
    """P(X > Y) averaged over envs (each env's runs of X against its runs of Y), with its
    stratified interval. Rank-based, so it needs no normalization.

    The envs are resampled independently, so the mean's bootstrap distribution is the
    convolution of theirs: counted exactly where every env has at most EXACT_PAIRS pairs
    and their common grid at most EXACT_GRID points (`seed` unused), else resampled."""

    def statistic(tasks: list[tuple[np.ndarray, ...]]) -> np.ndarray:
        return np.mean([_improvement_rows(x, y) for x, y in tasks], axis=0)

    strata = [(np.asarray(x, float), np.asarray(y, float)) for x, y in pairs]
    value = float(np.mean([probability_of_improvement(x, y) for x, y in strata]))
    # each env's P is its doubled U over 2 n m: on a grid of 1 / lcm(2 n m) they all add
    steps = [2 * x.size * y.size for x, y in strata]
    grid = math.lcm(*steps)
    small = strata and max(x.size * y.size for x, y in strata) <= EXACT_PAIRS
    if small and len(strata) * grid <= EXACT_GRID:
        law = np.ones(1)
        for (x, y), step in zip(strata, steps, strict=True):
            _, probabilities = _improvement_law(x, y)
            spread = np.zeros(grid + 1)
            spread[:: grid // step] = probabilities  # doubled U = u at u * grid / step
            law = np.convolve(law, spread)
        values = np.arange(law.size) / (len(strata) * grid)
        return (value, *_law_quantiles(values, law))
    return (value, *_stratified(strata, statistic, seed))
