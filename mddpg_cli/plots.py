"""The paper's Figure-4 plots, drawn from curves (curves.py): reward (or sigma, d, losses)
vs steps, one panel per env, a line per method and setting with its 95% band.

Methods keep fixed colours; lines of one method with different settings differ in line
style (then shade). Where only some of a line's runs have data the line is drawn faint
and marked "n=k"; a run's only point is a diamond. For `multi` training returns of a
single run it adds every agent's return as thin lines. Drawing only: every number comes
with the lines, nothing is read here.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.artist import Artist
from matplotlib.colors import to_hex, to_rgb
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from mddpg_cli import stats
from mddpg_cli.axes import CLOCKS, Y_AXES
from mddpg_cli.curves import Line, sort_key
from mddpg_cli.outputs import check_output_file

SUFFIXES = (".png", ".svg", ".pdf")
COLOURS = {  # method -> colour; the same in every figure
    "ddpg": "#1f77b4",
    "ddpg-param": "#ff7f0e",
    "multi": "#2ca02c",
}
OTHER_COLOUR = "#7f7f7f"
SHORT_STRETCH = 0.05  # of the x-range: a faint stretch this short gets one count label
LINE_STYLES = ("-", "--", ":", "-.")
THRESHOLD_COLOUR = "#d62728"
DELTA_COLOUR = "#555555"
AGENT_COLOUR = "#444444"


def check_output(out: Path) -> None:
    check_output_file(out, "--out", SUFFIXES)


def method_colour(algo: str) -> str:
    """The method's colour (grey for a method without one)."""
    return COLOURS.get(algo, OTHER_COLOUR)


def line_styles(all_lines: list[Line]) -> dict[str, tuple[str, str]]:
    """label -> (colour, line style): the method's colour, a style per setting of it."""
    styles: dict[str, tuple[str, str]] = {}
    for algo in dict.fromkeys(line.algo for line in all_lines):
        settings = {line.label: line.settings for line in all_lines if line.algo == algo}
        labels = sorted(settings, key=lambda lb: sort_key(tuple(v for _, v in settings[lb])))
        base = to_rgb(method_colour(algo))
        for i, label in enumerate(labels):
            darker = min(0.3 * (i // len(LINE_STYLES)), 0.6)  # past four styles: darker
            r, g, b = (c * (1 - darker) for c in base)
            colour = to_hex((r, g, b))
            styles[label] = (colour, LINE_STYLES[i % len(LINE_STYLES)])
    return styles


FAMILY_SHADES = (0.0, 0.45, -0.35, 0.65, -0.55)  # toward white (+) or black (-), in turn


def family_styles(algos: Mapping[str, str]) -> dict[str, tuple[str, str]]:
    """A study's method -> (colour, line style), the same in every panel and figure: the
    first method of an algo has the algo's colour and a solid line; the next ones of the
    same algo (its variants and ablations) lighter or darker shades of that colour, each
    with a line style of its own. `algos`: method -> algo, in the study's order."""
    styles: dict[str, tuple[str, str]] = {}
    seen: dict[str, int] = {}
    for method, algo in algos.items():
        k = seen[algo] = seen.get(algo, -1) + 1
        shade = FAMILY_SHADES[k % len(FAMILY_SHADES)]
        base = np.array(to_rgb(method_colour(algo)))
        mixed = base + (1 - base) * shade if shade >= 0 else base * (1 + shade)
        styles[method] = (to_hex(tuple(mixed)), LINE_STYLES[k % len(LINE_STYLES)])
    return styles


def band_note(all_lines: list[Line]) -> str | None:
    """What the lines and bands are, for the legend's title: the band only where 3 or
    more runs have data, and none said where no line has that many."""
    most = max((len(line.run_ids) for line in all_lines), default=0)
    if most <= 1:
        return None
    head = (
        "line: mean over its runs (seeds) where they have data, never extrapolated;\n"
        "faint and marked n=k where only k of its runs have data; "
    )
    if most < stats.MIN_SEEDS:
        return head + (
            f"no band: fewer than {stats.MIN_SEEDS}\nruns a line (a bootstrap of 2 spans "
            "only their min and max)"
        )
    return head + f"band: 95% bootstrap CI\n(where {stats.MIN_SEEDS} or more runs have data)"


def _legend_text(label: str, all_lines: list[Line]) -> str:
    """The label plus which runs: one run per line names them, else the seeds averaged."""
    same = [line for line in all_lines if line.label == label]
    counts = sorted({len(line.run_ids) for line in same})
    if counts == [1]:
        ids = sorted(r for line in same for r in line.run_ids)
        return f"{label} (run{'s' if len(ids) > 1 else ''} {', '.join(map(str, ids))})"
    span = str(counts[0]) if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"
    return f"{label} (mean of {span} seeds)"


def draw(
    all_lines: list[Line],
    *,
    y: str = "eval",
    x: str = "env_steps",
    title: str | None = None,
    marks: dict[str, tuple[float, float]] | None = None,
    mark_label: str = "reference point",
    styles: Mapping[str, tuple[str, str]] | None = None,
) -> Figure:
    """The figure of `all_lines` (`curves.lines` of one store or several) on the axes `y`
    and `x`: a panel per env, 2 across, with each env's threshold the lines carry. A lone
    run's training curve also shows each of its agents; `marks` puts a reference point
    (x, y) on an env's panel, e.g. a published result. `styles`: label -> (colour,
    line style), e.g. a study's `family_styles` (else each algo's colour, a style per
    setting)."""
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
    styles = styles or line_styles(all_lines)
    legend: dict[str, Artist] = {}
    for ax, env in zip(axes.flat, envs, strict=False):
        panel = [line for line in all_lines if line.env_id == env]
        for k, line in enumerate(panel):
            colour, style = styles[line.label]
            drawn = _draw(ax, line, colour, style, k)
            legend.setdefault(_legend_text(line.label, all_lines), drawn)
        if any(line.single for line in panel):
            legend.setdefault(f"1 {_point_name(y)} (a run's only point)", _single_handle())
        _threshold(ax, panel, legend)
        alone = len(panel) == 1 and len(panel[0].run_ids) == 1
        if y == "train" and alone and panel[0].agents:
            for agent_x, agent_y in panel[0].agents:
                ax.plot(agent_x, agent_y, lw=0.6, alpha=0.5, color=AGENT_COLOUR)
            legend.setdefault("each agent", Line2D([], [], color=AGENT_COLOUR, lw=0.6))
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
        ax.set_xlabel(CLOCKS[x].label)
        ax.set_ylabel(Y_AXES[y][2])
        ax.grid(alpha=0.3)
        ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
    for ax in list(axes.flat)[len(envs) :]:
        ax.set_visible(False)
    _legend(fig, legend, band_note(all_lines))
    # Wrapped to the figure's width (about 9 characters an inch at the title's size), so
    # a long group name is not cut at both edges.
    text = title or f"{Y_AXES[y][2]} vs {CLOCKS[x].label}"
    fig.suptitle(textwrap.fill(text, width=int(9 * fig.get_figwidth())))
    return fig


def _threshold(ax: plt.Axes, panel: list[Line], legend: dict[str, Artist]) -> None:
    """The env's return threshold that the panel's lines carry, labelled at the left (the
    curves start below it, the reference marks sit at the right)."""
    level = next((line.threshold for line in panel if line.threshold is not None), None)
    if level is None:
        return
    ax.axhline(level, color=THRESHOLD_COLOUR, ls="--", lw=1.2)
    ax.annotate(
        f"threshold {level:g}", (0.0, level), xycoords=("axes fraction", "data"),
        xytext=(4, 3), textcoords="offset points", ha="left", fontsize=7,
        color=THRESHOLD_COLOUR,
    )  # fmt: skip
    legend.setdefault(
        "return threshold (the env's experiment file)",
        Line2D([], [], color=THRESHOLD_COLOUR, ls="--", lw=1.2),
    )


def _legend(fig: Figure, legend: dict[str, Artist], note: str | None) -> None:
    """One legend for the whole figure, below the panels, so it never covers data: in two
    columns, or one where two would be wider than the figure (long labels)."""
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


def _draw(ax: plt.Axes, line: Line, colour: str, style: str, k: int = 0) -> Artist:
    """One line on its panel (the `k`-th: its "n=" labels sit a row above the previous
    line's, so lines that start together do not write over each other); returns the
    artist its legend entry shows."""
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
                xytext=(2, 4 + 9 * k),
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


def write(fig: Figure, out: Path) -> Path:
    check_output(out)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
