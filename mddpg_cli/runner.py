"""One training run from resolved settings to a finished row in the store.

Shared by `mddpg train` and the `compare` workers (local processes or Ray tasks):
resolve the config, check the env, create (or resume) the run, train, and record how
it ended (finished, interrupted, diverged or failed) whatever happens.

Ctrl-C or SIGTERM asks the trainer to stop at the end of the current episode: its
rows are written, a resumable checkpoint is saved, and the run is `interrupted`. A
second Ctrl-C stops at once (the last periodic checkpoint is then the resume point).
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from mddpg_cli.config import TrainConfig, build_config, load_experiment
from mddpg_cli.errors import DivergedError, MddpgError
from mddpg_cli.store import Store
from mddpg_cli.trainer import Progress, StopRequested, Trainer, TrainResult

OnStart = Callable[[int, Trainer], None]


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
    on_start: OnStart | None = None,
) -> tuple[int, TrainResult]:
    """Train `config` into `db` as a new run; returns the run id and the result."""
    trainer = Trainer(config)  # checks the env before anything is written
    try:
        store = Store(db)
        run_id = store.create_run(
            config.to_dict(), device=str(trainer.device), name=name, group=group
        )
        return run_id, _train(store, run_id, trainer, progress, on_start)
    finally:
        trainer.close()


def resume(
    run_id: int,
    db: str,
    *,
    progress: Callable[[Progress], None] | None = None,
    on_start: OnStart | None = None,
) -> tuple[int, TrainResult]:
    """Continue an interrupted run to its budget from its last checkpoint, same run id."""
    store = Store(db)  # marks runs whose process is gone as interrupted
    run = store.get_run(run_id)
    if run.status == "finished":
        raise MddpgError(f"run {run_id} already finished; nothing to resume.")
    if run.status == "running":
        raise MddpgError(
            f"run {run_id} is still running (pid {run.pid} on {run.host}); stop it first, or wait."
        )
    config = build_config(run.config).resolved()
    trainer = Trainer(config)
    try:
        state = store.load_checkpoint(run)
        if state is not None:
            trainer.load_state_dict(state)
        store.rewind(run_id, state["counters"] if state else None, trainer.best_snapshot)
        return run_id, _train(store, run_id, trainer, progress, on_start)
    finally:
        trainer.close()


def _train(
    store: Store,
    run_id: int,
    trainer: Trainer,
    progress: Callable[[Progress], None] | None,
    on_start: OnStart | None,
) -> TrainResult:
    if on_start is not None:
        on_start(run_id, trainer)
    try:
        with _graceful_stop(trainer):
            result = trainer.run(store.sink(run_id), progress)
    except DivergedError as exc:
        store.finish_run(run_id, "diverged", str(exc))
        raise DivergedError(f"run {run_id} diverged: {exc}") from None
    except KeyboardInterrupt as exc:
        saved = isinstance(exc, StopRequested)
        store.finish_run(
            run_id,
            "interrupted",
            f"interrupted at env step {trainer.env_steps}"
            + ("" if saved else " (resumes from the last checkpoint)"),
        )
        raise
    except BaseException as exc:
        store.finish_run(run_id, "failed", f"{type(exc).__name__}: {exc}")
        raise
    store.finish_run(run_id, "finished")
    store.remove_checkpoint(run_id)
    return result


@contextlib.contextmanager
def _graceful_stop(trainer: Trainer) -> Iterator[None]:
    """First SIGINT/SIGTERM: stop at the episode's end; a second SIGINT: stop now."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers live in the main thread only
        return

    def first(signum: int, _frame: Any) -> None:
        trainer.request_stop()
        if signal.getsignal(signal.SIGINT) is first:
            signal.signal(signal.SIGINT, signal.default_int_handler)

    # An ignored SIGINT (a background job of a script) stays ignored.
    take_int = signal.getsignal(signal.SIGINT) is not signal.SIG_IGN
    old_int = signal.signal(signal.SIGINT, first) if take_int else signal.SIG_IGN
    old_term = signal.signal(signal.SIGTERM, first)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
