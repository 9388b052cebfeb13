"""A study file read and checked into typed objects: the envs with their budgets and
settings, the named methods, the seeds, the comparison, the tuning and the report.

Every mistake is one line naming the file, the key and the fix. `read` checks the file
itself; `study.load` also checks every cell's settings. The format, with the paper's
study as its worked example, is described in docs/study-file.md.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

from mddpg_cli.axes import COMPARED_ON
from mddpg_cli.config import FIELDS, Algo, check_setting, read_toml
from mddpg_cli.errors import MddpgError
from mddpg_cli.suggest import did_you_mean

SCORES = ("last_quarter", "final")
SAMPLERS = ("grid", "tpe")
# Settings a study chooses itself, per cell: never set in a settings table.
CHOSEN = ("algo", "env", "seed", "steps")


def short(env_id: str) -> str:
    """`HalfCheetah-v5` -> `half_cheetah`, `mddpg/SparsePendulum-v1` -> `sparse_pendulum`:
    an env's name in file and group names (`{env}` in the study file's templates)."""
    name = env_id.rpartition(":")[2].rpartition("/")[2].split("-v")[0]
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


@dataclass(frozen=True)
class Method:
    name: str
    algo: str
    settings: dict[str, Any]


@dataclass(frozen=True)
class Param:
    """One tuned setting: a list of choices, or a range (low, high, log scale or not); or a
    bundle: a named list of tables of settings that go together, one of them chosen."""

    name: str
    choices: tuple[Any, ...] = ()
    low: float | None = None
    high: float | None = None
    log: bool = False
    bundle: bool = False

    @property
    def is_range(self) -> bool:
        return not self.choices

    @property
    def settings(self) -> tuple[str, ...]:
        """The settings this parameter sets."""
        if self.bundle:
            return tuple(dict.fromkeys(k for choice in self.choices for k in choice))
        return (self.name,)

    def expand(self, value: Any) -> dict[str, Any]:
        """The settings of one value of it (a bundle's value is its choice's index)."""
        return dict(self.choices[value]) if self.bundle else {self.name: value}


@dataclass(frozen=True, kw_only=True)
class Tuning:
    seeds: tuple[int, ...]
    budget: Fraction  # of each env's study budget
    evaluations: int  # per tuning run: eval_every = tuning budget // evaluations
    score: str  # last_quarter (mean eval return over the last quarter) or final
    sampler: str  # grid or tpe
    trials: int  # tpe: trials per env and method (grid: every combination)
    prune: bool  # median pruner on the trials' evaluation curves
    parallel: int  # trials at once (0: one per core)
    db: Path
    out: Path  # the chosen settings (TOML), which `study run` applies
    space: dict[str, tuple[Param, ...]]  # method -> its own settings
    shared: dict[str, tuple[Param, ...]]  # env -> settings tuned for every method together

    def steps(self, budget: int) -> int:
        return int(self.budget * budget)

    def params(self, env: str, method: str) -> tuple[Param, ...]:
        """The env's shared settings first, then the method's own."""
        return self.shared.get(env, ()) + self.space.get(method, ())


@dataclass(frozen=True, kw_only=True)
class Reference:
    """Published points to mark on Figure 4, at one method's steps per agent."""

    label: str
    agents: int  # the reference's agents per env step: its env steps are agents x these
    points: dict[str, tuple[float, float]]  # env -> (agent steps, return)


@dataclass(frozen=True, kw_only=True)
class ReportPlan:
    out: Path
    frames: str | None  # the env of the frame strip
    thresholds: dict[str, float]  # over the env settings files' thresholds
    reference: Reference | None


@dataclass(frozen=True, kw_only=True)
class EnvPlan:
    steps: int
    settings: dict[str, Any]
    seeds: tuple[int, ...] | None = None  # the env's own study seeds, over the file's


@dataclass(frozen=True, kw_only=True)
class Study:
    path: Path
    name: str
    seeds: tuple[int, ...]
    settings: dict[str, Any]
    envs: dict[str, EnvPlan]
    methods: dict[str, Method]
    challenger: str
    baselines: tuple[str, ...]
    clocks: tuple[str, ...]
    db: str  # template: {env} is the env's short name; relative to the study file
    group: str  # template, as db
    tune: Tuning | None
    report: ReportPlan
    jobs: int = 0  # packs at once (0: one per core)
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    def seeds_of(self, env: str) -> tuple[int, ...]:
        """The study seeds of `env`: its own (`seeds` in its table) or the file's."""
        return self.envs[env].seeds or self.seeds

    def db_path(self, env: str, override: str | None = None) -> str:
        """The run database of `env`'s group: `override` (--db) or the file's template."""
        if override is not None:
            return override
        path = Path(self.db.format(env=short(env), study=self.name))
        return str(path if path.is_absolute() else self.path.parent / path)

    def group_name(self, env: str) -> str:
        return self.group.format(env=short(env), study=self.name)


def file_error(path: Path, key: str, problem: str) -> MddpgError:
    """A mistake in the study file: `FILE: KEY: PROBLEM`."""
    return MddpgError(f"{path}: {key}: {problem}")


def _table(path: Path, data: dict[str, Any], key: str, allowed: tuple[str, ...]) -> None:
    for name in data:
        if name not in allowed:
            hint = did_you_mean(name, allowed, f"use {', '.join(allowed)}.")
            raise file_error(path, f"{key}{name}" if key else name, f"unknown key; {hint}")


def _settings(path: Path, key: str, values: Any) -> dict[str, Any]:
    """A table of training settings, every name checked (algo, env, seed, steps excluded)."""
    if not isinstance(values, dict):
        raise file_error(path, key, "must be a table of settings, such as { hidden = 64 }.")
    for name, value in values.items():
        if name in CHOSEN:
            raise file_error(
                path, f"{key}.{name}", "is chosen by the study (methods, envs, seeds, budgets)."
            )
        if name not in FIELDS:
            hint = did_you_mean(name, FIELDS, "see `mddpg train --help`.")
            raise file_error(path, f"{key}.{name}", f"unknown setting; {hint}")
        try:  # the rules between settings are checked per cell, once a cell has them all
            check_setting(name, value)
        except MddpgError as exc:
            raise file_error(path, f"{key}.{name}", str(exc)) from None
    return dict(values)


def _seeds(path: Path, key: str, value: Any) -> tuple[int, ...]:
    """`seeds = 5` (0-4), or a list of seeds."""
    if isinstance(value, int) and not isinstance(value, bool) and value >= 1:
        return tuple(range(value))
    if (
        isinstance(value, list)
        and value
        and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in value)
        and len(set(value)) == len(value)
    ):
        return tuple(value)
    raise file_error(
        path, key, "must be a count (5 means seeds 0-4) or a list of distinct seeds >= 0."
    )


def _params(path: Path, key: str, table: Any) -> tuple[Param, ...]:
    if not isinstance(table, dict) or not table:
        raise file_error(
            path, key, "is an empty search space; give settings such as ou_dt = [0.01, 1.0]."
        )
    params = []
    for name, space in table.items():
        where = f"{key}.{name}"
        if isinstance(space, list) and space and all(isinstance(c, dict) for c in space):
            for choice in space:  # a bundle: settings chosen together
                _settings(path, where, choice)
            params.append(Param(name, tuple(space), bundle=True))
        elif isinstance(space, list):
            if len(space) < 1:
                raise file_error(path, where, "has no choices; give a list such as [0.01, 1.0].")
            for choice in space:
                _settings(path, key, {name: choice})
            params.append(Param(name, tuple(space)))
        elif isinstance(space, dict):
            _table(path, space, f"{where}.", ("low", "high", "log"))
            low, high = space.get("low"), space.get("high")
            if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in (low, high)):
                raise file_error(
                    path,
                    where,
                    "a range needs numbers low and high, e.g. {low = 1e-4, high = 1e-3}.",
                )
            assert isinstance(low, int | float) and isinstance(high, int | float)
            if not low < high or (space.get("log") and low <= 0):
                raise file_error(path, where, "needs low < high (and low > 0 with log = true).")
            _settings(path, key, {name: low})
            _settings(path, key, {name: high})
            params.append(Param(name, (), float(low), float(high), bool(space.get("log", False))))
        else:
            raise file_error(path, where, "must be a list of choices or a range {low, high, log}.")
    return tuple(params)


def read(path: Path) -> Study:
    """Read a study file and check the file itself (`study.load` checks its cells too)."""
    data = read_toml(path, "study file")
    top = ("name", "seeds", "db", "group", "jobs", "settings", "env", "methods", "compare",
           "tune", "report")  # fmt: skip
    _table(path, data, "", top)
    for required in ("name", "env", "methods"):
        if required not in data:
            raise file_error(path, required, "is missing; see docs/study-file.md for the format.")
    name = data["name"]
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise file_error(path, "name", "must be a word of letters, digits, _ . or -.")
    seeds = _seeds(path, "seeds", data.get("seeds", 5))
    settings = _settings(path, "settings", data.get("settings", {}))
    if not isinstance(data["env"], dict) or not data["env"]:
        raise file_error(path, "env", 'needs at least one [env."ENV_ID"] table with its steps.')
    envs: dict[str, EnvPlan] = {}
    for env_id, table in data["env"].items():
        key = f'env."{env_id}"'
        if not isinstance(table, dict) or "steps" not in table:
            raise file_error(path, key, "needs steps = BUDGET (total env steps per run).")
        steps = table["steps"]
        if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
            raise file_error(path, f"{key}.steps", "must be a whole number of env steps >= 1.")
        own = _seeds(path, f"{key}.seeds", table["seeds"]) if "seeds" in table else None
        rest = {k: v for k, v in table.items() if k not in ("steps", "seeds")}
        envs[env_id] = EnvPlan(steps=steps, settings=_settings(path, key, rest), seeds=own)
    methods = _methods(path, data["methods"])
    challenger, baselines, clocks = _compare(path, data.get("compare", {}), methods)
    db = data.get("db", "{study}.db")
    group = data.get("group", "{study}-{env}")
    for key, template in (("db", db), ("group", group)):
        if not isinstance(template, str) or not template.strip():
            raise file_error(path, key, "must be text such as {study}-{env}.")
        try:
            template.format(env="x", study="x")
        except (KeyError, IndexError, ValueError):
            raise file_error(path, key, "may name only {env} and {study}.") from None
    if "{env}" not in group and len(envs) > 1:
        raise file_error(
            path, "group", "must contain {env}: each env's runs are a group of their own."
        )
    jobs = data.get("jobs", 0)
    if not isinstance(jobs, int) or isinstance(jobs, bool) or jobs < 0:
        raise file_error(path, "jobs", "must be a whole number of packs at once (0: one per core).")
    every_seed = tuple(sorted(set(seeds).union(*(e.seeds or () for e in envs.values()))))
    tune = _tuning(path, data["tune"], every_seed, envs, methods) if "tune" in data else None
    report = _report(path, data.get("report", {}), envs)
    return Study(
        path=path, name=name, seeds=seeds, settings=settings, envs=envs, methods=methods,
        challenger=challenger, baselines=baselines, clocks=clocks, db=db, group=group,
        tune=tune, report=report, jobs=jobs, raw=data,
    )  # fmt: skip


def _methods(path: Path, table: Any) -> dict[str, Method]:
    if not isinstance(table, dict) or not table:
        raise file_error(path, "methods", 'needs entries such as multi = { algo = "multi" }.')
    algos = tuple(a.value for a in Algo)
    methods = {}
    for name, entry in table.items():
        key = f"methods.{name}"
        if not isinstance(entry, dict) or "algo" not in entry:
            raise file_error(path, key, 'needs an algo, e.g. { algo = "multi", agents = 5 }.')
        algo = entry["algo"]
        if algo not in algos:
            close = did_you_mean(str(algo), algos)
            advice = f"{close} use" if close else "use"
            raise file_error(
                path, f"{key}.algo", f"unknown algo {algo!r}; {advice} {', '.join(algos)}."
            )
        rest = {k: v for k, v in entry.items() if k != "algo"}
        methods[name] = Method(name, algo, _settings(path, key, rest))
    return methods


def _compare(
    path: Path, table: Any, methods: dict[str, Method]
) -> tuple[str, tuple[str, ...], tuple[str, ...]]:
    _table(path, table, "compare.", ("challenger", "baselines", "clocks"))
    default = next((m for m in methods if methods[m].algo == Algo.MULTI), next(iter(methods)))
    challenger = table.get("challenger", default)
    if challenger not in methods:
        raise file_error(
            path,
            "compare.challenger",
            f"{challenger!r} is not a method; use one of {', '.join(methods)}.",
        )
    baselines = table.get("baselines", [m for m in methods if m != challenger])
    for b in baselines:
        if b not in methods or b == challenger:
            raise file_error(
                path, "compare.baselines", f"{b!r} is not a method other than the challenger."
            )
    clocks = table.get("clocks", list(COMPARED_ON))
    for c in clocks:
        if c not in COMPARED_ON:
            raise file_error(
                path, "compare.clocks", f"unknown clock {c!r}; use {', '.join(COMPARED_ON)}."
            )
    return challenger, tuple(baselines), tuple(clocks)


def _budget(path: Path, value: Any) -> Fraction:
    try:
        budget = (
            Fraction(value)
            if isinstance(value, str | int | float) and not isinstance(value, bool)
            else None
        )
    except (ValueError, ZeroDivisionError):
        budget = None
    if budget is None or not 0 < budget <= 1:
        raise file_error(
            path,
            "tune.budget",
            'must be a fraction of the study budget in (0, 1], e.g. "1/3" or 0.5.',
        )
    return budget


def _tuning(
    path: Path,
    table: Any,
    seeds: tuple[int, ...],
    envs: dict[str, EnvPlan],
    methods: dict[str, Method],
) -> Tuning:
    allowed = ("seeds", "budget", "evaluations", "score", "sampler", "trials", "prune",
               "parallel", "db", "out", "space", "shared")  # fmt: skip
    _table(path, table, "tune.", allowed)
    tune_seeds = _seeds(path, "tune.seeds", table.get("seeds", [100, 101, 102]))
    overlap = sorted(set(tune_seeds) & set(seeds))
    if overlap:
        raise file_error(
            path, "tune.seeds",
            f"seed {overlap[0]} is also a study seed; tune on other seeds (e.g. 100 and up) "
            "so the reported runs are held out.",
        )  # fmt: skip
    score = table.get("score", "last_quarter")
    if score not in SCORES:
        raise file_error(path, "tune.score", f"must be one of {', '.join(SCORES)}.")
    sampler = table.get("sampler", "grid")
    if sampler not in SAMPLERS:
        raise file_error(path, "tune.sampler", f"must be one of {', '.join(SAMPLERS)}.")
    space = _space(path, table.get("space", {}), methods)
    shared = _shared(path, table.get("shared", {}), envs)
    if not space and not shared:
        raise file_error(
            path,
            "tune.space",
            "is empty; give each method its search space, e.g. [tune.space.multi] "
            "ou_dt = [0.01, 1.0].",
        )
    if sampler == "grid":
        for where, params in [*space.items(), *shared.items()]:
            if any(p.is_range for p in params):
                raise file_error(
                    path,
                    f"tune.space.{where}",
                    'a range needs sampler = "tpe"; the grid sampler takes choices.',
                )
    trials = table.get("trials", 0)
    if sampler == "tpe" and (not isinstance(trials, int) or trials < 1):
        raise file_error(
            path, "tune.trials", 'sampler = "tpe" needs trials = N per env and method.'
        )
    evaluations = table.get("evaluations", 30)
    if not isinstance(evaluations, int) or evaluations < 1:
        raise file_error(path, "tune.evaluations", "must be a whole number of evaluations >= 1.")
    parallel = table.get("parallel", 0)
    if not isinstance(parallel, int) or isinstance(parallel, bool) or parallel < 0:
        raise file_error(
            path, "tune.parallel", "must be a whole number of trials at once (0: one per core)."
        )
    db = Path(table.get("db", f"{path.stem}-tuning.db"))
    out = Path(table.get("out", f"{path.stem}-tuned.toml"))
    return Tuning(
        seeds=tune_seeds, budget=_budget(path, table.get("budget", "1/3")),
        evaluations=evaluations, score=score, sampler=sampler, trials=int(trials),
        prune=bool(table.get("prune", False)), parallel=parallel,
        db=db if db.is_absolute() else path.parent / db,
        out=out if out.is_absolute() else path.parent / out, space=space, shared=shared,
    )  # fmt: skip


def _space(path: Path, table: Any, methods: dict[str, Method]) -> dict[str, tuple[Param, ...]]:
    """`[tune.space.METHOD]`: each method's own search space, none of it fixed by its entry."""
    if not isinstance(table, dict):
        raise file_error(
            path, "tune.space", "must hold one table per method, e.g. [tune.space.multi]."
        )
    space = {}
    for method, params in table.items():
        if method not in methods:
            raise file_error(
                path, f"tune.space.{method}", f"is not a method; use one of {', '.join(methods)}."
            )
        space[method] = _params(path, f"tune.space.{method}", params)
        overlap_keys = [
            k for p in space[method] for k in p.settings if k in methods[method].settings
        ]
        if overlap_keys:
            raise file_error(
                path,
                f"tune.space.{method}.{overlap_keys[0]}",
                "is fixed by the method's entry; tune it or fix it, not both.",
            )
    return space


def _shared(path: Path, table: Any, envs: dict[str, EnvPlan]) -> dict[str, tuple[Param, ...]]:
    """`[tune.shared."ENV"]`: settings every method of an env is tuned at together
    (choices only)."""
    shared = {}
    for env, params in table.items():
        if env not in envs:
            raise file_error(
                path,
                f'tune.shared."{env}"',
                f"is not an env of the study; use one of {', '.join(envs)}.",
            )
        shared[env] = _params(path, f'tune.shared."{env}"', params)
        if any(p.is_range for p in shared[env]):
            raise file_error(
                path,
                f'tune.shared."{env}"',
                "shared settings take choices only (every method is tuned at each).",
            )
    return shared


def _report(path: Path, table: Any, envs: dict[str, EnvPlan]) -> ReportPlan:
    _table(path, table, "report.", ("out", "frames", "threshold", "reference"))
    out = Path(table.get("out", "."))
    frames = table.get("frames")
    if frames is not None and frames not in envs:
        raise file_error(path, "report.frames", f"{frames!r} is not an env of the study.")
    thresholds = {}
    for env, value in table.get("threshold", {}).items():
        if env not in envs or not isinstance(value, int | float) or isinstance(value, bool):
            raise file_error(
                path, f'report.threshold."{env}"', "must be a number for an env of the study."
            )
        thresholds[env] = float(value)
    reference = None
    if "reference" in table:
        ref = table["reference"]
        _table(path, ref, "report.reference.", ("label", "agents", "points"))
        points = {}
        for env, point in ref.get("points", {}).items():
            if env not in envs or not (isinstance(point, list) and len(point) == 2):
                raise file_error(
                    path,
                    f'report.reference.points."{env}"',
                    "must be [agent_steps, return] for an env of the study.",
                )
            points[env] = (float(point[0]), float(point[1]))
        reference = Reference(
            label=str(ref.get("label", "reference")), agents=int(ref.get("agents", 1)),
            points=points,
        )  # fmt: skip
    return ReportPlan(
        out=out if out.is_absolute() else path.parent / out, frames=frames,
        thresholds=thresholds, reference=reference,
    )  # fmt: skip
