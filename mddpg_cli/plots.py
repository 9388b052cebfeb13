"""The paper's Figure-4 plots from stored runs: reward (or sigma, d, losses) vs steps.

One panel per env. A line holds runs that differ by seed alone: runs are grouped by
method and by every learning setting that differs among them (or by `--by` keys),
and each line is labelled by those settings. Methods keep fixed colours; lines of one
method with different settings differ in line style (then shade). A line is the mean
over its runs at each x where they have data, with a 95% bootstrap band; a run is
never extended before its first or past its last point, and where only some of a
line's runs have data the line is drawn faint and marked "n=k". For `multi` training
returns of a single run it adds every agent's return as thin lines.
Plots read the store only; they never train.
"""

from __future__ import annotations

import json
import math
import textwrap
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.artist import Artist
from matplotlib.colors import to_hex, to_rgb
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from scipy import stats as sps

from mddpg_cli.axes import X_AXES, Y_AXES
from mddpg_cli.config import FIELDS, PAPER_ENVS
from mddpg_cli.errors import MddpgError
from mddpg_cli.outputs import check_output_file
from mddpg_cli.settings import threshold
from mddpg_cli.stats import MIN_SEEDS
from mddpg_cli.store import Store, read_frame

SUFFIXES = (".png", ".svg", ".pdf")
METHODS = {  # name -> (colour, label); the same in every figure
    "ddpg": ("#1f77b4", "DDPG (OU action noise)"),
    "ddpg-param": ("#ff7f0e", "DDPG + parameter noise"),
    "multi": ("#2ca02c", "Multi-DDPG + parameter noise"),
}
OTHER_COLOUR = "#7f7f7f"
GRID_POINTS = 200
SHORT_STRETCH = 0.05  # of the x-range: a faint stretch this short gets one count label
# Settings that never change what a run learns: the trainer stops at `steps` and
# evaluates on its own env with fixed seeds, so `steps`, `eval_every` and
# `eval_episodes` only change when and how precisely a run is measured; the seed is
# what a line averages over. Runs that differ in these alone share a line.
NOT_LEARNING = frozenset(
    {"seed", "device", "threads", "checkpoint_every", "steps", "eval_every", "eval_episodes"}
)
SPLIT_ALWAYS = ("env", "algo")  # a panel per env, and a method is always its own line
LINE_STYLES = ("-", "--", ":", "-.")
RETURN_AXES = ("eval", "train")  # the y axes a return threshold applies to
THRESHOLD_COLOUR = "#d62728"
DELTA_COLOUR = "#555555"
PARAMETER_NOISE = ("ddpg-param", "multi")  # the methods whose sigma adapts to delta
NOTE = (
    "line: mean over its runs (seeds) where they have data, never extrapolated;\n"
    "faint and marked n=k where only k of its runs have data; band: 95% bootstrap CI\n"
    "(where 3 or more runs have data)"
)


@dataclass(frozen=True)
class Line:
    """The data behind one drawn line: runs of one method and env that differ by seed only."""

    env_id: str
    algo: str
    label: str  # the method and the settings that tell this line from the others
    settings: tuple[tuple[str, Any], ...]  # those settings, (key, value)
    run_ids: tuple[int, ...]
    x: np.ndarray  # [points]
    mean: np.ndarray  # [points] mean over the runs with data at x (NaN: none)
    runs: np.ndarray  # [points] how many of the line's runs have data at x
    low: np.ndarray | None  # [points] 95% band (NaN where fewer than 2 runs)
    high: np.ndarray | None
    single: tuple[tuple[int, float, float], ...]  # (run_id, x, y) of runs with one point
    delta: float | None  # the target distance of a parameter-noise method's runs (else None)


def check_output(out: Path) -> None:
    check_output_file(out, "--out", SUFFIXES)


def grouping_keys(items: Iterable[str]) -> list[str]:
    """`--by` values (repeatable, each a comma list) as setting names, checked."""
    keys: list[str] = []
    for item in items:
        for part in item.split(","):
            key = part.strip().replace("-", "_")
            if not key:
                continue
            if key in SPLIT_ALWAYS:
                raise MddpgError(
                    f"--by {key}: every env is its own panel and every method its own "
                    "line already; give other settings, e.g. --by ou_sigma."
                )
            if key not in FIELDS:
                raise MddpgError(
                    f"--by {key!r} is not a setting; use a name such as ou_sigma or hidden "
                    "(settings: see `mddpg train --help`)."
                )
            if key not in keys:
                keys.append(key)
    return keys


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average over `window` points (the first points average fewer)."""
    if window <= 1 or values.size == 0:
        return values
    csum = np.cumsum(np.insert(values, 0, 0.0))
    stop = np.arange(1, values.size + 1)
    start = np.maximum(stop - window, 0)
    return (csum[stop] - csum[start]) / (stop - start)


def series(store: Store, run_ids: list[int], y: str, x: str) -> pd.DataFrame:
    """Long frame: run_id, env_id, algo, seed, agents, config (JSON), x, y (NaN rows dropped)."""
    table, column, _ = Y_AXES[y]
    x_column = X_AXES[x][0]
    runs = read_frame(store, "runs", run_ids)[
        ["run_id", "env_id", "algo", "seed", "agents", "config"]
    ]
    points = read_frame(store, table, run_ids)
    if y == "train":
        points = _complete(points)
    frame = points[["run_id", x_column, column]].rename(columns={x_column: "x", column: "y"})
    frame = frame.dropna(subset=["y"]).merge(runs, on="run_id").sort_values(["run_id", "x"])
    return frame


def _complete(episodes: pd.DataFrame) -> pd.DataFrame:
    """The episodes whose return counts: not one the budget cut off (None: an episode
    stored before the flag existed)."""
    return episodes[episodes["complete"] != False]  # noqa: E712


def _value_text(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:g}"
    return "unset" if value is None else str(value)


def _sort_key(values: tuple[Any, ...]) -> tuple[tuple[int, Any], ...]:
    """Numbers in numeric order, then text; None (a setting older runs lack) last."""
    return tuple(
        (0, v)
        if isinstance(v, int | float) and not isinstance(v, bool)
        else (2, "")
        if v is None
        else (1, str(v))
        for v in values
    )


def _differing(configs: list[dict[str, Any]], leave_out: Iterable[str] = ()) -> list[str]:
    """Learning settings whose values are not the same in all `configs`."""
    skip = NOT_LEARNING | set(SPLIT_ALWAYS) | set(leave_out)
    keys = sorted({k for c in configs for k in c} - skip)
    return [k for k in keys if len({json.dumps(c.get(k)) for c in configs}) > 1]


def _grid(xs: list[np.ndarray]) -> np.ndarray:
    """Every run's own x when they are few, else an even grid plus each run's ends."""
    every = np.unique(np.concatenate(xs))
    if every.size <= GRID_POINTS:
        return every
    ends = [v for x in xs for v in (x[0], x[-1])]
    return np.unique(np.concatenate([np.linspace(every[0], every[-1], GRID_POINTS), ends]))


def _band(curves: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """95% percentile-bootstrap interval of the mean over seeds at every grid point; none
    below MIN_SEEDS seeds (two seeds' bootstrap only spans their min and max)."""
    if curves.shape[0] < MIN_SEEDS:
        return None
    res = sps.bootstrap(
        (curves,),
        np.mean,
        axis=0,
        confidence_level=0.95,
        n_resamples=1000,
        method="percentile",
        rng=np.random.default_rng(0),
    )
    low, high = res.confidence_interval.low, res.confidence_interval.high
    flat = np.all(curves == curves[0], axis=0)  # identical seeds: no spread
    return np.where(flat, curves[0], low), np.where(flat, curves[0], high)


def _mean_over_runs(
    per_run: list[tuple[np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """x, mean, runs behind each point, band low and high: each run only on its own x-range."""
    if len(per_run) == 1:
        x, y = per_run[0]
        return x, y, np.ones(x.size, dtype=int), None, None
    grid = _grid([x for x, _ in per_run])
    values = np.full((len(per_run), grid.size), np.nan)  # [runs, points]
    for i, (x, y) in enumerate(per_run):
        inside = (grid >= x[0]) & (grid <= x[-1])  # no run outside its first and last point
        values[i, inside] = np.interp(grid[inside], x, y)
    has = ~np.isnan(values)
    runs = has.sum(axis=0)
    total = np.where(has, values, 0.0).sum(axis=0)
    mean = np.divide(total, runs, out=np.full(grid.size, np.nan), where=runs > 0)
    low, high = np.full(grid.size, np.nan), np.full(grid.size, np.nan)
    # The band of each stretch comes from the runs that have data there.
    for pattern in {tuple(column) for column in has.T if column.sum() >= MIN_SEEDS}:
        rows = np.array(pattern)
        columns = np.all(has == rows[:, None], axis=0)
        band = _band(values[np.ix_(rows, columns)])
        if band is not None:
            low[columns], high[columns] = band
    if np.isnan(low).all():
        return grid, mean, runs, None, None
    return grid, mean, runs, low, high


def lines(
    store: Store,
    run_ids: list[int],
    *,
    y: str = "eval",
    x: str = "env_steps",
    window: int = 1,
    by: list[str] | None = None,
) -> list[Line]:
    """The lines of the figure, panel by panel (paper envs first), method by method.

    Without `by`, the runs of one method on one env are split by every learning
    setting that differs among them; with `by`, by those settings, and a run that
    differs from its line's others in any other learning setting is an error.
    """
    data = series(store, run_ids, y, x)
    if data.empty:
        raise MddpgError(
            f"the selected runs have no {y} data to plot yet; pick runs that "
            "finished at least one episode or evaluation (see `mddpg runs`)."
        )
    configs = {
        int(r): json.loads(c) for r, c in data[["run_id", "config"]].drop_duplicates().values
    }
    order = {env: i for i, env in enumerate(PAPER_ENVS)}
    envs = sorted(data["env_id"].unique(), key=lambda e: (order.get(e, len(order)), e))
    result: list[Line] = []
    for env in envs:
        panel = data[data["env_id"] == env]
        present = set(panel["algo"])
        for algo in [m for m in METHODS if m in present] + sorted(present - set(METHODS)):
            chosen = panel[panel["algo"] == algo]
            ids = sorted(int(r) for r in chosen["run_id"].unique())
            keys = by if by is not None else _differing([configs[r] for r in ids])
            groups: dict[tuple[Any, ...], list[int]] = {}
            for r in ids:
                groups.setdefault(tuple(configs[r].get(k) for k in keys), []).append(r)
            for values in sorted(groups, key=_sort_key):
                members = groups[values]
                if by is not None:
                    _check_only_seeds_differ(members, configs, by, algo, env)
                settings = tuple(zip(keys, values, strict=True))
                # a line's runs share every learning setting, delta among them
                delta = configs[members[0]].get("delta") if algo in PARAMETER_NOISE else None
                result.append(_line(chosen, members, env, algo, settings, window, delta))
    return result


def _check_only_seeds_differ(
    members: list[int], configs: dict[int, dict[str, Any]], by: list[str], algo: str, env: str
) -> None:
    others = _differing([configs[r] for r in members], leave_out=by)
    if others:
        key = others[0]
        first = members[0]
        other = next(r for r in members if configs[r].get(key) != configs[first].get(key))
        raise MddpgError(
            f"runs {first} and {other} ({algo} on {env}) differ in {key}, which --by leaves "
            f"out, so one line would average them; add --by {key}, or drop --by to split "
            "by every differing setting."
        )


def _line(
    chosen: pd.DataFrame,
    members: list[int],
    env: str,
    algo: str,
    settings: tuple[tuple[str, Any], ...],
    window: int,
    delta: float | None,
) -> Line:
    per_run = [
        (g["x"].to_numpy(float), smooth(g["y"].to_numpy(float), window))
        for _, g in chosen[chosen["run_id"].isin(members)].groupby("run_id")
    ]
    single = tuple(
        (run_id, float(g["x"].iloc[0]), float(g["y"].iloc[0]))
        for run_id, g in chosen[chosen["run_id"].isin(members)].groupby("run_id")
        if len(g) == 1
    )
    grid, mean, runs, low, high = _mean_over_runs(per_run)
    name = METHODS.get(algo, (OTHER_COLOUR, algo))[1]
    label = ", ".join([name, *(f"{k}={_value_text(v)}" for k, v in settings)])
    return Line(
        env, algo, label, settings, tuple(members), grid, mean, runs, low, high, single, delta
    )


def line_styles(all_lines: list[Line]) -> dict[str, tuple[str, str]]:
    """label -> (colour, line style): the method's colour, a style per setting of it."""
    styles: dict[str, tuple[str, str]] = {}
    for algo in dict.fromkeys(line.algo for line in all_lines):
        settings = {line.label: line.settings for line in all_lines if line.algo == algo}
        labels = sorted(settings, key=lambda lb: _sort_key(tuple(v for _, v in settings[lb])))
        base = to_rgb(METHODS.get(algo, (OTHER_COLOUR, algo))[0])
        for i, label in enumerate(labels):
            darker = min(0.3 * (i // len(LINE_STYLES)), 0.6)  # past four styles: darker
            r, g, b = (c * (1 - darker) for c in base)
            colour = to_hex((r, g, b))
            styles[label] = (colour, LINE_STYLES[i % len(LINE_STYLES)])
    return styles


def _legend_text(label: str, all_lines: list[Line]) -> str:
    """The label plus which runs: one run per line names them, else the seeds averaged."""
    same = [line for line in all_lines if line.label == label]
    counts = sorted({len(line.run_ids) for line in same})
    if counts == [1]:
        ids = sorted(r for line in same for r in line.run_ids)
        return f"{label} (run{'s' if len(ids) > 1 else ''} {', '.join(map(str, ids))})"
    span = str(counts[0]) if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"
    return f"{label} (mean of {span} seeds)"


def figure(
    store: Store,
    run_ids: list[int],
    *,
    y: str = "eval",
    x: str = "env_steps",
    window: int = 1,
    title: str | None = None,
    by: list[str] | None = None,
) -> Figure:
    all_lines = lines(store, run_ids, y=y, x=x, window=window, by=by)
    return draw(all_lines, y=y, x=x, window=window, title=title, store=store)


def draw(
    all_lines: list[Line],
    *,
    y: str = "eval",
    x: str = "env_steps",
    window: int = 1,
    title: str | None = None,
    store: Store | None = None,
    marks: dict[str, tuple[float, float]] | None = None,
    mark_label: str = "reference point",
) -> Figure:
    """The figure of `all_lines` (from one store or several): a panel per env, 2 across.
    With `store`, a lone run's training curve also shows each of its agents; `marks`
    puts a reference point (x, y) on an env's panel, e.g. a published result."""
    envs = list(dict.fromkeys(line.env_id for line in all_lines))
    cols = min(len(envs), 2)
    rows = math.ceil(len(envs) / cols)
    fig, axes = plt.subplots(
        rows,
        cols,
        figsize=(6.4 * cols, 4.4 * rows + 1.2),
        squeeze=False,
        layout="constrained",
    )
    styles = line_styles(all_lines)
    legend: dict[str, Artist] = {}
    for ax, env in zip(axes.flat, envs, strict=False):
        panel = [line for line in all_lines if line.env_id == env]
        for line in panel:
            colour, style = styles[line.label]
            legend.setdefault(_legend_text(line.label, all_lines), _draw(ax, line, colour, style))
        if any(line.single for line in panel):
            legend.setdefault(f"1 {_point_name(y)} (a run's only point)", _single_handle())
        level = threshold(env) if y in RETURN_AXES else None
        if level is not None:
            ax.axhline(level, color=THRESHOLD_COLOUR, ls="--", lw=1.2)
            ax.annotate(
                f"threshold {level:g}",
                (1.0, level),
                xycoords=("axes fraction", "data"),
                xytext=(-4, 3),
                textcoords="offset points",
                ha="right",
                fontsize=7,
                color=THRESHOLD_COLOUR,
            )
            legend.setdefault(
                "return threshold (the env's experiment file)",
                Line2D([], [], color=THRESHOLD_COLOUR, ls="--", lw=1.2),
            )
        alone = len(panel) == 1 and len(panel[0].run_ids) == 1
        if (
            store is not None
            and y == "train"
            and alone
            and _agent_lines(store, ax, panel[0].run_ids[0], x, window)
        ):
            legend.setdefault("each agent", Line2D([], [], color="#444444", lw=0.6))
        if y == "distance":  # d against the target it adapts to
            for delta in sorted({line.delta for line in panel if line.delta is not None}):
                ax.axhline(delta, color=DELTA_COLOUR, ls=":", lw=1.2)
                legend.setdefault(
                    f"delta = {delta:g} (the distance sigma adapts to)",
                    Line2D([], [], color=DELTA_COLOUR, ls=":", lw=1.2),
                )
        if marks and env in marks:
            star = ax.plot(*marks[env], marker="*", ms=13, color="black", ls="none", zorder=5)
            legend.setdefault(mark_label, star[0])
        ax.set_title(env)
        ax.set_xlabel(X_AXES[x][1])
        ax.set_ylabel(Y_AXES[y][2])
        ax.grid(alpha=0.3)
        ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
    for ax in list(axes.flat)[len(envs) :]:
        ax.set_visible(False)
    # One legend for the whole figure, below the panels, so it never covers data: in two
    # columns, or one where two would be wider than the figure (long labels).
    note = NOTE if any(len(line.run_ids) > 1 for line in all_lines) else None
    for ncols in range(min(len(legend), 2), 0, -1):
        box = fig.legend(
            list(legend.values()),
            list(legend),
            loc="outside lower center",
            ncols=ncols,
            fontsize=8,
            title=note,
            title_fontsize=7,
            frameon=False,
        )
        width = box.get_window_extent().width
        if ncols == 1 or width <= fig.bbox.width:
            break
        box.remove()
    # Wrapped to the figure's width (about 9 characters an inch at the title's size), so
    # a long group name is not cut at both edges.
    text = title or f"{Y_AXES[y][2]} vs {X_AXES[x][1]}"
    fig.suptitle(textwrap.fill(text, width=int(9 * fig.get_figwidth())))
    return fig


def _point_name(y: str) -> str:
    return "evaluation" if Y_AXES[y][0] == "evals" else "episode"


def _single_handle() -> Line2D:
    return Line2D([], [], ls="", marker="D", ms=7, mfc="white", mec="#333333", mew=1.5)


def _lone(values: np.ndarray) -> np.ndarray:
    """Points with no neighbour to join a line to (NaN on both sides): drawn as dots."""
    has = ~np.isnan(values)
    before = np.concatenate([[False], has[:-1]])
    after = np.concatenate([has[1:], [False]])
    return has & ~before & ~after


def _draw(ax: plt.Axes, line: Line, colour: str, style: str) -> Artist:
    """One line on its panel; returns the artist its legend entry shows."""
    complete = line.runs == len(line.run_ids)
    partial = (line.runs > 0) & ~complete
    full = np.where(complete, line.mean, np.nan)  # where every run of the line has data
    ax.plot(line.x, full, color=colour, ls=style, lw=1.8)
    dots = _lone(full) | (complete if line.x.size < 30 and len(line.run_ids) == 1 else False)
    ax.plot(line.x[dots], full[dots], ls="", marker="o", ms=3, color=colour)
    if partial.any():
        faint = np.where(line.runs > 0, line.mean, np.nan)
        ax.plot(line.x, faint, color=colour, ls=style, lw=1.2, alpha=0.45)
        lone = _lone(faint)
        ax.plot(line.x[lone], faint[lone], ls="", marker="o", ms=3, color=colour, alpha=0.45)
        for i, text in _count_marks(line.x, line.runs, partial):
            ax.annotate(
                text,
                (line.x[i], line.mean[i]),
                xytext=(2, 4),
                textcoords="offset points",
                fontsize=7,
                color=colour,
            )
    if line.low is not None and line.high is not None:
        ax.fill_between(line.x, line.low, line.high, color=colour, alpha=0.2, lw=0)
    for _, px, py in line.single:
        ax.plot([px], [py], ls="", marker="D", ms=7, mfc="white", mec=colour, mew=1.5, zorder=3)
    return Line2D([], [], color=colour, ls=style, lw=1.8)


def _count_marks(x: np.ndarray, runs: np.ndarray, partial: np.ndarray) -> list[tuple[int, str]]:
    """Where to say how many runs a faint stretch has: at every change of the count, but
    only once ("n=1-4") on a stretch too short to hold more labels, such as the start,
    where each run's first evaluation comes at its own first episode end."""
    marks = []
    span = (x[-1] - x[0]) or 1.0
    edges = np.flatnonzero(np.diff(np.concatenate([[0], partial.astype(int), [0]])))
    for start, stop in zip(edges[::2], edges[1::2], strict=True):  # [start, stop) partial
        counts = runs[start:stop]
        if x[stop - 1] - x[start] < SHORT_STRETCH * span and counts.min() != counts.max():
            marks.append((int(start), f"n={counts.min()}-{counts.max()}"))
            continue
        changes = np.flatnonzero(np.diff(counts, prepend=-1) != 0)
        marks += [(int(start + i), f"n={counts[i]}") for i in changes]
    return marks


def _agent_lines(store: Store, ax: plt.Axes, run_id: int, x: str, window: int) -> bool:
    """Every running agent's training return as a thin line (multi only)."""
    agents = read_frame(store, "agents", [run_id])
    if agents["agent"].nunique() < 2:
        return False
    episodes = read_frame(store, "episodes", [run_id])
    episodes = _complete(episodes)
    merged = agents.merge(episodes[["idx", X_AXES[x][0]]], left_on="episode", right_on="idx")
    for _, g in merged.groupby("agent"):
        ax.plot(
            g[X_AXES[x][0]],
            smooth(g["episode_return"].to_numpy(float), window),
            lw=0.6,
            alpha=0.5,
            color="#444444",
        )
    return True


def write(fig: Figure, out: Path) -> Path:
    check_output(out)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
