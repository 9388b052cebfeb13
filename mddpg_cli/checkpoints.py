"""A training run's checkpoints: what a run's state is (`capture`, `restore`) and its
files on disk, one folder per run beside the database, holding one torch file that is
written atomically and read back without pickle (`weights_only`)."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mddpg_cli.errors import MddpgError
from mddpg_cli.records import PolicySnapshot

if TYPE_CHECKING:
    from sqlalchemy.engine import Engine

    from mddpg_cli.run import Run

CHECKPOINT_FILE = "checkpoint.pt"
TEMP_FILE = "checkpoint.pt.tmp"  # written first, then renamed over CHECKPOINT_FILE


def run_dir(engine: Engine, run_id: int) -> Path:
    """`<db file>.checkpoints/run-N` beside an SQLite file; `./mddpg-checkpoints/...` else."""
    if engine.dialect.name == "sqlite" and engine.url.database:
        db_file = Path(engine.url.database)
        return db_file.with_name(db_file.name + ".checkpoints") / f"run-{run_id}"
    name = engine.url.database or "db"
    return Path("mddpg-checkpoints").resolve() / f"{name}-run-{run_id}"


def write(folder: Path, state: dict[str, Any]) -> Path:
    """Write `state` into `folder` atomically (temp file, fsync, then rename); its path."""
    import torch

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / CHECKPOINT_FILE
    temp = folder / TEMP_FILE
    torch.save(state, temp)
    with open(temp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(temp, path)
    return path


def read(run_id: int, path: Path) -> dict[str, Any]:
    """The state saved at `path` for run `run_id`; refused if missing or unreadable."""
    import torch

    if not path.exists():
        raise MddpgError(
            f"run {run_id}'s checkpoint {path} is missing; it cannot be resumed (start a new run)."
        )
    try:
        state: dict[str, Any] = torch.load(path, weights_only=True)
    except Exception as exc:
        raise MddpgError(
            f"run {run_id}'s checkpoint {path} cannot be read ({exc}); start a new run."
        ) from None
    return state


def remove(folder: Path) -> None:
    """Delete a run's checkpoint (and a half-written one), then its folder and the
    database's checkpoint folder if they are now empty (another run's folder keeps it)."""
    for name in (CHECKPOINT_FILE, TEMP_FILE):
        (folder / name).unlink(missing_ok=True)
    for empty in (folder, folder.parent):
        with contextlib.suppress(OSError):
            empty.rmdir()


# ---------------------------------------------------------------- a run's state
CHECKPOINT_FORMAT = "mddpg-checkpoint-v2"
# The counters a run's future depends on, restored as they were.
COUNTERS = (
    "sigma",
    "env_steps",
    "agent_steps",
    "episodes",
    "evals",
    "next_eval",
    "next_adapt",
    "next_checkpoint",
    "best_eval",
    "eval_history",
    "last_return",
    "last_distance",
    "envs_seeded",
)


def capture(run: Run) -> dict[str, Any]:
    """Everything `run`'s future depends on, at an episode boundary (CPU tensors).

    Its agents' networks and Adam states (one-member rows, so the run can resume at any
    place of any pack), its replay ring, OU state, sigma, every random generator (torch,
    numpy, OU, each training env's) and the counters. The eval envs need none: every
    evaluation resets them with fixed seeds.
    """
    import torch

    pop = run.pack.population
    best = run.best_snapshot
    return {
        "format": CHECKPOINT_FORMAT,
        "agents": [
            {k: v.detach().cpu().clone() for k, v in pop.agent(e).items()} for e in run.members
        ],
        "buffer": run.pack.buffers.state_dict(run.ring),
        "ou": torch.from_numpy(run.ou.state.copy()),
        "ou_generator": run.ou.rng.bit_generator.state,
        "torch_generator": run.generator.get_state(),
        "numpy_generator": run.np_random.bit_generator.state,
        "envs": [env.unwrapped.np_random.bit_generator.state for env in run.envs],
        "counters": {name: getattr(run, name) for name in COUNTERS},
        "wall_s": run.wall(),
        "best_snapshot": None
        if best is None
        else {
            "env_steps": best.env_steps,
            "eval_return": best.eval_return,
            "params": torch.from_numpy(best.params.copy()),
        },
    }


def restore(run: Run, state: dict[str, Any]) -> None:
    """Put `run` back where `capture` found it (a fresh run of a fresh pack)."""
    if state.get("format") != CHECKPOINT_FORMAT:
        raise MddpgError(
            "the checkpoint was written by another mddpg version; it cannot "
            "be resumed (train a new run)."
        )
    pop = run.pack.population
    for e, tensors in zip(run.members, state["agents"], strict=True):
        pop.set_agent(e, {k: v.to(pop.actor.device) for k, v in tensors.items()})
    run.pack.buffers.load_state_dict(run.ring, state["buffer"])
    run.ou.state[:] = state["ou"].numpy()
    run.ou.rng.bit_generator.state = state["ou_generator"]
    run.generator.set_state(state["torch_generator"])
    run.np_random.bit_generator.state = state["numpy_generator"]
    for env, env_state in zip(run.envs, state["envs"], strict=True):
        env.unwrapped.np_random.bit_generator.state = env_state
    for name, value in state["counters"].items():
        setattr(run, name, value)
    c = run.config  # a run continued to a larger budget keeps its schedule
    if not c.eval_every:
        run.next_eval = c.steps + 1
    if not c.checkpoint_every:
        run.next_checkpoint = c.steps + 1
    run.wall_before = state["wall_s"]
    best = state["best_snapshot"]
    run.best_snapshot = (
        None
        if best is None
        else PolicySnapshot(
            "best", best["env_steps"], best["eval_return"], best["params"].numpy(), run.info_layout
        )
    )
