"""The data behind the figures and tables: which stored runs make a line, their series on
a clock, the mean over seeds with its 95% band, and each run's evaluations up to its final one.

A line holds runs that differ by seed alone: runs are grouped by method and by every
learning setting that differs among them (or by `--by` keys), and each line is labelled
by those settings. A line is the mean over its runs at each x where they have data,
with the 95% interval of `stats.mean_ci_columns` (the tables' interval of the mean,
point by point); a run is never extended before its first or past its last point.
Curves read the store only; they never train, and they draw nothing (plots.py does).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from mddpg_cli import stats
from mddpg_cli.axes import CLOCKS, Y_AXES
from mddpg_cli.config import FIELDS, PAPER_ENVS
from mddpg_cli.errors import MddpgError
from mddpg_cli.models import RunRow
from mddpg_cli.settings import threshold
from mddpg_cli.store import RunFilter, Store, read_frame

if TYPE_CHECKING:
    from mddpg_cli.study_file import Study

METHODS = {  # name -> label, in the order of a panel's lines; the same in every figure
    "ddpg": "DDPG (OU action noise)",
    "ddpg-param": "DDPG + parameter noise",
    "multi": "Multi-DDPG + parameter noise",
}
GRID_POINTS = 200
# Settings that never change what a run learns: the trainer stops at `steps` and
# evaluates on its own env with fixed seeds, so `steps`, `eval_every` and
# `eval_episodes` only change when and how precisely a run is measured; the seed is
# what a line averages over. Runs that differ in these alone share a line.
NOT_LEARNING = frozenset(
    {"seed", "device", "threads", "checkpoint_every", "steps", "eval_every", "eval_episodes"}
)
SPLIT_ALWAYS = ("env", "algo")  # a panel per env, and a method is always its own line
RETURN_AXES = ("eval", "train")  # the y axes a return threshold applies to
PARAMETER_NOISE = ("ddpg-param", "multi")  # the methods whose sigma adapts to delta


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
    low: np.ndarray | None  # [points] 95% band (NaN where fewer than MIN_SEEDS runs)
    high: np.ndarray | None
    single: tuple[tuple[int, float, float], ...]  # (run_id, x, y) of runs with one point
    delta: float | None  # the target distance of a parameter-noise method's runs (else None)
    threshold: float | None = None  # the env's return threshold, on a return axis
    # A lone multi run's training returns: each agent's (x, return), smoothed as the line.
    agents: tuple[tuple[np.ndarray, np.ndarray], ...] = ()


# ------------------------------------------------------------------ the runs compared
@dataclass
class EnvGroup:
    """One env's runs of a study (or of plain runs): its store, group and each run's method."""

    env: str
    store: Store
    group: str
    methods: dict[int, str]  # run id -> study method

    def run_rows(self) -> list[RunRow]:
        """The group's runs of these methods, as stored."""
        return [r for r in self.store.runs(RunFilter(group=self.group)) if r.id in self.methods]


def method_order(study: Study) -> list[str]:
    """A study's methods in the order of its tables and legends: baselines, challenger."""
    return [*study.baselines, study.challenger]


def groups_of_runs(store: Store, runs: Sequence[RunRow]) -> dict[str, EnvGroup]:
    """Plain runs (not a study's) as the env groups the tables take: per env, each run's
    method its algo."""
    found: dict[str, EnvGroup] = {}
    for run in runs:
        g = found.setdefault(run.env_id, EnvGroup(run.env_id, store, run.group_name or "", {}))
        g.methods[run.id] = run.algo
    return found


@dataclass(frozen=True)
class Evaluated:
    """The finished runs with an evaluation among some runs, and their evaluations."""

    runs: pd.DataFrame  # the runs table's rows of those runs, by seed
    evals: pd.DataFrame  # their evaluations, by run and in order (idx)
    others: pd.DataFrame  # the other runs: not finished, or finished with no evaluation

    def finals(self) -> pd.DataFrame:
        """Each run's final evaluation (its last), indexed by run id."""
        return self.evals.groupby("run_id").tail(1).set_index("run_id")

    def curves(self) -> dict[int, np.ndarray]:
        """run id -> its evaluations' mean returns, in order."""
        return {int(k): v["mean_return"].to_numpy(float) for k, v in self.evals.groupby("run_id")}

    @property
    def finished(self) -> int:
        """How many of the runs finished (with or without an evaluation)."""
        return len(self.runs) + int((self.others["status"] == "finished").sum())


def evaluated(store: Store, run_ids: list[int], env: str | None = None) -> Evaluated:
    """The runs of `run_ids` (on `env` only, if given) that finished with an evaluation,
    by seed, with their evaluations up to the final one: what every table compares."""
    runs = read_frame(store, "runs", run_ids)
    if env is not None:
        runs = runs[runs["env_id"] == env]
    evals = read_frame(store, "evals", run_ids, clocks=True).sort_values(["run_id", "idx"])
    # numpy's default sort, as each table sorted before: runs of one seed (of different
    # methods) keep the order it gives them, which sets the order of a table's methods
    finished = runs[runs["status"] == "finished"].sort_values("seed")
    kept = finished["run_id"].isin(evals["run_id"])
    others = pd.concat([runs[runs["status"] != "finished"], finished[~kept]])
    done = finished[kept]
    return Evaluated(done, evals[evals["run_id"].isin(done["run_id"])], others)


# ------------------------------------------------------------------ lines of a figure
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
    x_column = CLOCKS[x].column
    runs = read_frame(store, "runs", run_ids)[
        ["run_id", "env_id", "algo", "seed", "agents", "config"]
    ]
    points = read_frame(store, table, run_ids, clocks=True)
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


def sort_key(values: tuple[Any, ...]) -> tuple[tuple[int, Any], ...]:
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
    # The band of each stretch comes from the runs that have data there, and only where
    # they are MIN_SEEDS or more (two seeds' bootstrap only spans their min and max).
    for pattern in {tuple(column) for column in has.T if column.sum() >= stats.MIN_SEEDS}:
        rows = np.array(pattern)
        columns = np.all(has == rows[:, None], axis=0)
        low[columns], high[columns] = stats.mean_ci_columns(values[np.ix_(rows, columns)])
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
    methods: Mapping[int, str] | None = None,
) -> list[Line]:
    """The lines of the figure, panel by panel (paper envs first), method by method.

    Without `by`, the runs of one method on one env are split by every learning
    setting that differs among them; with `by`, by those settings, and a run that
    differs from its line's others in any other learning setting is an error. With
    `methods` (run id -> a study's method name, in the study's order), a line is a
    method's runs, labelled by its name. On a return axis each line carries its env's
    threshold; the training returns of a run alone on its panel carry each of its
    agents' returns (multi).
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
        level = threshold(env) if y in RETURN_AXES else None
        present = set(panel["algo"])
        drawn: list[Line] = []
        if methods is not None:  # a study's lines: one per method, named by it
            ids_of: dict[str, list[int]] = {}
            for r in sorted(int(r) for r in panel["run_id"].unique()):
                ids_of.setdefault(methods[r], []).append(r)
            for name in sorted(ids_of, key=list(dict.fromkeys(methods.values())).index):
                members = ids_of[name]
                algo = configs[members[0]]["algo"]
                delta = configs[members[0]].get("delta") if algo in PARAMETER_NOISE else None
                chosen = panel[panel["run_id"].isin(members)]
                drawn.append(_line(chosen, members, env, algo, (), window, delta, level, name))
            result += drawn
            continue
        for algo in [m for m in METHODS if m in present] + sorted(present - set(METHODS)):
            chosen = panel[panel["algo"] == algo]
            ids = sorted(int(r) for r in chosen["run_id"].unique())
            keys = by if by is not None else _differing([configs[r] for r in ids])
            groups: dict[tuple[Any, ...], list[int]] = {}
            for r in ids:
                groups.setdefault(tuple(configs[r].get(k) for k in keys), []).append(r)
            for values in sorted(groups, key=sort_key):
                members = groups[values]
                if by is not None:
                    _check_only_seeds_differ(members, configs, by, algo, env)
                settings = tuple(zip(keys, values, strict=True))
                # a line's runs share every learning setting, delta among them
                delta = configs[members[0]].get("delta") if algo in PARAMETER_NOISE else None
                drawn.append(_line(chosen, members, env, algo, settings, window, delta, level))
        if y == "train" and len(drawn) == 1 and len(drawn[0].run_ids) == 1:
            drawn[0] = replace(drawn[0], agents=agent_curves(store, drawn[0].run_ids[0], x, window))
        result += drawn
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
    level: float | None,
    name: str | None = None,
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
    label = name or ", ".join(
        [METHODS.get(algo, algo), *(f"{k}={_value_text(v)}" for k, v in settings)]
    )
    return Line(
        env, algo, label, settings, tuple(members), grid, mean, runs, low, high, single, delta,
        level,
    )  # fmt: skip


def agent_curves(
    store: Store, run_id: int, x: str, window: int
) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """Every running agent's training returns (x, return) of a run: none for one agent."""
    agents = read_frame(store, "agents", [run_id])
    if agents["agent"].nunique() < 2:
        return ()
    column = CLOCKS[x].column
    episodes = _complete(read_frame(store, "episodes", [run_id], clocks=True))
    merged = agents.merge(episodes[["idx", column]], left_on="episode", right_on="idx")
    return tuple(
        (g[column].to_numpy(), smooth(g["episode_return"].to_numpy(float), window))
        for _, g in merged.groupby("agent")
    )
