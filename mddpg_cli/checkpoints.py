"""A training run's checkpoint files: one folder per run beside the database, holding one
torch file that is written atomically and read back without pickle (`weights_only`).
What a run's state is, `Run.capture` and `Run.restore` say."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mddpg_cli.errors import MddpgError

if TYPE_CHECKING:
    from sqlalchemy.engine import Engine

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
