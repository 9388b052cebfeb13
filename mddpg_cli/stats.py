"""Statistics over seeds, read from the store through pandas.

Definitions follow rliable (Agarwal et al., 2021) where it has one: the
interquartile mean (IQM) of the runs' final scores, the probability of
improvement P(X > Y) (the Mann-Whitney U statistic over n * m), and percentile
bootstrap confidence intervals (scipy.stats.bootstrap).

Intervals need seeds: below `MIN_SEEDS` there is none (the bootstrap of two seeds only
spans their min and max, which is no 95% interval), and below `FEW_SEEDS` one is rough
(the percentile bootstrap is too narrow at so few); `interval_quality` says which.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pandas as pd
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


def mean_ci(values: np.ndarray, seed: int = 0) -> tuple[float, float]:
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


def iqm(values: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% of the scores."""
    return float(sps.trim_mean(np.asarray(values, dtype=float), 0.25))


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """P(X > Y) + P(X = Y) / 2 over all pairs of runs (rliable's definition, one task)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    u = sps.mannwhitneyu(x, y, alternative="two-sided").statistic
    return float(u / (x.size * y.size))


def probability_of_improvement_ci(
    x: np.ndarray, y: np.ndarray, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap 95% interval of P(X > Y), each sample resampled on its own."""
    if min(len(x), len(y)) < 2:
        p = probability_of_improvement(x, y)
        return p, p
    res = sps.bootstrap(
        (np.asarray(x, float), np.asarray(y, float)),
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


@dataclass(frozen=True)
class Row:
    env: str
    algo: str
    seeds: int
    final_mean: float
    ci_low: float | None  # None below MIN_SEEDS seeds
    ci_high: float | None
    iqm: float
    auc: float
    threshold: float | None
    reached: int  # runs that reached the threshold
    steps_to_threshold: float | None  # median over the runs that reached it


def summarize(
    runs: pd.DataFrame, evals: pd.DataFrame, thresholds: dict[str, float | None]
) -> list[Row]:
    """One row per env x algo over its seeds, from the `runs` and `evals` frames."""
    rows = []
    evals = evals.sort_values(["run_id", "env_steps"])
    for (env, algo), group in runs.groupby(["env_id", "algo"], sort=True):
        finals, aucs, hits = [], [], []
        threshold = thresholds.get(str(env))
        for run_id in group["run_id"]:
            curve = evals[evals["run_id"] == run_id]
            if curve.empty:
                continue
            x, y = curve["env_steps"].to_numpy(float), curve["mean_return"].to_numpy(float)
            finals.append(y[-1])
            aucs.append(area_under_curve(x, y))
            if threshold is not None:
                hit = steps_to_threshold(x, y, threshold)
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


def final_scores(runs: pd.DataFrame, evals: pd.DataFrame, env: str, algo: str) -> np.ndarray:
    ids = runs[(runs["env_id"] == env) & (runs["algo"] == algo)]["run_id"]
    last = evals[evals["run_id"].isin(ids)].sort_values("env_steps").groupby("run_id").tail(1)
    return last["mean_return"].to_numpy(float)
