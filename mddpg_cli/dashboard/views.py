"""What each dashboard page shows, read from read-only stores as JSON-able dicts.

Figures come from the same code as `mddpg plot` and `study report` (`curves.lines`: the
mean over seeds and its 95% band; the tables: `report.compare_runs` and
`study_report.build`), so a live page and a written report never disagree. A run whose
database says `running` but whose process on this host is gone shows as interrupted
(the dashboard writes nothing, so the database keeps saying running until a command
that may write opens it).
"""

from __future__ import annotations

import functools
import hashlib
import math
import socket
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import func, select

from mddpg_cli import curves, report, stats, study_report
from mddpg_cli.axes import CLOCKS
from mddpg_cli.curves import EnvGroup
from mddpg_cli.errors import MddpgError
from mddpg_cli.models import Episode, Evaluation, RunRow
from mddpg_cli.settings import threshold
from mddpg_cli.store import RunFilter, Store, process_alive, read_frame
from mddpg_cli.study_file import Param, Study, short
from mddpg_cli.verdicts import p_text

# The clocks a page offers: each of the figures' clocks but the pack loop's counter.
PAGE_CLOCKS = ("env_steps", "agent_steps", "wall")
RATE_EPISODES = 20  # a running run's rate: over its last this many episodes
DASHES = {"-": "solid", "--": "dash", ":": "dot", "-.": "dashdot"}  # matplotlib -> Plotly


class NotFound(MddpgError):
    """A run, group, study or database that the dashboard does not have (HTTP 404)."""


@dataclass
class Database:
    """One run database the dashboard reads, by its key in the pages' addresses."""

    key: str
    label: str  # its file name, or its URL without the password
    store: Store


@dataclass
class StudySource:
    """A study file the dashboard shows, with read-only stores of its databases."""

    key: str
    study: Study
    stores: dict[str, Store] = field(default_factory=dict)  # database path -> its store

    def store(self, path: str) -> Store:
        if path not in self.stores:
            self.stores[path] = Store(path, create=False, read_only=True)
        return self.stores[path]


def label_of(store: Store) -> str:
    """A database as the pages name it: its file's name, or its URL without a password."""
    from sqlalchemy import make_url

    url = make_url(store.url)
    if url.get_backend_name() == "sqlite" and url.database:
        return Path(url.database).name
    return url.render_as_string(hide_password=True)


# ------------------------------------------------------------------ small conversions
def floats(values: Iterable[Any] | None) -> list[float | None]:
    """Numbers as JSON takes them: NaN and None as null."""
    if values is None:
        return []
    out: list[float | None] = []
    for v in values:
        f = None if v is None else float(v)
        out.append(None if f is None or math.isnan(f) else f)
    return out


def _num(value: float | None, digits: int = 1) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:,.{digits}f}"


def fingerprint(store: Store, *, group: str | None = None, run_id: int | None = None) -> str:
    """What changes whenever a run of the group (or the run, or the database) writes an
    episode or ends: one query of the runs table, hashed."""
    query = select(RunRow.id, RunRow.status, RunRow.episodes, RunRow.final_return)
    if group is not None:
        query = query.where(RunRow.group_name == group)
    if run_id is not None:
        query = query.where(RunRow.id == run_id)
    with store.engine.connect() as con:
        rows = con.execute(query.order_by(RunRow.id)).all()
    return hash_of(rows)


def evaluations_fingerprint(store: Store, group: str) -> str:
    """What changes whenever a run of the group writes an evaluation or ends (what a
    group's figure and table are made of; its episodes are not)."""
    counts = (
        select(Evaluation.run_id, func.count().label("n")).group_by(Evaluation.run_id).subquery()
    )
    query = (
        select(RunRow.id, RunRow.status, counts.c.n)
        .outerjoin(counts, counts.c.run_id == RunRow.id)
        .where(RunRow.group_name == group)
        .order_by(RunRow.id)
    )
    with store.engine.connect() as con:
        return hash_of(con.execute(query).all())


def hash_of(value: Any) -> str:
    """A short hash of a value's repr: a page's version."""
    return hashlib.sha1(repr(value).encode()).hexdigest()[:16]


class Cache:
    """Values computed from the database, kept until their fingerprint changes: a page of
    a finished study is computed once, a live one again only where runs wrote."""

    def __init__(self) -> None:
        self._values: dict[tuple[Any, ...], tuple[str, Any]] = {}
        self._lock = threading.RLock()

    def get(self, key: tuple[Any, ...], version: str, compute: Callable[[], Any]) -> Any:
        with self._lock:  # one computation at a time: the machine is busy training
            kept = self._values.get(key)
            if kept is not None and kept[0] == version:
                return kept[1]
            value = compute()
            self._values[key] = (version, value)
            return value


# ------------------------------------------------------------------ the runs table
HOST = socket.gethostname()


def live_status(run: RunRow) -> str:
    """The run's status, with `running` of a process on this host that is gone shown as
    interrupted."""
    if run.status == "running" and run.host == HOST and not process_alive(run.pid, run.pid_start):
        return "interrupted"
    return run.status


def recent_rate(store: Store, run: RunRow) -> float | None:
    """A running run's env steps per second over its last episodes (its whole run's rate
    before it has two)."""
    query = (
        select(Episode.env_steps, Episode.wall_s)
        .where(Episode.run_id == run.id)
        .order_by(Episode.index.desc())
        .limit(RATE_EPISODES)
    )
    with store.engine.connect() as con:
        points = con.execute(query).all()
    if len(points) >= 2:
        steps, wall = points[0][0] - points[-1][0], points[0][1] - points[-1][1]
        if wall > 0 and steps > 0:
            return steps / wall
    return run.env_steps / run.wall_s if run.wall_s > 0 else None


def run_record(db: Database, run: RunRow) -> dict[str, Any]:
    status = live_status(run)
    rate = recent_rate(db.store, run) if status == "running" else None
    left = (run.budget - run.env_steps) / rate if rate else None
    return {
        "db": db.key,
        "id": run.id,
        "name": run.name,
        "group": run.group_name,
        "env": run.env_id,
        "algo": run.algo,
        "seed": run.seed,
        "agents": run.agents,
        "status": status,
        "env_steps": run.env_steps,
        "budget": run.budget,
        "progress": run.env_steps / run.budget if run.budget else None,
        "rate": rate,
        "left_s": left,
        "final_return": run.final_return,
        "best_return": run.best_return,
        "started_at": run.started_at.isoformat(sep=" ", timespec="seconds"),
        "wall_s": run.wall_s,
    }


def runs_page(dbs: list[Database], studies: list[StudySource]) -> dict[str, Any]:
    """Every run of every database, its groups, and the studies."""
    runs, groups = [], []
    for db in dbs:
        rows = db.store.runs()
        runs += [run_record(db, r) for r in rows]
        for name in sorted({r.group_name for r in rows if r.group_name}):
            mine = [r for r in rows if r.group_name == name]
            groups.append(
                {
                    "db": db.key,
                    "name": name,
                    "runs": len(mine),
                    "finished": sum(r.status == "finished" for r in mine),
                    "running": sum(live_status(r) == "running" for r in mine),
                    "envs": sorted({r.env_id for r in mine}),
                }
            )
    return {
        "databases": [{"key": db.key, "label": db.label} for db in dbs],
        "studies": [
            {"key": s.key, "name": s.study.name, "path": str(s.study.path)} for s in studies
        ],
        "runs": runs,
        "groups": groups,
    }


# ------------------------------------------------------------------ one run
def find_run(db: Database, run_id: int) -> RunRow:
    try:
        return db.store.get_run(run_id)
    except MddpgError:
        raise NotFound(f"no run {run_id} in {db.label}; the runs page lists them.") from None


def run_page(db: Database, run_id: int) -> dict[str, Any]:
    """A run's curves on every clock: evaluations, training episodes (each agent's too),
    the selected agent, sigma and distance; its resolved config."""
    run = find_run(db, run_id)
    episodes = read_frame(db.store, "episodes", [run_id], clocks=True).sort_values("idx")
    evals = read_frame(db.store, "evals", [run_id], clocks=True).sort_values("idx")
    agents = read_frame(db.store, "agents", [run_id])
    per_agent = []
    if agents["agent"].nunique() > 1:
        table = agents.pivot(index="episode", columns="agent", values="episode_return")
        table = table.reindex(episodes["idx"].to_numpy())
        per_agent = [floats(table[a].to_numpy()) for a in table.columns]
    delta = run.config.get("delta") if run.algo in curves.PARAMETER_NOISE else None
    return {
        "run": run_record(db, run),
        "message": run.message,
        "pack": run.pack,
        "config": run.config,
        "threshold": threshold(run.env_id),
        "delta": delta,
        "frames": db.store.has_policy(run_id, "final"),
        "evals": {
            **_clocks(evals),
            "mean": floats(evals["mean_return"]),
            "std": floats(evals["std_return"]),
        },
        "episodes": {
            **_clocks(episodes),
            "return": floats(episodes["episode_return"]),
            "selected": [int(a) for a in episodes["selected_agent"]],
            "sigma": floats(episodes["sigma"]),
            "distance": floats(episodes["distance"]),
            "complete": [None if c is None else bool(c) for c in episodes["complete"]],
        },
        "agents": per_agent,
    }


def _clocks(frame: Any) -> dict[str, list[float | None]]:
    return {clock: floats(frame[CLOCKS[clock].column]) for clock in PAGE_CLOCKS}


# ------------------------------------------------------------------ a group or a study
def _panel(
    env: str,
    lines: list[curves.Line],
    styles: dict[str, tuple[str, str]],
    seeds: dict[int, tuple[int, np.ndarray, np.ndarray]],
    mark: tuple[float, float] | None,
) -> dict[str, Any]:
    drawn = []
    for line in lines:
        colour, style = styles[line.label]
        drawn.append(
            {
                "label": line.label,
                "colour": colour,
                "dash": DASHES.get(style, "solid"),
                "x": floats(line.x),
                "mean": floats(line.mean),
                "low": floats(line.low),
                "high": floats(line.high),
                "runs": [int(n) for n in line.runs],
                "seeds": [
                    {
                        "run": r,
                        "seed": seeds[r][0],
                        "x": floats(seeds[r][1]),
                        "y": floats(seeds[r][2]),
                    }
                    for r in line.run_ids
                    if r in seeds
                ],
            }
        )
    level = lines[0].threshold if lines else None
    return {
        "env": env,
        "threshold": level,
        "mark": None if mark is None else {"x": mark[0], "y": mark[1]},
        "lines": drawn,
    }


def _seed_curves(
    store: Store, ids: list[int], clock: str
) -> dict[int, tuple[int, np.ndarray, np.ndarray]]:
    """run id -> (seed, x, y) of its evaluations on `clock`."""
    data = curves.series(store, ids, "eval", clock)
    return {
        int(r): (int(g["seed"].iloc[0]), g["x"].to_numpy(float), g["y"].to_numpy(float))
        for r, g in data.groupby("run_id")
    }


def _table(rep: report.Report, challenger: str, complete: bool, title: str) -> dict[str, Any]:
    """The report's per-env rows as the page's table cells."""
    clock = CLOCKS[rep.x].words
    rows = []
    for r in rep.records:
        low, high = r["ci_low"], r["ci_high"]
        rough = report.ROUGH if r["ci_quality"] == "rough" else ""
        ci = f"[{_num(low)}, {_num(high)}]{rough}" if low is not None else "no CI"
        is_challenger = r["method"] == challenger
        p = r["p_improvement"]
        rows.append(
            {
                "env": r["env_id"],
                "method": r["method"],
                "algo": r["algo"],
                "cells": [
                    r["env_id"],
                    r["method"],
                    str(r["seeds"]),
                    f"{r['at']:,.0f} {clock}",
                    f"{_num(r['final_mean'])} {ci}",
                    _num(r["iqm"]),
                    "-" if r["threshold"] is None else f"{r['reached']}/{r['seeds']}",
                    "-"
                    if is_challenger or p is None
                    else f"{p:.2f} [{_num(r['p_ci_low'], 2)}, {_num(r['p_ci_high'], 2)}]",
                    "-" if is_challenger else p_text(r.get("p_value")),
                ],
            }
        )
    return {
        "title": title,
        "columns": [
            "env",
            "method",
            "seeds",
            "scored at",
            "final mean [95% CI]",
            "IQM",
            "reached threshold",
            f"P({challenger} > method) [95% CI]",
            "exact p",
        ],
        "rows": rows,
        "provisional": not complete,
        "finished": rep.finished,
        "total": rep.total,
        "note": report.NO_CI_WHY if any(r["seeds"] < stats.MIN_SEEDS for r in rep.records) else "",
    }


def group_version(store: Store, group: str) -> str:
    """Changes when a run of the group evaluates or ends (its process gone included)."""
    running = store.runs(RunFilter(group=group, status="running"))
    gone = [r.id for r in running if live_status(r) != "running"]
    return hash_of((evaluations_fingerprint(store, group), gone))


def group_runs(db: Database, group: str) -> list[RunRow]:
    rows = db.store.runs(RunFilter(group=group))
    if not rows:
        raise NotFound(f"no group {group!r} in {db.label}; the runs page lists the groups.")
    return rows


def group_page(db: Database, group: str, clock: str, cache: Cache) -> dict[str, Any]:
    """A group's Figure 4 on `clock` (a panel per env, a line per method and setting, with
    each seed's curve), and its comparison table as it stands."""
    rows = group_runs(db, group)
    version = group_version(db.store, group)
    page = cache.get(("group", db.key, group, clock), version, lambda: _group(db, rows, clock))
    return {**page, "version": version}


def _group(db: Database, rows: list[RunRow], clock: str) -> dict[str, Any]:
    group = rows[0].group_name or ""
    ids = [r.id for r in rows]
    statuses = [live_status(r) for r in rows]
    complete = "running" not in statuses and "interrupted" not in statuses
    panels, message = [], None
    try:
        lines = curves.lines(db.store, ids, y="eval", x=clock)
    except MddpgError as exc:
        lines, message = [], str(exc)
    if lines:
        from mddpg_cli import plots

        styles = plots.line_styles(lines)
        seeds = _seed_curves(db.store, ids, clock)
        for env in dict.fromkeys(line.env_id for line in lines):
            mine = [line for line in lines if line.env_id == env]
            panels.append(_panel(env, mine, styles, seeds, None))
    table, table_note = None, None
    try:
        rep = report.compare_runs(db.store, group, {r.id: r.algo for r in rows}, clock)
        study_report.enrich(db.store, rep, report.CHALLENGER)
        title = f"each env at its runs' last shared evaluation, on {CLOCKS[clock].words}"
        table = _table(rep, report.CHALLENGER, complete, title)
    except MddpgError as exc:
        table_note = str(exc)
    return {
        "kind": "group",
        "title": group,
        "db": db.label,
        "clock": clock,
        "clocks": list(PAGE_CLOCKS),
        "mark_label": "",
        "runs": len(rows),
        "finished": statuses.count("finished"),
        "running": statuses.count("running"),
        "panels": panels,
        "message": message,
        "tables": [table] if table else [],
        "table_note": table_note,
    }


def study_groups(src: StudySource) -> dict[str, EnvGroup]:
    """Each env of the study with runs of its cells in its database (as `study report`
    finds them), through the source's read-only stores."""
    from mddpg_cli.study import method_of_runs, read_tuned

    study, tuned = src.study, read_tuned(src.study)
    found = {}
    for env in study.envs:
        store = _env_store(src, env)
        if store is None:
            continue
        group = study.group_name(env)
        runs = [r for r in store.runs(RunFilter(group=group)) if r.env_id == env]
        methods = method_of_runs(study, env, tuned, runs)
        if methods:
            found[env] = EnvGroup(env, store, group, methods)
    return found


def _env_store(src: StudySource, env: str) -> Store | None:
    path = src.study.db_path(env)
    if "://" not in path and not Path(path).exists():
        return None
    return src.store(path)


def study_version(src: StudySource) -> str:
    """Changes when a run of the study's groups evaluates or ends, or its files change."""
    study = src.study
    files = [study.path, *([study.tune.out] if study.tune else [])]
    parts: list[Any] = [f.stat().st_mtime_ns if f.exists() else 0 for f in files]
    for env in study.envs:
        store = _env_store(src, env)
        parts.append(None if store is None else group_version(store, study.group_name(env)))
    return hash_of(parts)


def study_page(src: StudySource, clock: str, cache: Cache) -> dict[str, Any]:
    """The study's Figure 4 on `clock` with its methods' names, colours and reference
    points, and each env's table as it stands (provisional until every cell finished);
    each env computed again only when its runs wrote."""
    from mddpg_cli import figures

    study = src.study
    version = study_version(src)
    found = cache.get(("study groups", src.key), version, lambda: study_groups(src))
    styles = figures.study_styles(study)
    marks, mark_label = figures.reference_marks(study, clock) if clock != "wall" else ({}, "")
    panels, tables = [], []
    for env, g in found.items():
        mine = group_version(g.store, g.group)
        mark = marks.get(env)
        panel = cache.get(
            ("study panel", src.key, env, clock),
            mine,
            functools.partial(_study_panel, study, g, clock, styles, mark),
        )
        if panel is not None:
            panels.append(panel)
        if clock != "wall":
            table = cache.get(
                ("study table", src.key, env, clock),
                mine,
                functools.partial(_study_table, study, g, clock),
            )
            if table is not None:
                tables.append(table)
    return {
        "kind": "study",
        "version": version,
        "title": f"study {study.name}",
        "db": ", ".join(sorted({Path(study.db_path(e)).name for e in study.envs})),
        "clock": clock,
        "clocks": [*study.clocks, "wall"],
        "mark_label": mark_label,
        "panels": panels,
        "message": None if panels else f"no env of {study.path.name} has runs yet",
        "tables": tables,
        "table_note": None,
        "tuning": study.tune is not None,
    }


def _study_panel(
    study: Study,
    g: EnvGroup,
    clock: str,
    styles: dict[str, tuple[str, str]],
    mark: tuple[float, float] | None,
) -> dict[str, Any] | None:
    ids = list(g.methods)
    try:
        lines = curves.lines(g.store, ids, y="eval", x=clock, methods=g.methods)
    except MddpgError:
        return None
    level = study.report.thresholds.get(g.env)
    if level is not None:
        lines = [replace(line, threshold=level) for line in lines]  # the study's own
    return _panel(g.env, lines, styles, _seed_curves(g.store, ids, clock), mark)


def _study_table(study: Study, g: EnvGroup, clock: str) -> dict[str, Any] | None:
    planned = len(study.seeds_of(g.env)) * len(study.methods)
    finished = sum(r.status == "finished" for r in g.run_rows())
    try:
        (rep,) = study_report.build(study, {g.env: g}, (clock,))[g.env].values()
    except MddpgError:
        return None
    at = rep.records[0]["at"] if rep.records else 0
    title = f"{g.env} at {at:,.0f} {CLOCKS[clock].words}"
    table = _table(rep, study.challenger, finished >= planned, title)
    table["total"] = planned
    return table


# ------------------------------------------------------------------ tuning
def tuning_page(src: StudySource) -> dict[str, Any]:
    """Every tuning trial of the study (a group of the tuning database): its settings,
    state and score, and which one `study tune` chose."""
    from mddpg_cli.study import read_tuned, tuned_for
    from mddpg_cli.tuning import optuna_storage_url, trial_score

    study = src.study
    tuning = study.tune
    if tuning is None:
        raise NotFound(f"study {study.name} has no [tune] table, so no tuning to show.")
    optuna_file = Path(optuna_storage_url(study).removeprefix("sqlite:///"))
    page: dict[str, Any] = {
        "study": study.name,
        "score": tuning.score,
        "seeds": list(tuning.seeds),
        "optuna": str(optuna_file) if optuna_file.exists() else None,
        "trials": [],
        "message": None,
    }
    if not tuning.db.exists():
        page["message"] = f"no tuning database yet ({tuning.db}); run `mddpg study tune`."
        return page
    store = src.store(str(tuning.db))
    tuned = read_tuned(study)
    runs = store.runs()
    by_group: dict[str, list[RunRow]] = {}
    for r in runs:
        if r.group_name:
            by_group.setdefault(r.group_name, []).append(r)
    for env in study.envs:
        prefixes = {m: f"tune-{short(env)}-{m}" for m in study.methods if tuning.params(env, m)}
        for group, members in sorted(by_group.items()):
            owners = [m for m, p in prefixes.items() if group == p or group.startswith(p + "-")]
            if not owners:
                continue
            method = max(owners, key=len)  # `ddpg-param`'s trials also start `tune-...-ddpg`
            params = tuning.params(env, method)
            config = members[0].config
            values = {k: config.get(k) for p in params for k in p.settings}
            wanted = _chosen_settings(params, tuned_for(tuned, env, method))
            state = _trial_state([live_status(r) for r in members])
            page["trials"].append(
                {
                    "env": env,
                    "method": method,
                    "group": group,
                    "settings": ", ".join(f"{k}={v}" for k, v in values.items()),
                    "state": state,
                    "seeds": len(members),
                    "score": _trial_score(store, members, tuning.score, trial_score),
                    # by settings, not by group name: a trial of an earlier search space
                    # (without a setting tuned since) is read by its settings too
                    "chosen": state == "complete"
                    and wanted is not None
                    and all(r.config.get(k) == v for r in members for k, v in wanted.items()),
                }
            )
    return page


def _chosen_settings(params: tuple[Param, ...], tuned: dict[str, Any]) -> dict[str, Any] | None:
    """The settings `study tune` chose for a method (its params' values expanded), or None
    before it chose them all."""
    if not params or any(p.name not in tuned for p in params):
        return None
    return {k: v for p in params for k, v in p.expand(tuned[p.name]).items()}


def _trial_state(statuses: list[str]) -> str:
    if "running" in statuses:
        return "running"
    if "pruned" in statuses:
        return "pruned"
    if all(s == "finished" for s in statuses):
        return "complete"
    return next(s for s in statuses if s != "finished")


def _trial_score(store: Store, members: list[RunRow], kind: str, score: Any) -> float | None:
    with store.engine.connect() as con:
        evaluated = con.execute(
            select(func.count(func.distinct(RunRow.id))).where(
                RunRow.id.in_([r.id for r in members]), RunRow.final_return.is_not(None)
            )
        ).scalar()
    if evaluated != len(members):
        return None
    return float(score(store, [r.id for r in members], kind))


def clean(value: Any) -> Any:
    """A page's data as JSON takes it: NaN and infinities (a diverged run's return) null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [clean(v) for v in value]
    return value
