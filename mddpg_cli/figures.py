"""The study report's figures: Figure 4 at a clock with the study's reference points,
sigma and d against delta, the share of seeds that found a sparse reward, and the frame
strip of final policies. Each reads its data (curves, sparse_report, playback) and
draws it with the styles of plots.py."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from mddpg_cli import curves, playback, plots, stats
from mddpg_cli.axes import COMPARED_ON
from mddpg_cli.curves import EnvGroup, method_order
from mddpg_cli.sparse_report import sparse_rows

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from mddpg_cli.study_file import Study

FRAMES = 6  # stills of each final policy's episode in the frame strip


def figure4(
    study: Study, found: Mapping[str, EnvGroup], at: Mapping[str, float], x: str, path: Path
) -> None:
    """Figure 4 on the clock `x`, each env's panel up to `at[env]` (its table's point)."""
    all_lines = []
    for g in found.values():
        all_lines += curves.lines(g.store, list(g.methods), y="eval", x=x, methods=g.methods)
    marks, label = reference_marks(study, x)
    title = (
        "Figure 4 at equal agent steps (the paper's x-axis)"
        if x == "agent_steps"
        else "Figure 4 at equal total env steps"
    )
    styles = study_styles(study)
    fig = plots.draw(
        all_lines, x=x, title=title, marks=marks or None, mark_label=label, styles=styles
    )
    for ax, env in zip(fig.axes, dict.fromkeys(line.env_id for line in all_lines), strict=False):
        ax.set_xlim(0, max(at[env], marks.get(env, (0.0, 0.0))[0]) * 1.04)
    _save(fig, path)


def reference_marks(study: Study, x: str) -> tuple[dict[str, tuple[float, float]], str]:
    """The study's published points on the clock `x` (env -> (x, return)) and their
    legend label: at equal agent steps as published, at env steps times the
    reference's agents per env step."""
    ref = study.report.reference
    if ref is None:
        return {}, "reference point"
    if x == "agent_steps":
        return dict(ref.points), ref.label
    marks = {env: (ref.agents * a, y) for env, (a, y) in ref.points.items()}
    label = f"{ref.label}, at {ref.agents}x its agent steps" if ref.agents != 1 else ref.label
    return marks, label


def study_styles(study: Study) -> dict[str, tuple[str, str]]:
    """Each method's colour and line style in every figure of the study: a family of
    methods of one algo in shades of its colour, the method named as its algo first."""
    order = sorted(method_order(study), key=lambda m: m != study.methods[m].algo)
    return plots.family_styles({m: study.methods[m].algo for m in order})


def sigma_figure(study: Study, found: Mapping[str, EnvGroup], path: Path) -> bool:
    """sigma and d against delta for the parameter-noise methods, one line per method in
    its study colour, each method's own delta dotted in its colour, one legend below
    the panels; False if no method adapts sigma."""
    envs = [
        env for env, g in found.items()
        if any(r.config.get("algo") in curves.PARAMETER_NOISE for r in g.run_rows())
    ]  # fmt: skip
    if not envs:
        return False
    styles = study_styles(study)
    fig, axes = plt.subplots(
        2, len(envs), figsize=(max(4.2 * len(envs), 6.4), 6.4), squeeze=False,
        layout="constrained",
    )  # fmt: skip
    legend: dict[str, Any] = {}
    for col, env in enumerate(envs):
        g = found[env]
        runs = [r for r in g.run_rows() if r.algo in curves.PARAMETER_NOISE]
        ids = [r.id for r in runs]
        mine = {r.id: g.methods[r.id] for r in runs}
        deltas = {mine[r.id]: float(r.config["delta"]) for r in runs}  # tuned per method
        for row, y in enumerate(("sigma", "distance")):
            ax = axes[row, col]
            drawn = curves.lines(g.store, ids, y=y, x="env_steps", window=5, methods=mine)
            for line in drawn:
                colour, style = styles[line.label]
                (artist,) = ax.plot(line.x, line.mean, color=colour, ls=style, lw=1.4)
                legend.setdefault(line.label, artist)
                if line.low is not None and line.high is not None:
                    ax.fill_between(line.x, line.low, line.high, color=colour, alpha=0.2, lw=0)
            if y == "distance":  # each target: in its method's colour, grey when shared
                for delta in sorted(set(deltas.values())):
                    whose = [m for m, d in deltas.items() if d == delta]
                    colour = styles[whose[0]][0] if len(whose) == 1 else plots.DELTA_COLOUR
                    name = f"{whose[0]}'s delta" if len(whose) == 1 else "delta (shared)"
                    legend.setdefault(name, ax.axhline(delta, color=colour, ls=":", lw=1.2))
                    ax.annotate(
                        f"delta {delta:g}", (0.0, delta), xycoords=("axes fraction", "data"),
                        xytext=(4, 3), textcoords="offset points", ha="left", fontsize=7,
                        color=colour,
                    )  # fmt: skip
            ax.set_title(env if row == 0 else "")
            ax.set_xlabel("environment steps (all agents)")
            ax.set_ylabel("sigma (parameter noise std)" if y == "sigma" else "distance d")
            ax.grid(alpha=0.3)
            ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
    fig.legend(
        list(legend.values()), list(legend), loc="outside lower center",
        ncols=min(len(legend), 4), fontsize=8, frameon=False,
    )  # fmt: skip
    fig.suptitle(
        "Adaptive parameter noise: sigma, and d against its target delta\n"
        f"(mean over seeds, 95% band where {stats.MIN_SEEDS} or more, 5-episode average)",
        fontsize=10,
    )
    _save(fig, path)
    return True


def frame_strip(study: Study, g: EnvGroup, path: Path) -> None:
    """The first study seed of every method: its final policy's first eval episode."""
    rows = []
    seed = study.seeds[0]
    by_method = {g.methods[r.id]: r for r in g.run_rows() if r.seed == seed}
    for method in [m for m in method_order(study) if m in by_method]:
        run = by_method[method]
        policy = g.store.policy(run.id, "final")
        length = playback.replay(policy, run.env_id, episodes=1, seed=0).lengths[0]
        played = playback.replay(
            policy, run.env_id, episodes=1, seed=0, stills=playback.still_steps(length, FRAMES)
        )
        rows.append((f"{method}\nreturn {played.returns[0]:,.0f}", played.stills))
    title = f"{g.env}, seed {seed} of each method: the final policy's episode (reset seed 0)"
    fig = playback.strip_figure(rows, title)
    _save(fig, path)


def _save(fig: Figure, path: Path) -> None:
    """Every study figure at one resolution; the figure is closed after."""
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _colour(method: str, k: int) -> str:
    if method in plots.COLOURS:
        return plots.COLOURS[method]
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    return str(cycle[k % len(cycle)])


def found_reward_figure(
    groups: Mapping[str, EnvGroup],
    path: Path,
    x: str | Sequence[str] = COMPARED_ON,
    order: Sequence[str] | None = None,
) -> bool:
    """Per sparse env (a column) and clock in `x` (a row): the fraction of each method's
    seeds that have found the reward by then, a step function up to the horizon, saved
    to `path` (PNG); False, and nothing written, without a sparse env. `order`: the
    methods' order in the legend (study_report's: baselines, then the challenger)."""
    clocks = (x,) if isinstance(x, str) else tuple(x)
    rows = sparse_rows(groups, None, clocks)
    envs = list(dict.fromkeys(r.env for r in rows))
    if not envs:
        return False
    methods = list(dict.fromkeys([*(order or []), *(r.method for r in rows)]))
    fig, axes = plt.subplots(
        len(clocks), len(envs), figsize=(4.4 * len(envs), 3.4 * len(clocks)),
        squeeze=False, layout="constrained",
    )  # fmt: skip
    for col, env in enumerate(envs):
        mine = {r.method: r for r in rows if r.env == env}
        for row, clock in enumerate(clocks):
            ax = axes[row, col]
            for k, method in enumerate(methods):
                r = mine.get(method)
                if r is None:
                    continue
                f = r.first_reward[clock]
                hits = np.sort([t for t, c in zip(f.times, f.censored, strict=True) if not c])
                steps = np.concatenate([[0.0], hits, [f.horizon]])
                share = np.concatenate([[0.0], np.arange(1, hits.size + 1), [hits.size]])
                ax.step(
                    steps, share / len(r.seeds), where="post", color=_colour(method, k),
                    lw=1.6, label=f"{method} ({f.found}/{len(r.seeds)})",
                )  # fmt: skip
            # a little past the horizon, so a find at the horizon itself shows
            ax.set_xlim(0, next(iter(mine.values())).first_reward[clock].horizon * 1.03)
            ax.set_ylim(-0.03, 1.03)
            ax.set_title(env if row == 0 else "", fontsize=10)
            ax.set_xlabel(
                "environment steps (all agents)" if clock == "env_steps" else "agent steps"
            )
            ax.set_ylabel("share of seeds that found the reward")
            ax.grid(alpha=0.3)
            ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
            ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(
        "Sparse rewards: share of seeds that found the reward\n"
        "(a training episode of some agent returned above success_above)",
        fontsize=9,
    )
    _save(fig, path)
    return True
