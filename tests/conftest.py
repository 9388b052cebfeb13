"""Shared helpers: small real configs and a sink that keeps records in memory."""

from __future__ import annotations

import contextlib
import os
import sqlite3
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import torch

from mddpg_cli.config import TrainConfig, build_config
from mddpg_cli.records import EpisodeRecord, EvalRecord, PolicySnapshot
from mddpg_cli.trainer import Pack, StopRequested

torch.set_num_threads(1)
os.environ.setdefault("MUJOCO_GL", "egl")
# Measured rates are kept in a folder of the test session's (each test gets its own).
os.environ["MDDPG_CACHE_DIR"] = tempfile.mkdtemp(prefix="mddpg-cache-")
# A compiled update that ran out of recompiles would quietly run eager: fail instead.
torch._dynamo.config.fail_on_recompile_limit_hit = True


@contextlib.contextmanager
def connected(path: Path | str) -> Iterator[sqlite3.Connection]:
    """An SQLite connection of the block: what it did is committed at the end (as
    sqlite3's own `with` does) and it is closed (which sqlite3's own `with` leaves to
    the garbage collector)."""
    with contextlib.closing(sqlite3.connect(path)) as con, con:
        yield con


# Small networks and budgets: real envs, real updates, seconds per run.
TINY: dict[str, Any] = {
    "hidden": 32,
    "batch_size": 32,
    "learning_starts": 64,
    "eval_every": 0,
    "eval_episodes": 1,
    "threads": 1,
}


# The same small settings as `mddpg train` options.
TINY_CLI = [
    "--hidden",
    "32",
    "--batch-size",
    "32",
    "--learning-starts",
    "64",
    "--eval-episodes",
    "1",
    "--threads",
    "1",
]


@pytest.fixture(autouse=True)
def fresh_rates(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Every test starts with no kept rates (an estimate measures them afresh), in a
    folder of its own, never the user's cache."""
    folder = tmp_path_factory.mktemp("cache")
    monkeypatch.setenv("MDDPG_CACHE_DIR", str(folder))
    return folder


def tiny_config(**overrides: Any) -> TrainConfig:
    return build_config({**TINY, **overrides})


def solo(**overrides: Any) -> Pack:
    """A pack of one tiny run (what `mddpg train` trains)."""
    return Pack([tiny_config(**overrides)])


@dataclass
class ListSink:
    episodes: list[EpisodeRecord] = field(default_factory=list)
    evaluations: list[EvalRecord] = field(default_factory=list)
    policies: list[PolicySnapshot] = field(default_factory=list)

    def episode(self, record: EpisodeRecord) -> None:
        self.episodes.append(record)

    def evaluation(self, record: EvalRecord) -> None:
        self.evaluations.append(record)

    checkpoints: list[dict[str, Any]] = field(default_factory=list)

    def policy(self, snapshot: PolicySnapshot) -> None:
        self.policies.append(snapshot)

    def checkpoint(self, state: dict[str, Any]) -> None:
        self.checkpoints.append(state)

    ends: list[tuple[str, str | None]] = field(default_factory=list)

    def end(self, status: str, message: str | None) -> None:
        self.ends.append((status, message))


@pytest.fixture
def sink() -> ListSink:
    return ListSink()


def stopped_at(configs: list[TrainConfig], env_steps: int) -> list[ListSink]:
    """Train `configs` as one pack and stop it once a run reports `env_steps` (each run
    then ends its episode and saves a checkpoint); returns the runs' sinks."""
    pack = Pack(configs)
    sinks = [ListSink() for _ in configs]

    def stop_soon(_run: int, p: Any) -> None:
        if p.env_steps >= env_steps:
            pack.request_stop()

    with pytest.raises(StopRequested):
        pack.run(sinks, progress=stop_soon)
    return sinks


def resumed(configs: list[TrainConfig], states: list[dict[str, Any]]) -> list[ListSink]:
    """A new pack of `configs`, each run restored from its checkpoint `states`, trained
    to its budget; returns the runs' sinks."""
    pack = Pack(configs)
    for run, state in zip(pack.runs, states, strict=True):
        run.restore(state)
    sinks = [ListSink() for _ in configs]
    pack.run(sinks)
    return sinks


GRID_ARGS = [
    "--envs",
    "Pendulum-v1,InvertedPendulum-v5",
    "--seeds",
    "2",
    "--steps",
    "600",
    "--jobs",
    "2",
    "--set",
    "hidden=32",
    "--set",
    "batch_size=32",
    "--set",
    "learning_starts=100",
    "--set",
    "eval_every=100",  # often enough that every run evaluates before multi's agents end
    "--set",
    "eval_episodes=1",
]


@pytest.fixture(scope="session")
def grid_db(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, Any]:
    """A real tiny compare grid (2 envs x 3 methods x 2 seeds) run once for the session,
    its log (stderr is no terminal) with a progress line at every poll."""
    from typer.testing import CliRunner

    from mddpg_cli.cli import app
    from mddpg_cli.commands import grid_run

    folder = tmp_path_factory.mktemp("grid")
    db = folder / "runs.db"
    every, grid_run.PROGRESS_EVERY_S = grid_run.PROGRESS_EVERY_S, 0.0
    result = CliRunner().invoke(
        app,
        [
            "compare",
            *GRID_ARGS,
            "--group",
            "tiny",
            "--db",
            str(db),
            "--out",
            str(folder / "tiny.png"),
        ],
    )
    grid_run.PROGRESS_EVERY_S = every
    assert result.exit_code == 0, result.output
    return db, "tiny", result


@pytest.fixture(scope="session")
def postgres_url() -> Any:
    """A real PostgreSQL server for the whole session (Debian's postgresql package)."""
    from tests.postgres import postgres_server

    with postgres_server() as url:
        yield url


_databases = iter(range(10**6))


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """An empty run database: a SQLite file, then a fresh PostgreSQL database."""
    if request.param == "sqlite":
        return str(tmp_path / "runs.db")
    from tests.postgres import new_database

    return new_database(request.getfixturevalue("postgres_url"), f"t{next(_databases)}")


@pytest.fixture(params=[1, 2], ids=["1 thread", "2 threads"])
def threads(request: pytest.FixtureRequest) -> Iterator[int]:
    """Both GEMM strategies: with 2 threads, 3 members of 64+ wide layers go one GEMM each."""
    before = torch.get_num_threads()
    torch.set_num_threads(request.param)
    yield request.param
    torch.set_num_threads(before)
