"""Training runs from resolved configs to finished rows in the store.

Shared by `mddpg train` (a pack of one) and the grid's workers (one pack each, in local
processes or Ray tasks): from the configs `settings.resolve` made (or the stored ones of
resumed runs), check the env, create (or resume) the runs, train them as one pack, and
record how each ended (finished, interrupted, diverged or failed) whatever happens.

Ctrl-C or SIGTERM asks the pack to stop: each run finishes its current episode, writes
its rows, saves a resumable checkpoint and is `interrupted`. A second Ctrl-C stops at
once (the last periodic checkpoints are then the resume points).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from mddpg_cli.config import TrainConfig, stored_config
from mddpg_cli.errors import DivergedError, MddpgError, still_running
from mddpg_cli.records import MetricsSink, Progress, TrainResult
from mddpg_cli.run import Run
from mddpg_cli.store import Store
from mddpg_cli.tensorboard import Purge, live_sinks, purge_after
from mddpg_cli.trainer import Pack

OnStart = Callable[[int, Run], None]


def execute(
    config: TrainConfig,
    db: str,
    *,
    name: str | None = None,
    group: str | None = None,
    progress: Callable[[Progress], None] | None = None,
    on_start: OnStart | None = None,
    tensorboard: Path | None = None,
) -> tuple[int, TrainResult]:
    """Train `config` into `db` as a new run (a pack of one); returns its id and result.
    With `tensorboard`, its curves are written there too as it trains."""
    ((run_id, result),) = execute_pack(
        [config],
        db,
        names=[name],
        group=group,
        progress=None if progress is None else lambda _k, p: progress(p),
        on_start=on_start,
        tensorboard=tensorboard,
    )
    return run_id, _single(run_id, result)


def execute_pack(
    configs: list[TrainConfig],
    db: str,
    *,
    names: list[str | None],
    group: str | None = None,
    progress: Callable[[int, Progress], None] | None = None,
    on_start: OnStart | None = None,
    tensorboard: Path | None = None,
) -> list[tuple[int, TrainResult]]:
    """Train `configs` as one pack into `db`, each a new run; returns (id, result) per run
    (with `tensorboard`, each run's curves go there too).

    A run that diverges ends as `diverged` in its row and result; the others go on."""
    pack = Pack(configs)  # checks the env before anything is written
    try:
        store = Store(db)
        pack_id = (
            None if len(configs) == 1 else f"{socket.gethostname()}-{os.getpid()}-{time.time_ns()}"
        )
        run_ids = [
            store.create_run(
                c.to_dict(), device=str(pack.device), name=n, group=group, pack=pack_id
            )
            for c, n in zip(pack.configs, names, strict=True)
        ]
        trained = _train(store, run_ids, pack, progress, on_start, tensorboard)
        return list(zip(run_ids, trained, strict=True))
    finally:
        pack.close()


def resume(
    run_id: int,
    db: str,
    *,
    steps: int | None = None,
    progress: Callable[[Progress], None] | None = None,
    on_start: OnStart | None = None,
    on_compile: Callable[[], None] | None = None,
    tensorboard: Path | None = None,
) -> tuple[int, TrainResult]:
    """Continue an interrupted run to its budget from its last checkpoint, same run id;
    with `steps`, continue it (finished or not) to that larger budget. With
    `tensorboard`, its curves there continue from the checkpoint."""
    ((run_id, result),) = resume_pack(
        [run_id],
        db,
        steps=steps,
        progress=None if progress is None else lambda _k, p: progress(p),
        on_start=on_start,
        on_compile=on_compile,
        tensorboard=tensorboard,
    )
    return run_id, _single(run_id, result)


def resume_pack(
    run_ids: list[int],
    db: str,
    *,
    steps: int | None = None,
    progress: Callable[[int, Progress], None] | None = None,
    on_start: OnStart | None = None,
    on_compile: Callable[[], None] | None = None,
    tensorboard: Path | None = None,
) -> list[tuple[int, TrainResult]]:
    """Continue interrupted runs, trained as one pack, each from its last checkpoint
    (with `steps`: to that budget, finished runs too, from their kept final checkpoint).
    With `tensorboard`, each run's curves there continue from its checkpoint: what it
    wrote after it is dropped (see `tensorboard.purge_after`). `on_compile` is called
    once every run is found resumable, before a compiled update compiles."""
    store = Store(db, create=False)  # marks runs whose process is gone as interrupted
    rows = [store.get_run(run_id) for run_id in run_ids]
    configs = []
    for row in rows:
        if row.status == "running":
            raise still_running(row)
        if row.status == "finished" and row.checkpoint_path is None:
            raise MddpgError(
                f"run {row.id} already finished and kept no final checkpoint, so it cannot "
                "train on; train runs you may continue with --keep-checkpoint."
            )
        if steps is not None:
            if steps <= row.env_steps:
                raise MddpgError(
                    f"--steps {steps} is not beyond run {row.id}'s {row.env_steps} env "
                    "steps; give a larger budget."
                )
        elif row.status == "finished":
            raise MddpgError(
                f"run {row.id} already finished; continue it to a larger budget with "
                f"--steps N (above {row.env_steps})."
            )
        if steps is not None and row.status == "finished" and _cut_short(store, row.id):
            raise MddpgError(
                f"run {row.id}'s budget ({row.env_steps} env steps) cut its last episode "
                "short, so training it on would not be as if it had been trained to "
                f"{steps} in one go; train a new run with --steps {steps}, or give a first "
                "budget that ends at an episode's end (every episode of an env without "
                "early ends, e.g. a multiple of 200 on Pendulum-v1)."
            )
        configs.append(stored_config({**row.config, **({} if steps is None else {"steps": steps})}))
    if on_compile is not None and any(c.compile == "on" for c in configs):
        on_compile()
    pack = Pack(configs)
    try:
        purges: list[Purge | None] = []
        for row, run, config in zip(rows, pack.runs, configs, strict=True):
            state = store.load_checkpoint(row)
            if state is not None:
                run.restore(state)
            store.rewind(row.id, state["counters"] if state else None, run.best_snapshot)
            purges.append(purge_after(state["counters"] if state else None, row.agents))
            if config.steps != row.budget:
                store.set_budget(row.id, config.to_dict())
        trained = _train(store, run_ids, pack, progress, on_start, tensorboard, purges)
        return list(zip(run_ids, trained, strict=True))
    finally:
        pack.close()


def _cut_short(store: Store, run_id: int) -> bool:
    """Whether the run's last episode was cut short by its budget (not a real end)."""
    episodes = store.episodes(run_id)
    return bool(episodes) and not episodes[-1].complete


def _single(run_id: int, result: TrainResult) -> TrainResult:
    if result.status == "diverged":
        raise DivergedError(f"run {run_id} diverged: {result.message}")
    return result


def _train(
    store: Store,
    run_ids: list[int],
    pack: Pack,
    progress: Callable[[int, Progress], None] | None,
    on_start: OnStart | None,
    tensorboard: Path | None = None,
    purges: list[Purge | None] | None = None,
) -> list[TrainResult]:
    """Run the pack; every run's row records how it ended, whatever happens. With
    `tensorboard`, each run's sink writes its events there too (`purges`: a resumed
    run's purge steps), closed however the pack ends."""
    if on_start is not None:
        for run_id, run in zip(run_ids, pack.runs, strict=True):
            on_start(run_id, run)
    try:
        with contextlib.ExitStack() as closing, _graceful_stop(pack):
            sinks: list[MetricsSink] = [store.sink(run_id) for run_id in run_ids]
            if tensorboard is not None:
                purged = purges or [None] * len(run_ids)
                sinks = live_sinks(store, run_ids, sinks, tensorboard, purged, closing)
            return pack.run(sinks, progress)
    except KeyboardInterrupt:  # a stop on request has already checkpointed and marked
        store.flush_episodes()
        for run_id, run in zip(run_ids, pack.runs, strict=True):
            if run.training:
                store.finish_run(
                    run_id,
                    "interrupted",
                    f"interrupted at env step {run.env_steps} (resumes from the last checkpoint)",
                )
        raise
    except BaseException as exc:
        with contextlib.suppress(Exception):  # e.g. the disk that failed the run is full
            store.flush_episodes()
        for run_id, run in zip(run_ids, pack.runs, strict=True):
            if run.training:
                store.finish_run(run_id, "failed", f"{type(exc).__name__}: {exc}")
        raise


@contextlib.contextmanager
def _graceful_stop(pack: Pack) -> Iterator[None]:
    """First SIGINT/SIGTERM: stop at the episode's end; a second SIGINT: stop now."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers live in the main thread only
        return

    def first(signum: int, _frame: Any) -> None:
        pack.request_stop()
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
