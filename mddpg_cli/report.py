"""The comparison of a group: per env x method over seeds, from the store.

`group_report` computes it as plain records (for JSON and CSV); `render` lays it out
for a terminal: one table per env with the methods side by side, so it fits 80
columns. Intervals follow the seed rule of `stats`: none below 3 seeds, marked rough
below 5, with a legend line saying why.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import pandas as pd
from rich.console import Console, Group, RenderableType
from rich.text import Text

from mddpg_cli import stats
from mddpg_cli.errors import MddpgError
from mddpg_cli.experiments import threshold
from mddpg_cli.store import RunFilter, Store, read_frame
from mddpg_cli.tables import Column, fitted_table

CHALLENGER = "multi"
ROUGH = "*"
FIELDS = [
    "env_id",
    "algo",
    "seeds",
    "final_mean",
    "ci_low",
    "ci_high",
    "ci_quality",
    "iqm",
    "auc",
    "threshold",
    "reached",
    "steps_to_threshold",
    "p_improvement",
    "p_ci_low",
    "p_ci_high",
    "p_ci_quality",
]
NO_CI_WHY = (
    f"no CI: fewer than {stats.MIN_SEEDS} seeds; the bootstrap of 2 seeds spans only their "
    "min and max, which is not a 95% interval."
)
ROUGH_WHY = (
    f"{ROUGH} {stats.MIN_SEEDS} or {stats.FEW_SEEDS - 1} seeds: a rough interval (the "
    f"percentile bootstrap is too narrow at so few); {stats.FEW_SEEDS} or more make it sound."
)


@dataclass
class Report:
    group: str
    finished: int
    total: int
    records: list[dict[str, Any]]  # one per env x method, keys FIELDS
    run_ids: list[int]


def group_report(store: Store, group: str) -> Report:
    runs = store.runs(RunFilter(group=group))
    if not runs:
        raise MddpgError(
            f"no runs in group {group!r} in {store.target}; `mddpg groups` lists the groups."
        )
    ids = [r.id for r in runs]
    run_frame = read_frame(store, "runs", ids)
    evals = read_frame(store, "evals", ids)
    finished = run_frame[run_frame["status"] == "finished"]
    thresholds = {env: threshold(env) for env in run_frame["env_id"].unique()}
    rows = stats.summarize(finished, evals, thresholds)
    if not rows:
        raise MddpgError(f"group {group!r} has no finished run with an evaluation yet.")
    records = []
    for row in rows:
        p, p_low, p_high, p_seeds = _improvement(finished, evals, row.env, row.algo)
        records.append(
            {
                "env_id": row.env,
                "algo": row.algo,
                "seeds": row.seeds,
                "final_mean": row.final_mean,
                "ci_low": row.ci_low,
                "ci_high": row.ci_high,
                "ci_quality": stats.interval_quality(row.seeds),
                "iqm": row.iqm,
                "auc": row.auc,
                "threshold": row.threshold,
                "reached": row.reached,
                "steps_to_threshold": row.steps_to_threshold,
                "p_improvement": p,
                "p_ci_low": p_low,
                "p_ci_high": p_high,
                "p_ci_quality": None if p is None else stats.interval_quality(p_seeds),
            }
        )
    return Report(group, len(finished), len(runs), records, ids)


def _improvement(
    runs: pd.DataFrame, evals: pd.DataFrame, env: str, algo: str
) -> tuple[float | None, float | None, float | None, int]:
    """P(multi > algo), its interval (None below MIN_SEEDS on either side), the fewer seeds."""
    if algo == CHALLENGER:
        return None, None, None, 0
    mine = stats.final_scores(runs, evals, env, CHALLENGER)
    theirs = stats.final_scores(runs, evals, env, algo)
    if not len(mine) or not len(theirs):
        return None, None, None, 0
    seeds = min(len(mine), len(theirs))
    p = stats.probability_of_improvement(mine, theirs)
    if seeds < stats.MIN_SEEDS:
        return p, None, None, seeds
    low, high = stats.probability_of_improvement_ci(mine, theirs)
    return p, low, high, seeds


def _fmt(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def interval_cell(low: float | None, high: float | None, quality: str, digits: int = 1) -> str:
    """`[low, high]`, marked when rough; `no CI` when there are too few seeds for one."""
    if quality == "none" or low is None or high is None:
        return "no CI"
    mark = ROUGH if quality == "rough" else ""
    return f"[{low:.{digits}f}, {high:.{digits}f}]{mark}"


def render(report: Report, console: Console) -> RenderableType:
    """One table per env (statistics down, methods across) and the legend it needs."""
    parts: list[RenderableType] = [
        Text(
            f"group {report.group}: final deterministic eval return over seeds "
            f"({report.finished}/{report.total} runs finished)"
        )
    ]
    used: set[str] = set()
    for env in dict.fromkeys(r["env_id"] for r in report.records):
        rows = [r for r in report.records if r["env_id"] == env]
        limit = rows[0]["threshold"]
        reach_label = "steps to threshold" if limit is None else f"steps to {limit:.0f}"
        labels = ["seeds", "final mean", "95% CI", "IQM", "AUC", reach_label]
        labels.append(f"P({CHALLENGER} > method)")
        columns = [Column("", labels)]
        for r in rows:
            used |= {r["ci_quality"], r["p_ci_quality"]}
            ci = interval_cell(r["ci_low"], r["ci_high"], r["ci_quality"])
            columns.append(
                Column(
                    r["algo"],
                    [
                        str(r["seeds"]),
                        _fmt(r["final_mean"]),
                        ci,
                        _fmt(r["iqm"]),
                        _fmt(r["auc"]),
                        _reach(r),
                        _p_cell(r),
                    ],
                    justify="right",
                )
            )
        parts += [Text(""), fitted_table(console, env, columns)]
    legend = [why for kind, why in (("none", NO_CI_WHY), ("rough", ROUGH_WHY)) if kind in used]
    if legend:
        parts += [Text(""), *(Text(line) for line in legend)]
    return Group(*parts)


def _reach(r: dict[str, Any]) -> str:
    if r["threshold"] is None:
        return "-"
    if r["reached"] == 0:
        return "not reached"
    return f"{r['steps_to_threshold']:.0f} ({r['reached']}/{r['seeds']})"


def _p_cell(r: dict[str, Any]) -> str:
    if r["p_improvement"] is None:
        return "-"
    interval = interval_cell(r["p_ci_low"], r["p_ci_high"], r["p_ci_quality"], digits=2)
    return f"{r['p_improvement']:.2f} {interval}"
