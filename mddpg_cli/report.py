"""The comparison of a group: per env x method over seeds, from the store.

`group_report` computes it as plain records (for JSON and CSV); `render` lays it out
for a terminal: one table per env with the methods side by side, so it fits 80
columns. Intervals follow the seed rule of `stats`: none below 3 seeds, marked rough
below 5, with a legend line saying why.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from rich.console import Console, Group, RenderableType
from rich.text import Text

from mddpg_cli import stats
from mddpg_cli.axes import CLOCKS
from mddpg_cli.curves import evaluated
from mddpg_cli.errors import MddpgError
from mddpg_cli.scores import Row, shared_range, summarize
from mddpg_cli.settings import score_range, threshold
from mddpg_cli.store import RunFilter, Store
from mddpg_cli.tables import Column, fitted_table

CHALLENGER = "multi"
ROUGH = "*"
FIELDS = [
    "env_id",
    "method",
    "algo",
    "seeds",
    "x",
    "at",
    "scored_at",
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
AGGREGATE = "aggregate"  # the env_id of the aggregate's rows in JSON and CSV
NO_CI_WHY = (
    f"no CI: fewer than {stats.MIN_SEEDS} seeds; the bootstrap of 2 seeds spans only their "
    "min and max, which is not a 95% interval."
)
ROUGH_WHY = (
    f"{ROUGH} {stats.MIN_SEEDS} or {stats.FEW_SEEDS - 1} seeds: a rough interval (the "
    f"percentile bootstrap is too narrow at so few); {stats.FEW_SEEDS} or more make it sound."
)


@dataclass
class Aggregate:
    """One method over every env of the report that has a score range (random, best)."""

    algo: str
    envs: int
    runs: int
    iqm: float  # of the normalized scores of all its runs
    iqm_low: float
    iqm_high: float
    p_improvement: float | None  # P(multi > algo) averaged over the envs
    p_low: float | None
    p_high: float | None
    p_value: float | None = None  # its exact stratified permutation test


# The aggregate's columns in CSV beyond the per-env ones (method, algo, iqm, ...).
AGGREGATE_FIELDS = [f.name for f in fields(Aggregate) if f.name not in FIELDS]


@dataclass
class Report:
    group: str
    finished: int
    total: int
    x: str  # the clock the runs are compared on
    records: list[dict[str, Any]]  # one per env x method, keys FIELDS
    run_ids: list[int]
    rows: list[Row]
    aggregate: list[Aggregate]
    methods: dict[int, str]  # run id -> the method it is a run of (the rows' "algo")

    def script_records(self) -> list[dict[str, Any]]:
        """What JSON and CSV print: the per env x method records, then the aggregate's."""
        return self.records + aggregate_records(self.aggregate, self.x, self.algos())

    def algos(self) -> dict[str, str]:
        """method -> its algo."""
        return {r["method"]: r["algo"] for r in self.records}


def aggregate_records(
    rows: list[Aggregate], x: str, algos: Mapping[str, str] | None = None
) -> list[dict[str, Any]]:
    """One record per method, env_id "aggregate": `method` its name, `algo` its algo
    (`algos`: method -> algo; without it, the method is its algo); iqm is the IQM of the
    normalized scores (iqm_low/high its interval), p_improvement the mean over envs of
    P(multi > method) (p_low/high its interval)."""
    records = []
    for a in rows:
        rest = {k: v for k, v in vars(a).items() if k != "algo"}
        algo = (algos or {}).get(a.algo, a.algo)
        records.append({"x": x, "env_id": AGGREGATE, "method": a.algo, "algo": algo, **rest})
    return records


def group_report(store: Store, group: str, x: str = "env_steps", at: float | None = None) -> Report:
    """The group's finished runs compared per env at one point of the clock `x`: `at` for
    every env, by default each env's furthest point all its runs' evaluations reach (with
    equal budgets, the budget)."""
    runs = store.runs(RunFilter(group=group))
    if not runs:
        raise MddpgError(
            f"no runs in group {group!r} in {store.target}; `mddpg groups` lists the groups."
        )
    return compare_runs(store, group, {r.id: r.algo for r in runs}, x, at)


def compare_runs(
    store: Store,
    name: str,
    methods: dict[int, str],
    x: str = "env_steps",
    at: float | None = None,
    *,
    challenger: str = CHALLENGER,
    thresholds: dict[str, float] | None = None,
) -> Report:
    """`methods` (run id -> the method it is a run of) compared per env and method, as
    `group_report` does; a study names its methods itself (multi-n5, ...)."""
    ids = list(methods)
    found = evaluated(store, ids)
    algo_of = {methods[int(r)]: a for r, a in found.runs[["run_id", "algo"]].values}
    finished = found.runs.assign(algo=found.runs["run_id"].map(methods))
    envs = set(found.runs["env_id"]) | set(found.others["env_id"])
    limits = {env: threshold(env) for env in envs}
    limits.update(thresholds or {})
    spans = shared_range(finished, found.evals, x)
    _check_points(spans, x, at)
    points = {env: end if at is None else at for env, (_, end) in spans.items()}
    rows = summarize(finished, found.evals, limits, x, points)
    if not rows:
        raise MddpgError(f"group {name!r} has no finished run with an evaluation yet.")
    records = []
    for row in rows:
        p, p_low, p_high, p_seeds = _improvement(rows, row, challenger)
        records.append(
            {
                "env_id": row.env,
                "method": row.algo,  # the study's name of the method (compare: the algo)
                "algo": algo_of.get(row.algo, row.algo),
                "seeds": row.seeds,
                "x": x,
                "at": row.at,
                "scored_at": list(row.scored_at),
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
    every = aggregate(rows, challenger)
    return Report(name, found.finished, len(ids), x, records, ids, rows, every, methods)


def _check_points(spans: dict[str, tuple[float, float]], x: str, at: float | None) -> None:
    """Refuse a point of the clock outside some run's evaluations (no extrapolation), and
    a clock on which some env's runs share no stretch at all."""
    clock = CLOCKS[x].words
    for env, (start, end) in spans.items():
        if start > end:
            raise MddpgError(
                f"the {env} runs' evaluations share no stretch of {clock}: one run's end "
                f"({_bound(end, up=False)}) comes before another's first evaluation "
                f"({_bound(start, up=True)}); compare on another clock (--x) or evaluate "
                "more often (eval_every)."
            )
        if at is not None and at > end:
            raise MddpgError(
                f"--at {at:g} is past the last evaluation of some {env} run "
                f"({_bound(end, up=False)} {clock}); give at most {_bound(end, up=False)}, "
                "or leave --at out."
            )
        if at is not None and at < start:
            raise MddpgError(
                f"--at {at:g} is before the first evaluation of some {env} run "
                f"({_bound(start, up=True)} {clock}); give at least {_bound(start, up=True)}."
            )


def _bound(value: float, up: bool) -> str:
    """A bound to print that is itself inside: whole steps as they are, seconds rounded
    inwards to 0.01."""
    if value == int(value):
        return str(int(value))
    return f"{(math.ceil if up else math.floor)(value * 100) / 100:.2f}"


def _improvement(
    rows: list[Row], row: Row, challenger: str = CHALLENGER
) -> tuple[float | None, float | None, float | None, int]:
    """P(challenger > row's method) on row's env, its interval (None below MIN_SEEDS on
    either side), and the fewer seeds of the two."""
    mine = _row(rows, row.env, challenger)
    if row.algo == challenger or mine is None:
        return None, None, None, 0
    seeds = min(mine.seeds, row.seeds)
    p = stats.probability_of_improvement(mine.scores, row.scores)
    if seeds < stats.MIN_SEEDS:
        return p, None, None, seeds
    low, high = stats.probability_of_improvement_ci(mine.scores, row.scores)
    return p, low, high, seeds


def _row(rows: list[Row], env: str, algo: str) -> Row | None:
    return next((r for r in rows if r.env == env and r.algo == algo), None)


def aggregate(rows: list[Row], challenger: str = CHALLENGER) -> list[Aggregate]:
    """Per method, over the envs whose settings file gives a score range: the IQM of the
    normalized scores and P(multi > method), both with stratified bootstrap intervals
    (Agarwal et al., 2021), and P's exact stratified permutation p. The IQM pools the
    runs, so an env weighs by its seeds (equal where the grid gave every cell the same
    seeds). Empty unless at least 2 such envs have the method, every one with at least
    MIN_SEEDS seeds."""
    ranges = {r.env: score_range(r.env) for r in rows}
    result = []
    for algo in dict.fromkeys(r.algo for r in rows):
        mine = [r for r in rows if r.algo == algo and ranges[r.env] is not None]
        if len(mine) < 2 or min(r.seeds for r in mine) < stats.MIN_SEEDS:
            continue
        scores = [stats.normalized(np.array(r.scores), *ranges[r.env]) for r in mine]  # type: ignore[misc]
        value, low, high = stats.aggregate_iqm(scores)
        pairs = [
            (np.array(c.scores), np.array(r.scores))
            for r in mine
            if (c := _row(rows, r.env, challenger)) is not None and c.seeds >= stats.MIN_SEEDS
        ]
        p = stats.aggregate_improvement(pairs) if algo != challenger and pairs else None
        exact = stats.stratified_permutation_p_value(pairs) if p is not None else None  # type: ignore[arg-type]
        result.append(
            Aggregate(
                algo,
                len(mine),
                sum(r.seeds for r in mine),
                value,
                low,
                high,
                p_improvement=p[0] if p is not None else None,
                p_low=p[1] if p is not None else None,
                p_high=p[2] if p is not None else None,
                p_value=exact,
            )
        )
    return result


def _fmt(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def interval_cell(low: float | None, high: float | None, quality: str, digits: int = 1) -> str:
    """`[low, high]`, marked when rough; `no CI` when there are too few seeds for one."""
    if quality == "none" or low is None or high is None:
        return "no CI"
    mark = ROUGH if quality == "rough" else ""
    return f"[{low:.{digits}f}, {high:.{digits}f}]{mark}"


def render(report: Report, console: Console) -> RenderableType:
    """One table per env (statistics down, methods across), the aggregate over envs when
    there is one, and the legend they need."""
    clock = CLOCKS[report.x].words
    parts: list[RenderableType] = [
        Text(
            f"group {report.group}: deterministic eval return over seeds at equal {clock} "
            f"({report.finished}/{report.total} runs finished)"
        )
    ]
    used: set[str] = set()
    for env in dict.fromkeys(r["env_id"] for r in report.records):
        rows = [r for r in report.records if r["env_id"] == env]
        limit = rows[0]["threshold"]
        unit = "s" if report.x == "wall" else "steps"
        reach_label = f"{unit} to threshold" if limit is None else f"{unit} to {limit:g}"
        labels = ["seeds", "mean", "95% CI", "IQM", "AUC", reach_label]
        labels.append(f"P({CHALLENGER} > method)")
        columns = [Column("", labels)]
        for r in rows:
            used |= {r["ci_quality"], r["p_ci_quality"]}
            ci = interval_cell(r["ci_low"], r["ci_high"], r["ci_quality"])
            columns.append(
                Column(
                    r["method"],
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
        title = f"{env} at {rows[0]['at']:,.0f} {clock}"
        parts += [Text(""), fitted_table(console, title, columns)]
    if report.aggregate:
        parts += [Text(""), aggregate_table(report.aggregate, console)]
    legend = [why for kind, why in (("none", NO_CI_WHY), ("rough", ROUGH_WHY)) if kind in used]
    if legend:
        parts += [Text(""), *(Text(line) for line in legend)]
    return Group(*parts)


def aggregate_table(rows: list[Aggregate], console: Console) -> RenderableType:
    labels = ["envs", "runs", "IQM", "95% CI", f"P({CHALLENGER} > method)", "95% CI"]
    columns = [Column("", labels)]
    for a in rows:
        p = "-" if a.p_improvement is None else f"{a.p_improvement:.2f}"
        p_ci = "-" if a.p_low is None else f"[{a.p_low:.2f}, {a.p_high:.2f}]"
        iqm_ci = f"[{a.iqm_low:.2f}, {a.iqm_high:.2f}]"
        values = [str(a.envs), str(a.runs), f"{a.iqm:.2f}", iqm_ci, p, p_ci]
        columns.append(Column(a.algo, values, justify="right"))
    title = "all envs: normalized score (0 = random policy, 1 = best return), stratified bootstrap"
    return fitted_table(console, title, columns)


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
