"""A run's scores on its evaluation curve (its return at a point of a clock, AUC, steps to
a threshold, the last-quarter mean), every one made of returns its evaluations had, and
the comparison table's rows: per env and method, those scores over seeds with the
statistics of `stats`."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from mddpg_cli.axes import CLOCKS
from mddpg_cli.stats import MIN_SEEDS, iqm, mean_ci


def last_quarter_mean(y: np.ndarray) -> float:
    """The mean of the last quarter of a run's evaluations (at least the last one): a
    score less at the mercy of one evaluation than the final return. The same definition
    as the tuning script's, kept identical."""
    tail = y[-max(1, len(y) // 4) :]
    return float(np.mean(tail))


def area_under_curve(x: np.ndarray, y: np.ndarray) -> float:
    """The curve's mean height over its x-range, each evaluation's return held until the
    next one (a step curve: no height between evaluations that no policy had)."""
    if len(x) < 2:
        return float(y[0]) if len(y) else math.nan
    return float(np.sum(y[:-1] * np.diff(x)) / (x[-1] - x[0]))


def steps_to_threshold(x: np.ndarray, y: np.ndarray, threshold: float) -> float | None:
    """The first x at which y reaches the threshold, or None."""
    hits = np.flatnonzero(np.asarray(y) >= threshold)
    return float(x[hits[0]]) if hits.size else None


def until(x: np.ndarray, y: np.ndarray, at: float) -> tuple[np.ndarray, np.ndarray]:
    """The curve's evaluations up to x = `at`, ending at `at` on the last evaluation at or
    before it: a run's score at a point is a return its policy had there, never a blend
    of two evaluations.

    `at` must lie within the curve's range: a curve is never extrapolated."""
    if not x[0] <= at <= x[-1]:
        raise ValueError(f"{at} is outside the curve's range [{x[0]}, {x[-1]}]")
    keep = x <= at
    xs, ys = x[keep], y[keep]
    if xs[-1] < at:
        xs, ys = np.append(xs, at), np.append(ys, ys[-1])
    return xs, ys


def scored_at(x: np.ndarray, at: float) -> float:
    """Where on the clock the evaluation that `until` scores a run by was taken."""
    return float(x[x <= at][-1])


def shared_range(
    runs: pd.DataFrame, evals: pd.DataFrame, x: str = "env_steps"
) -> dict[str, tuple[float, float]]:
    """Per env, the stretch of the clock `x` that every run's evaluations cover: from the
    latest first evaluation to the earliest last one (empty where start > end)."""
    by_run = evals.groupby("run_id")[CLOCKS[x].column]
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
    scores: tuple[float, ...]  # each run's last evaluation return at or before `at`, by seed
    scored_at: tuple[float, float]  # the earliest and latest of those evaluations' points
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
    steps or wall time): `at[env]`. Its score is its last evaluation return at or before
    there, its AUC and steps to the threshold are over the curve up to there. Every
    run's evaluations must cover that point (`shared_range`).
    """
    rows = []
    column = CLOCKS[x].column
    evals = evals.sort_values(["run_id", column])
    for (env, algo), group in runs.sort_values("seed").groupby(["env_id", "algo"], sort=True):
        finals, aucs, hits, points = [], [], [], []
        threshold = thresholds.get(str(env))
        for run_id in group["run_id"]:
            curve = evals[evals["run_id"] == run_id]
            if curve.empty:
                continue
            x_all, y_all = curve[column].to_numpy(float), curve["mean_return"].to_numpy(float)
            xs, ys = until(x_all, y_all, at[str(env)])
            finals.append(ys[-1])
            points.append(scored_at(x_all, at[str(env)]))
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
                (min(points), max(points)),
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
