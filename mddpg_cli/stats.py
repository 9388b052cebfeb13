"""Statistics over seeds, read from the store through pandas.

Definitions follow rliable (Agarwal et al., 2021) where it has one: the
interquartile mean (IQM) of the runs' final scores, the probability of
improvement P(X > Y) (the Mann-Whitney U statistic over n * m), aggregates over
tasks with stratified bootstrap intervals, and percentile
bootstrap confidence intervals (scipy.stats.bootstrap).

Intervals need seeds: below `MIN_SEEDS` there is none (the bootstrap of two seeds only
spans their min and max, which is no 95% interval), and below `FEW_SEEDS` one is rough
(the percentile bootstrap is too narrow at so few); `interval_quality` says which.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike
from scipy import stats as sps

CONFIDENCE = 0.95
RESAMPLES = 2000
X_COLUMNS = {"env_steps": "env_steps", "agent_steps": "agent_steps", "wall": "wall_s"}
MIN_SEEDS = 3  # fewer seeds: no interval
FEW_SEEDS = 5  # fewer seeds: a rough interval, marked as such


def interval_quality(seeds: int) -> Literal["none", "rough", "ok"]:
    """What `seeds` seeds allow: no interval, a rough one, or a sound one."""
    if seeds < MIN_SEEDS:
        return "none"
    return "rough" if seeds < FEW_SEEDS else "ok"


def mean_ci(values: ArrayLike, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap 95% interval of the mean (a point when there is one value)."""
    values = np.asarray(values, dtype=float)
    if values.size < 2 or np.all(values == values[0]):
        m = float(values.mean())
        return m, m
    res = sps.bootstrap(
        (values,),
        np.mean,
        confidence_level=CONFIDENCE,
        n_resamples=RESAMPLES,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def iqm(values: ArrayLike) -> float:
    """Interquartile mean: the mean of the middle 50% of the scores."""
    return float(sps.trim_mean(np.asarray(values, dtype=float), 0.25))


def probability_of_improvement(x: ArrayLike, y: ArrayLike) -> float:
    """P(X > Y) + P(X = Y) / 2 over all pairs of runs (rliable's definition, one task)."""
    x, y = np.asarray(x, dtype=float)[:, None], np.asarray(y, dtype=float)[None, :]
    return float(np.mean(x > y) + 0.5 * np.mean(x == y))


def probability_of_improvement_ci(x: ArrayLike, y: ArrayLike, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap 95% interval of P(X > Y), each sample resampled on its own."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if min(x.size, y.size) < 2:
        p = probability_of_improvement(x, y)
        return p, p
    res = sps.bootstrap(
        (x, y),
        lambda a, b: probability_of_improvement(a, b),
        paired=False,
        vectorized=False,
        confidence_level=CONFIDENCE,
        n_resamples=RESAMPLES,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    low, high = res.confidence_interval.low, res.confidence_interval.high
    p = probability_of_improvement(x, y)
    return (p, p) if math.isnan(low) else (float(low), float(high))


def area_under_curve(x: np.ndarray, y: np.ndarray) -> float:
    """The curve's mean height over its x-range (trapezoids): the return averaged over training."""
    if len(x) < 2:
        return float(y[0]) if len(y) else math.nan
    return float(np.trapezoid(y, x) / (x[-1] - x[0]))


def steps_to_threshold(x: np.ndarray, y: np.ndarray, threshold: float) -> float | None:
    """The first x at which y reaches the threshold, or None."""
    hits = np.flatnonzero(np.asarray(y) >= threshold)
    return float(x[hits[0]]) if hits.size else None


def until(x: np.ndarray, y: np.ndarray, at: float) -> tuple[np.ndarray, np.ndarray]:
    """The curve up to x = `at`, ending on its value there (linear between evaluations).

    `at` must lie within the curve's range: a curve is never extrapolated."""
    if not x[0] <= at <= x[-1]:
        raise ValueError(f"{at} is outside the curve's range [{x[0]}, {x[-1]}]")
    keep = x < at
    return np.append(x[keep], at), np.append(y[keep], np.interp(at, x, y))


def shared_range(
    runs: pd.DataFrame, evals: pd.DataFrame, x: str = "env_steps"
) -> dict[str, tuple[float, float]]:
    """Per env, the stretch of the clock `x` that every run's evaluations cover: from the
    latest first evaluation to the earliest last one (empty where start > end)."""
    by_run = evals.groupby("run_id")[X_COLUMNS[x]]
    ends = runs.assign(
        first=runs["run_id"].map(by_run.min()), last=runs["run_id"].map(by_run.max())
    ).dropna(subset=["first", "last"])
    spans = ends.groupby("env_id").agg(start=("first", "max"), end=("last", "min"))
    return {str(env): (float(r.start), float(r.end)) for env, r in spans.iterrows()}


@dataclass(frozen=True)
class Row:
    env: str
    algo: str
    seeds: int
    at: float  # where on the clock the runs are compared
    scores: tuple[float, ...]  # each run's evaluation return at `at`, by seed
    final_mean: float
    ci_low: float | None  # None below MIN_SEEDS seeds
    ci_high: float | None
    iqm: float
    auc: float
    threshold: float | None
    reached: int  # runs that reached the threshold
    steps_to_threshold: float | None  # median over the runs that reached it


def summarize(
    runs: pd.DataFrame,
    evals: pd.DataFrame,
    thresholds: dict[str, float | None],
    x: str,
    at: dict[str, float],
) -> list[Row]:
    """One row per env x algo over its seeds, from the `runs` and `evals` frames.

    Every run of an env is cut at the same point of the clock `x` (env steps, agent
    steps or wall time): `at[env]`. Its score is its evaluation return there, its AUC
    and steps to the threshold are over the curve up to there. Every run's evaluations
    must cover that point (`shared_range`).
    """
    rows = []
    column = X_COLUMNS[x]
    evals = evals.sort_values(["run_id", column])
    for (env, algo), group in runs.sort_values("seed").groupby(["env_id", "algo"], sort=True):
        finals, aucs, hits = [], [], []
        threshold = thresholds.get(str(env))
        for run_id in group["run_id"]:
            curve = evals[evals["run_id"] == run_id]
            if curve.empty:
                continue
            x_all, y_all = curve[column].to_numpy(float), curve["mean_return"].to_numpy(float)
            xs, ys = until(x_all, y_all, at[str(env)])
            finals.append(ys[-1])
            aucs.append(area_under_curve(xs, ys))
            inside = x_all <= at[str(env)]
            if threshold is not None:
                hit = steps_to_threshold(x_all[inside], y_all[inside], threshold)
                if hit is not None:
                    hits.append(hit)
        if not finals:
            continue
        final = np.array(finals)
        low, high = mean_ci(final) if len(final) >= MIN_SEEDS else (None, None)
        rows.append(
            Row(
                str(env),
                str(algo),
                len(final),
                at[str(env)],
                tuple(float(v) for v in final),
                float(final.mean()),
                low,
                high,
                iqm(final),
                float(np.mean(aucs)),
                threshold,
                len(hits),
                float(np.median(hits)) if hits else None,
            )
        )
    return rows


# ------------------------------------------- aggregates over envs (stratified bootstrap)
def normalized(scores: np.ndarray, random_return: float, best_return: float) -> np.ndarray:
    """Scores on a scale where a random policy is 0 and the stated best return is 1."""
    return (np.asarray(scores, float) - random_return) / (best_return - random_return)


def _stratified(
    strata: Sequence[tuple[np.ndarray, ...]],
    statistic: Callable[[Sequence[tuple[np.ndarray, ...]]], float],
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile bootstrap 95% interval of `statistic` over tasks, resampling the runs of
    every task (and every sample in it) on their own: the stratified bootstrap of rliable."""
    rng = np.random.default_rng(seed)
    values = np.empty(RESAMPLES)
    for i in range(RESAMPLES):
        values[i] = statistic(
            [tuple(rng.choice(a, size=a.size, replace=True) for a in task) for task in strata]
        )
    alpha = (1 - CONFIDENCE) / 2
    return float(np.quantile(values, alpha)), float(np.quantile(values, 1 - alpha))


def aggregate_iqm(per_env: list[np.ndarray], seed: int = 0) -> tuple[float, float, float]:
    """IQM of the normalized scores of all runs of all envs, with its stratified interval."""

    def statistic(tasks: Sequence[tuple[np.ndarray, ...]]) -> float:
        return iqm(np.concatenate([t[0] for t in tasks]))

    strata = [(np.asarray(v, float),) for v in per_env]
    return (statistic(strata), *_stratified(strata, statistic, seed))


def aggregate_improvement(
    pairs: list[tuple[np.ndarray, np.ndarray]], seed: int = 0
) -> tuple[float, float, float]:
    """P(X > Y) averaged over envs (each env's runs of X against its runs of Y), with its
    stratified interval. Rank-based, so it needs no normalization."""

    def statistic(tasks: Sequence[tuple[np.ndarray, ...]]) -> float:
        return float(np.mean([probability_of_improvement(x, y) for x, y in tasks]))

    strata = [(np.asarray(x, float), np.asarray(y, float)) for x, y in pairs]
    return (statistic(strata), *_stratified(strata, statistic, seed))
