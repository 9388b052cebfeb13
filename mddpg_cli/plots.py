"""The paper's Figure-4 plots from stored runs: reward (or sigma, d, losses) vs steps.

One panel per env, one line per method in fixed colours, the mean over seeds on
a common x grid with a shaded 95% bootstrap band. A single run draws its own
curve; for `multi` training returns it adds every agent's return as thin lines.
Plots read the store only; they never train.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from scipy import stats as sps

from mddpg_cli.axes import X_AXES, Y_AXES
from mddpg_cli.config import PAPER_ENVS
from mddpg_cli.errors import MddpgError
from mddpg_cli.outputs import check_output_file
from mddpg_cli.store import Store, read_frame

SUFFIXES = (".png", ".svg", ".pdf")
METHODS = {  # name -> (colour, label); the same in every figure
    "ddpg": ("#1f77b4", "DDPG (OU action noise)"),
    "ddpg-param": ("#ff7f0e", "DDPG + parameter noise"),
    "multi": ("#2ca02c", "Multi-DDPG + parameter noise"),
}
GRID_POINTS = 200


def check_output(out: Path) -> None:
    check_output_file(out, "--out", SUFFIXES)


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average over `window` points (the first points average fewer)."""
    if window <= 1 or values.size == 0:
        return values
    csum = np.cumsum(np.insert(values, 0, 0.0))
    stop = np.arange(1, values.size + 1)
    start = np.maximum(stop - window, 0)
    return (csum[stop] - csum[start]) / (stop - start)


def series(store: Store, run_ids: list[int], y: str, x: str) -> pd.DataFrame:
    """Long frame: run_id, env_id, algo, seed, x, y (NaN rows dropped)."""
    table, column, _ = Y_AXES[y]
    x_column = X_AXES[x][0]
    runs = read_frame(store, "runs", run_ids)[["run_id", "env_id", "algo", "seed", "agents"]]
    points = read_frame(store, table, run_ids)
    frame = points[["run_id", x_column, column]].rename(columns={x_column: "x", column: "y"})
    frame = frame.dropna(subset=["y"]).merge(runs, on="run_id").sort_values(["run_id", "x"])
    return frame


def _band(curves: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """95% percentile-bootstrap interval of the mean over seeds at every grid point."""
    if curves.shape[0] < 2:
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


def _on_grid(runs: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Each run interpolated onto the x-range all runs cover: `[runs, GRID_POINTS]`."""
    start = max(x[0] for x, _ in runs)
    stop = min(x[-1] for x, _ in runs)
    if stop <= start:
        stop = max(x[-1] for x, _ in runs)
    grid = np.linspace(start, stop, GRID_POINTS)
    return grid, np.stack([np.interp(grid, x, y) for x, y in runs])


def figure(
    store: Store,
    run_ids: list[int],
    *,
    y: str = "eval",
    x: str = "env_steps",
    window: int = 1,
    title: str | None = None,
) -> Figure:
    data = series(store, run_ids, y, x)
    if data.empty:
        raise MddpgError(
            f"the selected runs have no {y} data to plot yet; pick runs that "
            "finished at least one episode or evaluation (see `mddpg runs`)."
        )
    # The paper's envs in its order first, then any other env by name.
    order = {env: i for i, env in enumerate(PAPER_ENVS)}
    envs = sorted(data["env_id"].unique(), key=lambda e: (order.get(e, len(order)), e))
    cols = min(len(envs), 2) if len(envs) > 1 else 1
    rows = math.ceil(len(envs) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6.4 * cols, 4.4 * rows), squeeze=False)
    single = data["run_id"].nunique() == 1
    for ax, env in zip(axes.flat, envs, strict=False):
        panel = data[data["env_id"] == env]
        for algo in [m for m in METHODS if m in set(panel["algo"])] + sorted(
            set(panel["algo"]) - set(METHODS)
        ):
            colour, label = METHODS.get(algo, ("#7f7f7f", algo))
            chosen = panel[panel["algo"] == algo]
            per_run = [
                (g["x"].to_numpy(float), smooth(g["y"].to_numpy(float), window))
                for _, g in chosen.groupby("run_id")
            ]
            seeds = len(per_run)
            if single or seeds == 1:
                xs, ys = per_run[0]
                ax.plot(
                    xs,
                    ys,
                    color=colour,
                    lw=1.8,
                    marker="o" if xs.size < 30 else None,
                    ms=3,
                    label=f"{label} (run {int(chosen['run_id'].iloc[0])})",
                )
            else:
                grid, curves = _on_grid(per_run)
                ax.plot(
                    grid,
                    curves.mean(axis=0),
                    color=colour,
                    lw=1.8,
                    label=f"{label} (mean of {seeds} seeds, 95% CI)",
                )
                band = _band(curves)
                if band is not None:
                    ax.fill_between(grid, band[0], band[1], color=colour, alpha=0.2, lw=0)
        if single and y == "train":
            _agent_lines(store, ax, int(panel["run_id"].iloc[0]), x, window)
        ax.set_title(env)
        ax.set_xlabel(X_AXES[x][1])
        ax.set_ylabel(Y_AXES[y][2])
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
        ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
    for ax in list(axes.flat)[len(envs) :]:
        ax.set_visible(False)
    fig.suptitle(title or f"{Y_AXES[y][2]} vs {X_AXES[x][1]}")
    fig.tight_layout()
    return fig


def _agent_lines(store: Store, ax: plt.Axes, run_id: int, x: str, window: int) -> None:
    """Every running agent's training return as a thin line (multi only)."""
    agents = read_frame(store, "agents", [run_id])
    if agents["agent"].nunique() < 2:
        return
    episodes = read_frame(store, "episodes", [run_id])
    merged = agents.merge(episodes[["idx", X_AXES[x][0]]], left_on="episode", right_on="idx")
    for agent, g in merged.groupby("agent"):
        ax.plot(
            g[X_AXES[x][0]],
            smooth(g["episode_return"].to_numpy(float), window),
            lw=0.6,
            alpha=0.5,
            color="#444444",
            label="each agent" if agent == 0 else None,
        )
    ax.legend(fontsize=8, loc="best")


def write(fig: Figure, out: Path) -> Path:
    check_output(out)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
