"""The experiment files under `experiments/`: one per paper env, with its budget,
settings and the return threshold that `compare` reports "env steps to reach".
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from mddpg_cli.config import PAPER_ENVS, load_experiment

FILES = {
    "Pendulum-v1": "pendulum.toml",
    "InvertedPendulum-v5": "inverted_pendulum.toml",
    "InvertedDoublePendulum-v5": "inverted_double_pendulum.toml",
    "HalfCheetah-v5": "half_cheetah.toml",
}
assert set(FILES) == set(PAPER_ENVS)


def experiments_dir() -> Path:
    """`./experiments` when it has the files, else the one beside the package's source."""
    here = Path("experiments")
    if (here / FILES["Pendulum-v1"]).exists():
        return here
    return Path(__file__).resolve().parents[1] / "experiments"


def experiment_file(env_id: str) -> Path | None:
    name = FILES.get(env_id)
    path = experiments_dir() / name if name else None
    return path if path is not None and path.exists() else None


def settings_for(env_id: str, algo: str) -> dict[str, Any]:
    """The experiment file's settings of `env_id` for `algo` ({"env": env_id} if none)."""
    path = experiment_file(env_id)
    return load_experiment(path, algo) if path else {"env": env_id}


def threshold(env_id: str) -> float | None:
    """The `[compare] threshold` of the env's experiment file, if it has one."""
    path = experiment_file(env_id)
    if path is None:
        return None
    value = tomllib.loads(path.read_text()).get("compare", {}).get("threshold")
    return float(value) if value is not None else None
