"""The comparison grid: methods x envs x seeds as one named group, run in parallel.

Backends: `local` (J worker processes, one torch thread each, all writing to the
same database) and `ray` (the same jobs as Ray tasks, on a local Ray instance or a
cluster). Workers report through the database only; the parent polls it for the
live view, so both backends look the same from here.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any

from mddpg_cli.config import Algo
from mddpg_cli.errors import MddpgError
from mddpg_cli.experiments import settings_for
from mddpg_cli.store import RunFilter, Store

POLL_S = 1.0


@dataclass(frozen=True)
class Job:
    env: str
    algo: str
    seed: int
    settings: dict[str, Any]

    @property
    def label(self) -> str:
        return f"{self.env} {self.algo} seed {self.seed}"


def parse_list(text: str, every: tuple[str, ...], what: str) -> list[str]:
    """`all` or a comma-separated list, each item checked against `every` when given."""
    if text.strip() == "all":
        return list(every)
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise MddpgError(f"--{what} is empty; give all or a comma-separated list.")
    return items


def build_grid(
    envs: list[str],
    algos: list[str],
    seeds: int,
    steps: int | None,
    overrides: dict[str, Any] | None = None,
) -> list[Job]:
    """Every env x algo x seed, each with its env's experiment-file settings."""
    valid = {a.value for a in Algo}
    for algo in algos:
        if algo not in valid:
            raise MddpgError(
                f"unknown algo {algo!r} in --algos; use all or a list of "
                f"{', '.join(sorted(valid))}."
            )
    jobs = []
    for env in envs:
        for algo in algos:
            for seed in range(seeds):
                settings = {
                    **settings_for(env, algo),
                    **(overrides or {}),
                    "algo": algo,
                    "env": env,
                    "seed": seed,
                    "threads": 1,
                }
                if steps is not None:
                    settings["steps"] = steps
                jobs.append(Job(env, algo, seed, settings))
    return jobs


def run_job(job: Job, db: str, group: str) -> int:
    """One grid cell, in a worker: SIGTERM is an interruption like Ctrl-C."""
    signal.signal(signal.SIGTERM, _raise_interrupt)
    from mddpg_cli.runner import execute, resolve

    run_id, _ = execute(resolve(job.settings), db, group=group, name=job.label)
    return run_id


def _raise_interrupt(_signum: int, _frame: Any) -> None:
    raise KeyboardInterrupt


def group_runs(store: Store, group: str) -> list[Any]:
    return store.runs(RunFilter(group=group))


def mark_unfinished_interrupted(store: Store, group: str) -> int:
    """After a stopped grid: runs still marked running whose workers are gone."""
    count = 0
    for run in group_runs(store, group):
        if run.status == "running" and not _alive(run.pid):
            store.finish_run(run.id, "interrupted", "the compare grid was stopped")
            count += 1
    return count


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return pid != os.getpid()


def run_local(
    jobs: list[Job], db: str, group: str, workers: int, poll: Callable[[], None]
) -> list[BaseException]:
    """Run the jobs in `workers` processes; returns the errors of jobs that failed."""
    errors: list[BaseException] = []
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
    futures: set[Future[int]] = {pool.submit(run_job, job, db, group) for job in jobs}
    try:
        while futures:
            done, futures = wait(futures, timeout=POLL_S, return_when=FIRST_COMPLETED)
            errors.extend(e for f in done if (e := f.exception()) is not None)
            poll()
    except KeyboardInterrupt:
        for f in futures:
            f.cancel()
        for process in list(getattr(pool, "_processes", {}).values()):
            if process.is_alive():
                process.terminate()  # SIGTERM: the worker marks its run interrupted
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    return errors


def run_ray(
    jobs: list[Job],
    db: str,
    group: str,
    workers: int,
    address: str | None,
    poll: Callable[[], None],
) -> list[BaseException]:
    """The same jobs as Ray tasks (one CPU each) on a local instance or at `address`."""
    try:
        import ray
    except ImportError:
        raise MddpgError(
            "--backend ray needs Ray: pip install 'mddpg[ray]' (or pip install ray)."
        ) from None
    if address is None:
        ray.init(
            num_cpus=workers, include_dashboard=False, log_to_driver=False, configure_logging=False
        )
    else:
        ray.init(address=address, log_to_driver=False, configure_logging=False)
    errors: list[BaseException] = []
    task = ray.remote(num_cpus=1, max_retries=0)(run_job)
    pending = [task.remote(job, db, group) for job in jobs]
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1, timeout=POLL_S)
            for ref in done:
                try:
                    ray.get(ref)
                except Exception as exc:  # a failed run: recorded in the store, reported here
                    errors.append(exc)
            poll()
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref)
        time.sleep(2.0)  # let cancelled tasks record their interruption
        raise
    finally:
        ray.shutdown()
    return errors
