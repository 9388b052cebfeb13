"""One training run from resolved settings to a finished row in the store.

Shared by `mddpg train` and the `compare` workers (local processes or Ray tasks):
resolve the config, check the env, create the run, train, and record how it ended
(finished, interrupted, diverged or failed) whatever happens.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from mddpg_cli.config import TrainConfig, build_config, load_experiment
from mddpg_cli.errors import DivergedError
from mddpg_cli.store import Store
from mddpg_cli.trainer import Progress, Trainer, TrainResult


def resolve(settings: dict[str, Any], config_file: Path | None = None) -> TrainConfig:
    """Defaults < experiment file < `settings`, checked and with automatic values filled."""
    values: dict[str, Any] = {}
    if config_file is not None:
        values.update(load_experiment(config_file, algo=settings.get("algo")))
    values.update(settings)
    return build_config(values).resolved()


def execute(
    config: TrainConfig,
    db: str,
    *,
    name: str | None = None,
    group: str | None = None,
    progress: Callable[[Progress], None] | None = None,
    on_start: Callable[[int, Trainer], None] | None = None,
) -> tuple[int, TrainResult]:
    """Train `config` into `db`; returns the run id and the result."""
    trainer = Trainer(config)  # checks the env before anything is written
    try:
        store = Store(db)
        run_id = store.create_run(
            config.to_dict(), device=str(trainer.device), name=name, group=group
        )
        if on_start is not None:
            on_start(run_id, trainer)
        try:
            result = trainer.run(store.sink(run_id), progress)
        except DivergedError as exc:
            store.finish_run(run_id, "diverged", str(exc))
            raise DivergedError(f"run {run_id} diverged: {exc}") from None
        except KeyboardInterrupt:
            store.finish_run(run_id, "interrupted", "interrupted by the user")
            raise
        except BaseException as exc:
            store.finish_run(run_id, "failed", f"{type(exc).__name__}: {exc}")
            raise
        store.finish_run(run_id, "finished")
    finally:
        trainer.close()
    return run_id, result
