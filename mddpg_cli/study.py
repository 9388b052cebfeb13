"""A study's cells and their runs: one run's settings through the one precedence of every
command (defaults < the env's settings file < the study file < CLI), the tuned settings,
and the grid's jobs (`grid.plan` matches each cell to its stored run).

`load` reads a study file (`study_file.read`) and checks every cell's settings.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from mddpg_cli import grid
from mddpg_cli.errors import MddpgError
from mddpg_cli.grid import Job, matches
from mddpg_cli.study_file import Study, file_error, read


def load(path: Path) -> Study:
    """Read and check a study file: the file itself, then every cell's settings (and that
    every budget, and every tuning budget, is above learning_starts)."""
    from mddpg_cli.envs import versioned_id

    study = read(path)
    tune = study.tune
    for env in study.envs:  # an env id that makes no env is the env table's mistake
        try:
            versioned_id(env)
        except MddpgError as exc:
            raise file_error(path, f'env."{env}"', str(exc)) from None
    for env in study.envs:  # every cell's settings are valid, and every budget can learn
        seen: dict[str, dict[str, Any]] = {}  # method -> its cell's config on this env
        for method in study.methods:
            config = cell(study, env, method, study.seeds[0], {}).config
            mine = config.to_dict()
            twin = next((m for m, c in seen.items() if matches(c, mine)), None)
            if twin is not None:  # its runs would be the other's: the comparison is void
                raise file_error(
                    path, f"methods.{method}",
                    f"has the same settings as methods.{twin} on {env}, so their runs "
                    "would be the same runs; give it the setting it differs in.",
                )  # fmt: skip
            seen[method] = mine
            if config.steps <= config.learning_starts:
                raise file_error(
                    path, f'env."{env}".steps',
                    f"{config.steps} is not above learning_starts ({config.learning_starts}): "
                    "no update would run; raise the budget.",
                )  # fmt: skip
            if tune is not None and tune.steps(config.steps) <= config.learning_starts:
                raise file_error(
                    path, "tune.budget",
                    f"{tune.steps(config.steps)} tuning steps on {env} are not above "
                    f"learning_starts ({config.learning_starts}); raise the fraction.",
                )  # fmt: skip
    return study


# ------------------------------------------------------------------ the cells' settings
Tuned = dict[str, dict[str, dict[str, Any]]]  # env -> ("shared" or method) -> settings


def read_tuned(study: Study) -> Tuned:
    """The tuned settings `study tune` wrote (empty without a tuning or its file)."""
    if study.tune is None or not study.tune.out.exists():
        return {}
    try:
        return tomllib.loads(study.tune.out.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise MddpgError(
            f"{study.tune.out} is not valid TOML: {exc}; run `mddpg study tune` again."
        ) from None


def tuned_for(tuned: Tuned, env: str, method: str) -> dict[str, Any]:
    chosen = tuned.get(env, {})
    return {**chosen.get("shared", {}), **chosen.get(method, {})}


def cell(
    study: Study,
    env: str,
    method: str,
    seed: int,
    tuned: dict[str, Any],
    *,
    steps: int | None = None,
    extra: dict[str, Any] | None = None,
) -> Job:
    """One run of the study (`grid.cell`): defaults < the env's settings file < the study
    file (its settings, the env's table, the method's entry, then `tuned`) < `extra` (the
    CLI's). A setting the study file gets wrong is said with the method and env."""
    m = study.methods[method]
    layers = (study.settings, study.envs[env].settings, m.settings, tuned)
    try:
        return grid.cell(
            env, m.algo, seed, *layers, steps=steps or study.envs[env].steps, given=extra,
            method=method,
        )  # fmt: skip
    except MddpgError as exc:
        raise MddpgError(f"{study.path}: methods.{method} on {env}: {exc}") from None


# ------------------------------------------------------------------- the cells' runs
def jobs_for(
    study: Study,
    env: str,
    methods: list[str],
    seeds: tuple[int, ...],
    tuned: Tuned | dict[str, dict[str, Any]],
    *,
    steps: int | None = None,
    extra: dict[str, Any] | None = None,
    trial: dict[str, Any] | None = None,
) -> list[Job]:
    """The grid cells of one env's group: every method x seed (`trial`: a tuning trial's
    values, in place of the tuned settings)."""
    jobs = []
    for method in methods:
        chosen = trial if trial is not None else tuned_for(tuned, env, method)  # type: ignore[arg-type]
        jobs += [cell(study, env, method, seed, chosen, steps=steps, extra=extra) for seed in seeds]
    return jobs


def method_of_runs(study: Study, env: str, tuned: Tuned, runs: list[Any]) -> dict[int, str]:
    """run id -> the study method whose cell (at the run's seed) the run is."""
    found: dict[int, str] = {}
    for method in study.methods:
        for seed in study.seeds_of(env):
            (job,) = jobs_for(study, env, [method], (seed,), tuned)
            wanted = job.config.to_dict()
            for run in runs:
                if run.id not in found and run.seed == seed and matches(run.config, wanted):
                    found[run.id] = method
                    break
    return found


def stored_runs(
    study: Study, db: str | None = None, *, read_only: bool = False
) -> dict[str, tuple[Any, str, dict[int, str]]]:
    """Each env of the study whose database and group have runs of its cells: the store
    (opened read-only with `read_only`), the group and each run's method (run id ->
    method). Refused when no env has any."""
    from mddpg_cli.store import RunFilter, Store

    tuned = read_tuned(study)
    found = {}
    for env in study.envs:
        path = study.db_path(env, db)
        if "://" not in path and not Path(path).exists():
            continue
        store = Store(path, create=False, read_only=read_only)
        group = study.group_name(env)
        runs = [r for r in store.runs(RunFilter(group=group)) if r.env_id == env]
        methods = method_of_runs(study, env, tuned, runs)
        if methods:
            found[env] = (store, group, methods)
    if not found:
        raise MddpgError(
            f"no env of {study.path} has runs yet; run `mddpg study run {study.path}` first."
        )
    return found
