"""The env settings files shipped in the package (`mddpg_cli/settings/*.toml`).

One file per paper env and per sparse-reward task, with its budget, settings and the
return threshold that `compare` reports "env steps to reach". As in rl-baselines3-zoo,
`train` applies the env's file by default, and `compare` and `study` apply it to every
run of the env. `resolve` turns a run's settings into its config, in one place for every
command: field defaults < the env's settings file < `--config FILE` or a study file's
tables < CLI options.
"""

from __future__ import annotations

import functools
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mddpg_cli.config import FIELDS, PAPER_ENVS, TrainConfig, build_config, load_experiment
from mddpg_cli.errors import MddpgError

SETTINGS_DIR = Path(__file__).parent

FILES = {
    "Pendulum-v1": "pendulum.toml",
    "InvertedPendulum-v5": "inverted_pendulum.toml",
    "InvertedDoublePendulum-v5": "inverted_double_pendulum.toml",
    "HalfCheetah-v5": "half_cheetah.toml",
    # The sparse-reward tasks (mddpg_cli/sparse.py), after Plappert et al. (2018, 4.3).
    "MountainCarContinuous-v0": "mountain_car_continuous.toml",
    "mddpg/SparseMountainCar-v0": "sparse_mountain_car.toml",
    "mddpg/SparsePendulum-v1": "sparse_pendulum.toml",
    "mddpg/SparseHalfCheetah-v5": "sparse_half_cheetah.toml",
}
assert set(PAPER_ENVS) <= set(FILES)


def experiment_file(env_id: str) -> Path | None:
    """The shipped settings file of `env_id` (a versioned id), or None if it has none."""
    name = FILES.get(env_id)
    path = SETTINGS_DIR / name if name else None
    return path if path is not None and path.exists() else None


def short_names() -> list[str]:
    """The names `--config` takes for the shipped files (half_cheetah, pendulum, ...)."""
    return sorted(Path(name).stem for name in FILES.values())


def config_path(given: Path) -> Path:
    """`--config`'s file: a bare name (no folder, no suffix) names a shipped settings
    file, so `--config half_cheetah` works wherever mddpg runs; anything else is a path."""
    if given.suffix or len(given.parts) != 1:
        return given
    path = SETTINGS_DIR / f"{given.name}.toml"
    if not path.exists():
        raise MddpgError(
            f"--config {given}: no shipped settings file of that name; use one of "
            f"{', '.join(short_names())}, or a path to a TOML file such as ./{given}.toml."
        )
    return path


def compare_table(env_id: str) -> dict[str, Any]:
    """The `[compare]` table of the env's settings file (threshold, score range, goal)."""
    path = experiment_file(env_id)
    return tomllib.loads(path.read_text()).get("compare", {}) if path else {}


def threshold(env_id: str) -> float | None:
    """The `[compare] threshold` of the env's experiment file, if it has one."""
    value = compare_table(env_id).get("threshold")
    return float(value) if value is not None else None


def score_range(env_id: str) -> tuple[float, float] | None:
    """(random policy's return, best return) of the env's experiment file, if it has them:
    the ends of the normalized score, 0 and 1, that aggregates over envs use."""
    table = compare_table(env_id)
    if "random_return" not in table or "best_return" not in table:
        return None
    return float(table["random_return"]), float(table["best_return"])


@dataclass(frozen=True)
class Resolved:
    """A run's config as `resolve` made it, and where its settings came from."""

    config: TrainConfig  # typed, checked, automatic values filled: what a pack trains
    sources: str  # for the start line: the files that set the settings, lowest first


@functools.lru_cache(maxsize=256)
def _versioned(env_id: str) -> str:
    from mddpg_cli.envs import versioned_id  # gymnasium loads only here

    return versioned_id(env_id)


def resolve(
    cli: dict[str, Any],
    *layers: dict[str, Any],
    config_file: Path | None = None,
    env_settings: bool = True,
) -> Resolved:
    """One run's settings into the config it trains with, in one place for every command:
    field defaults < the env's settings file (unless `env_settings` is off) < `--config
    FILE` < `layers`, lowest first (a grid's or a study file's tables, tuned values) <
    `cli`. Values stay typed (no KEY=VALUE text).

    The env id (from `cli`, else the highest layer or file that names one, else the
    default) becomes the registered, versioned id first (`HalfCheetah` -> `HalfCheetah-v5`):
    it picks the env's settings file and is the id stored with the run, so filters by it
    find it. The method, found the same way, picks the `[per_algo.NAME]` table of each
    file. The result is checked and its automatic values filled (`build_config`), so
    nothing downstream resolves again.
    """
    if config_file is not None:
        config_file = config_path(config_file)
    highest_first = [cli, *reversed(layers)]
    asked = {
        name: next((t[name] for t in highest_first if name in t), None) for name in ("algo", "env")
    }
    from_file = load_experiment(config_file, asked["algo"]) if config_file is not None else {}
    algo, env = (
        asked[name] if asked[name] is not None else from_file.get(name, FIELDS[name].default)
        for name in ("algo", "env")
    )
    if isinstance(env, str) and env.strip():  # other values fail the config's own checks
        env = _versioned(env)
    env_file = experiment_file(env) if env_settings and isinstance(env, str) else None
    if (
        env_file is not None
        and config_file is not None
        and env_file.resolve() == config_file.resolve()
    ):
        env_file = None  # --config is the env's own file: name it once
    values: dict[str, Any] = {}
    if env_file is not None:
        values.update(load_experiment(env_file, algo if isinstance(algo, str) else None))
    for layer in (from_file, *layers, cli):
        values.update(layer)
    values["env"] = env
    files = [f"{env_file.name} (the env's)"] if env_file is not None else []
    files += [str(config_file)] if config_file is not None else []
    return Resolved(build_config(values), ", ".join(files) or "defaults")
