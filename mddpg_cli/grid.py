"""The comparison grid: methods x envs x seeds as one named group, run in parallel.

The grid's cells are grouped into packs: runs of one env with the same network shapes
and update settings, trained in one process as one batched population (see
`trainer.Pack`). Backends: `local` (J worker processes, one pack each at a time, one
torch thread each, all writing to the same database) and `ray` (one Ray task per
pack, on a local Ray instance or a cluster). Workers report through the database
only; the parent polls it for the live view, so both backends look the same from here.

One planner (`plan`) matches a grid's cells to the stored runs of its group by their
settings, for `compare --resume`, `study run` and `study tune` alike: a finished run is
kept, an interrupted one resumed, a missing one started; one `PackWorker` trains a pack
in a worker process for each of them, at most so many at once (`Pool`).
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mddpg_cli.config import FIELDS, Algo, TrainConfig
from mddpg_cli.errors import MddpgError, still_running
from mddpg_cli.settings import resolve
from mddpg_cli.store import RunFilter, Store

POLL_S = 1.0


@dataclass(frozen=True)
class Job:
    """One cell of a grid: the run's config, resolved where the grid was built (a job
    that resumes a stored run trains that run's stored config)."""

    config: TrainConfig
    resume_id: int | None = None  # an interrupted run of the group to continue instead
    pack: str | None = None  # the stored pack id of an interrupted run (resumed together)
    method: str | None = None  # a study's name of the method (e.g. multi-n5); else the algo

    @property
    def env(self) -> str:
        return self.config.env

    @property
    def algo(self) -> str:
        return self.config.algo

    @property
    def seed(self) -> int:
        return self.config.seed

    @property
    def label(self) -> str:
        return f"{self.env} {self.method or self.algo} seed {self.seed}"


def cell(
    env: str,
    algo: str,
    seed: int,
    *layers: dict[str, Any],
    steps: int | None = None,
    given: dict[str, Any] | None = None,
    method: str | None = None,
) -> Job:
    """One cell of a grid, `compare`'s and a study's alike: its run's settings resolved
    (`settings.resolve`): one torch thread < `layers` (lowest first) < the env, method,
    seed and budget (None: the env file's) < `given` (the command line's --set)."""
    own: dict[str, Any] = {"algo": algo, "env": env, "seed": seed}
    if steps is not None:
        own["steps"] = steps
    return Job(resolve(given or {}, {"threads": 1}, *layers, own).config, method=method)


PackJobs = list[Job]  # the cells one worker trains together as one pack


def pack_label(jobs: PackJobs) -> str:
    return jobs[0].label if len(jobs) == 1 else f"{jobs[0].env} pack of {len(jobs)} runs"


PACK_UP_TO_HIDDEN = 128  # auto packs networks up to this wide without measuring (64 wins)
PROBE_RUNS = 6  # at most this many runs in the pack that decides whether wider nets pack


def into_packs(
    jobs: list[Job],
    size: int | None,
    workers: int,
    notes: list[str] | None = None,
    say: Callable[[str], None] | None = None,
    measure: bool = True,
) -> list[PackJobs]:
    """Group cells into packs of at most `size` runs (1: every run alone; None, auto: one
    pack per worker and pack key, as even as can be, where a pack trains faster than
    one process per run on this machine).

    Only runs that share every pack key (env, network shapes, update settings, device,
    threads) go together; interrupted runs are resumed with the runs of their own pack.
    Networks up to PACK_UP_TO_HIDDEN wide always pack (every machine measured so far ran
    64-wide packs 1.3-1.6x the grid one process per run). For wider ones auto measures
    once per machine and shape (the rates are kept) whether a pack of as many runs
    beats one run alone per agent step (`say` hears when it measures), and says in
    `notes` what it chose and why. Without `measure` (a dry run answers in seconds) a
    shape never measured here is planned packed, and the note says a run measures it.
    """
    from mddpg_cli import cost
    from mddpg_cli.trainer import pack_key

    groups: dict[Any, list[Job]] = {}
    first: dict[Any, Any] = {}
    for job in jobs:
        key = ("resume", job.pack or job.resume_id) if job.resume_id is not None else None
        key = key or pack_key(job.config)
        groups.setdefault(key, []).append(job)
        first.setdefault(key, job.config)
    packs: list[PackJobs] = []
    for key, members in groups.items():
        config, count = first[key], min(workers, len(members))
        together = True
        if size is None and key[0] != "resume" and config.hidden > PACK_UP_TO_HIDDEN:
            runs = min(-(-len(members) // count), PROBE_RUNS)
            known = cost.packing_known(config, runs) if runs > 1 and not measure else 0.0
            if known is None:  # a dry run: planned packed, measured by the run itself
                if notes is not None:
                    notes.append(
                        f"{config.env}, networks {config.hidden} wide: planned packed; "
                        "whether they pack is not measured on this machine yet (the run "
                        "measures it first, once: two short packs)"
                    )
                packs += [members[k::count] for k in range(count)]
                continue
            speedup = cost.packing_pays(config, runs, say=say) if runs > 1 else 0.0
            together = speedup > 1.0
            if notes is not None and runs > 1:
                notes.append(
                    f"{config.env}, networks {config.hidden} wide: "
                    + ("packed" if together else "one process per run")
                    + f" (a pack of {runs} runs trained {speedup:.2f}x as fast per agent "
                    "step as one run alone, measured on this machine)"
                )
        if size is None and not together:
            packs += [[job] for job in members]
        elif size is None:
            packs += [members[k::count] for k in range(count)]
        else:
            packs += [members[k : k + size] for k in range(0, len(members), size)]
    return packs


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
    first_seed: int = 0,
) -> list[Job]:
    """`compare`'s cells, every env x algo x seed: the overrides over the env file, and
    `per_algo` ({algo: {key: value}}) over them for one method's runs."""
    valid = {a.value for a in Algo}
    for algo in algos:
        if algo not in valid:
            raise MddpgError(
                f"unknown algo {algo!r} in --algos; use all or a list of "
                f"{', '.join(sorted(valid))}."
            )
    common = dict(overrides or {})
    per_algo = common.pop("per_algo", {})
    return [
        cell(env, algo, seed, common, per_algo.get(algo, {}), steps=steps)
        for env in envs
        for algo in algos
        for seed in range(first_seed, first_seed + seeds)
    ]


def run_pack(jobs: PackJobs, db: str, group: str, tensorboard: Path | None) -> list[str]:
    """One pack of grid cells, in a worker: SIGTERM is an interruption like Ctrl-C.
    Returns one line per run that diverged (the others went on). `tensorboard`: the
    directory the runs' curves are written to as well, if any."""
    signal.signal(signal.SIGTERM, raise_interrupt)
    from mddpg_cli.runner import execute_pack, resume_pack

    if jobs[0].resume_id is not None:
        resumed = [job.resume_id for job in jobs if job.resume_id is not None]
        results = resume_pack(resumed, db, tensorboard=tensorboard)
    else:
        configs = [job.config for job in jobs]
        names: list[str | None] = [job.label for job in jobs]
        results = execute_pack(configs, db, names=names, group=group, tensorboard=tensorboard)
    return [
        f"{job.label}: run {run_id} diverged: {result.message}"
        for job, (run_id, result) in zip(jobs, results, strict=True)
        if result.status == "diverged"
    ]


# ---------------------------------------------------------- the planner: stored runs
# Settings that never change what a run learns or how it is measured: a stored run
# matches a cell whatever these are (the compiled and the eager update compute the same
# step, to float rounding).
NOT_COMPARED = frozenset({"device", "threads", "compile", "checkpoint_every", "keep_checkpoint"})


def matches(stored: dict[str, Any], wanted: dict[str, Any]) -> bool:
    """Whether a stored run's config is the cell's: every setting that changes what a run
    learns or how it is measured is equal (settings newer than the run at their default)."""
    return not differences(stored, wanted)


def differences(stored: dict[str, Any], wanted: dict[str, Any]) -> list[tuple[str, Any, Any]]:
    """The settings where a stored run's config is not the cell's: (name, the run's
    value, the cell's), a setting newer than the run at its default."""
    found = []
    for name, value in wanted.items():
        if name in NOT_COMPARED:
            continue
        had = stored.get(name, FIELDS[name].default)
        if had != value:
            found.append((name, had, value))
    return found


def left_out(run: Any, jobs: list[Any]) -> str:
    """A stored run that matches no cell, in one line: its id, the method of the nearest
    cell (the fewest settings apart, its own algo and seed first), and how it differs."""
    if not jobs:
        return f"run {run.id} ({run.algo} seed {run.seed}): no cell of its env"
    apart = [(differences(run.config, job.config.to_dict()), job) for job in jobs]
    diff, near = min(apart, key=lambda d: (len(d[0]), d[1].algo != run.algo, d[1].seed != run.seed))
    said = ", ".join(f"{name} {had} (the cell's {value})" for name, had, value in diff[:4])
    more = f" and {len(diff) - 4} more" if len(diff) > 4 else ""
    return (
        f"run {run.id} ({run.algo} seed {run.seed}, nearest {near.method or near.algo} "
        f"seed {near.seed}): {said}{more}"
    )


@dataclass
class Plan:
    todo: list[Any]  # Jobs to train: new ones, and interrupted runs to resume
    kept: list[tuple[Any, Any]]  # (job, its finished, failed, diverged or pruned run)
    stray: list[Any]  # stored runs of the group that match no cell (other settings)


def plan(store: Any, group: str | None, jobs: list[Any]) -> Plan:
    """Match every cell to the group's stored run with its settings (any group's, with
    `group` None): a finished one is kept, an interrupted one resumed, a missing one
    started; a running one is refused."""
    runs = store.runs(RunFilter(group=group)) if store is not None else []
    used: set[int] = set()
    todo: list[Any] = []
    kept: list[tuple[Any, Any]] = []
    for job in jobs:
        wanted = job.config.to_dict()
        found = [r for r in runs if r.id not in used and matches(r.config, wanted)]
        run = min(found, key=lambda r: r.id, default=None)
        if run is None:
            todo.append(job)
            continue
        used.add(run.id)
        if run.status == "running":
            raise still_running(run)
        if run.status == "interrupted":
            todo.append(dataclasses.replace(job, resume_id=run.id, pack=run.pack))
        else:
            kept.append((job, run))
    return Plan(todo, kept, [r for r in runs if r.id not in used])


def raise_interrupt(_signum: int, _frame: Any) -> None:
    raise KeyboardInterrupt


def group_runs(store: Store, group: str) -> list[Any]:
    return store.runs(RunFilter(group=group))


def mark_unfinished_interrupted(store: Store, group: str) -> int:
    """After a stopped grid: runs whose workers are gone become `interrupted`; returns how
    many runs of the group are interrupted."""
    store.mark_gone_runs()
    return sum(run.status == "interrupted" for run in group_runs(store, group))


def run_in_child(jobs: PackJobs, db: str, group: str, tensorboard: Path | None = None) -> None:
    try:
        diverged = run_pack(jobs, db, group, tensorboard)
    except KeyboardInterrupt:
        raise SystemExit(130) from None
    except MddpgError as exc:
        print(f"error: {pack_label(jobs)}: {exc}", file=sys.stderr)
        raise SystemExit(1) from None
    for line in diverged:
        print(f"error: {line}", file=sys.stderr)
    if diverged:
        raise SystemExit(1)


WORKER_IMPORTS = ["mddpg_cli.grid", "mddpg_cli.runner"]
COMPILER_IMPORTS = ["torch._dynamo", "torch._inductor.compile_fx"]  # 3.5 s, compiled packs
_preload = list(WORKER_IMPORTS)  # what the worker server imports once it starts


def worker_context() -> Any:
    """Where workers come from: forked from a server process that has imported the
    trainer once (forkserver, where the platform has it), and torch's compiler too where
    `warm_workers` asked for it, so a worker trains within milliseconds instead of
    importing for 2 s (5 s with the compiler); elsewhere a fresh interpreter each
    (spawn). Either way a worker starts from a process that never trained, so no thread
    pool is forked. The server keeps the environment it started with."""
    if "forkserver" in mp.get_all_start_methods():
        context = mp.get_context("forkserver")
        context.set_forkserver_preload(_preload)
        return context
    return mp.get_context("spawn")


class PackWorker:
    """One pack training in a worker process of its own (`worker_context`): the one way
    `compare`, `study run` and `study tune` train a pack on this machine."""

    def __init__(
        self, jobs: PackJobs, db: str, group: str, tensorboard: Path | None = None
    ) -> None:
        self.jobs = jobs
        self.process = worker_context().Process(
            target=run_in_child, args=(jobs, db, group, tensorboard), name=pack_label(jobs)
        )
        self.process.start()

    @property
    def alive(self) -> bool:
        return self.process.is_alive()

    def stop(self) -> None:
        """SIGTERM: each of its runs ends its episode, saves a checkpoint and is marked
        interrupted (`wait` for it)."""
        if self.process.is_alive():
            self.process.terminate()

    def wait(self) -> int:
        """Until the worker has ended; its exit code."""
        self.process.join()
        assert self.process.exitcode is not None
        return self.process.exitcode


class Pool:
    """At most `size` packs training at once, each in a `PackWorker`: the one pool of
    `compare`, `study run` and `study tune`."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.workers: list[PackWorker] = []

    @property
    def full(self) -> bool:
        return len(self.workers) >= self.size

    def start(
        self, jobs: PackJobs, db: str, group: str, tensorboard: Path | None = None
    ) -> PackWorker:
        worker = PackWorker(jobs, db, group, tensorboard)
        self.workers.append(worker)
        return worker

    def ended(self) -> list[tuple[PackWorker, int]]:
        """The workers that have ended since the last call, each with its exit code."""
        done = [w for w in self.workers if not w.alive]
        self.workers = [w for w in self.workers if w not in done]
        return [(w, w.wait()) for w in done]

    def stop(self) -> None:
        """Stop every worker, then wait for each: their runs save checkpoints side by
        side, and are marked interrupted."""
        for worker in self.workers:
            worker.stop()
        for worker in self.workers:
            worker.wait()
        self.workers = []


def compiles_any(jobs: list[Job]) -> bool:
    """Whether any of the jobs compiles its update (then the compiler's imports are
    preloaded for the workers)."""
    return any(job.config.compile == "on" for job in jobs)


def warm_workers(compiler: bool) -> None:
    """Start the server workers fork from now, so its imports overlap the planning (with
    torch's compiler where the workers will compile their updates)."""
    if compiler and COMPILER_IMPORTS[0] not in _preload:
        _preload.extend(COMPILER_IMPORTS)
    if worker_context().get_start_method() == "forkserver":
        from multiprocessing import forkserver

        forkserver.ensure_running()


def run_local(
    packs: list[PackJobs],
    db: str,
    group: str,
    workers: int,
    poll: Callable[[], None],
    tensorboard: Path | None = None,
) -> list[str]:
    """Run the packs, at most `workers` at once, each in a fresh process of its own
    (`tensorboard`: where each run's curves go too).

    Returns one line per pack that failed. On Ctrl-C no new pack starts; the running
    ones finish their episodes, save checkpoints and are marked interrupted.
    """
    previous = signal.signal(signal.SIGTERM, raise_interrupt)  # `kill` stops the grid too
    waiting = list(packs)
    pool = Pool(workers)
    errors: list[str] = []
    polled = 0.0  # the progress table reads the database: once per POLL_S is enough
    try:
        while waiting or pool.workers:
            while waiting and not pool.full:
                pool.start(waiting.pop(0), db, group, tensorboard)
            time.sleep(POLL_S / 4)
            for worker, code in pool.ended():
                if code != 0:
                    errors.append(f"{pack_label(worker.jobs)}: the worker exited with code {code}")
            if time.monotonic() - polled >= POLL_S:
                poll()
                polled = time.monotonic()
    except KeyboardInterrupt:
        pool.stop()
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
    return errors


def run_ray(
    packs: list[PackJobs],
    db: str,
    group: str,
    workers: int,
    address: str | None,
    poll: Callable[[], None],
    tensorboard: Path | None = None,
) -> list[str]:
    """One Ray task per pack (one CPU each) on a local instance or at `address`
    (`tensorboard`: where each run's curves go too, a path every worker can write)."""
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
    errors: list[str] = []
    task = ray.remote(num_cpus=1, max_retries=0)(run_pack)
    pending = [task.remote(jobs, db, group, tensorboard) for jobs in packs]
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1, timeout=POLL_S)
            for ref in done:
                try:
                    errors += ray.get(ref)  # the runs that diverged
                except Exception as exc:  # a failed pack: recorded in the store, reported here
                    errors.append(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
            poll()
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref)  # a KeyboardInterrupt in the task: it records the interruption
        ray.wait(pending, num_returns=len(pending), timeout=120)
        raise
    finally:
        ray.shutdown()
    return errors
