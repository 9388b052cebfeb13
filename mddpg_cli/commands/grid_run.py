"""Running a grid from the command line, shared by `compare` and `study run`: the --set,
--pack and --backend options, the --dry-run plan, and the packs trained
under a live progress table (`train` reads its --set here too).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.live import Live
from rich.table import Table

from mddpg_cli.commands.options import stdout_console
from mddpg_cli.config import Algo, TrainConfig
from mddpg_cli.cost import Estimate, duration, progress_text
from mddpg_cli.errors import MddpgError
from mddpg_cli.store import Store
from mddpg_cli.tables import Column, fitted_table


class Backend(StrEnum):
    local = "local"
    ray = "ray"


def machine_load() -> tuple[int, float]:
    """This machine's cores and its 1-minute load average (0 where there is none)."""
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):  # no load average on this platform
        load = 0.0
    return cores(), load


def free_cores(cores: int, load: float) -> int:
    """The cores that other work (`load`: the 1-minute load average) leaves free, at least 1."""
    return max(1, cores - round(load))


def threads_that_fit(threads: int, processes: int, cores: int, load: float) -> int:
    """Torch threads per process (`threads`, 0: every core) for `processes` processes
    at once, no more than the free cores share out (at least one). Threads that
    outnumber the free cores collapse: one HalfCheetah run on 2 threads trained at 125
    env steps/s on a quiet machine and at 15 beside two other trainings."""
    return min(threads or cores, max(1, free_cores(cores, load) // processes))


def fewer_threads(
    asked: str, threads: int, fit: int, processes: int, cores: int, load: float
) -> str:
    """The line that says a run or a grid trains on fewer threads than it `asked` for
    (the option as the user gave it, e.g. `--threads 2`)."""
    wanted = (threads or cores) * processes
    who = "each run" if processes == 1 else f"each of the {processes} packs at once"
    return (
        f"{asked} asks for {wanted} cores and "
        f"{free_cores(cores, load)} of {cores} are free now (load {load:.1f}): "
        f"{who} trains on {fit} thread(s), which the stored runs say; threads beyond "
        "the free cores wait on the other work"
    )


def fit_grid_threads(
    jobs: list[Any], workers: int, err: Console, load: tuple[int, float] | None = None
) -> list[Any]:
    """A grid's jobs with no more threads than the free cores share out over the packs
    that train at once (a resumed run keeps its own). `load`: the cores and load
    average to go by (default: now; a study takes them once, before its first grid)."""
    import dataclasses

    cores, busy = load or machine_load()
    at_once = min(workers, len(jobs)) or 1
    fitted, said = [], set()
    for job in jobs:
        asked = job.config.threads
        fit = threads_that_fit(asked, at_once, cores, busy)
        if job.resume_id is not None or fit >= (asked or cores):
            fitted.append(job)
            continue
        if asked not in said:
            line = fewer_threads(f"--set threads={asked}", asked, fit, at_once, cores, busy)
            err.print(line)
            said.add(asked)
        fitted.append(dataclasses.replace(job, config=dataclasses.replace(job.config, threads=fit)))
    return fitted


@dataclass(frozen=True, kw_only=True)
class Training:
    """How a command trains its grids (`compare`'s one, each env's of `study run`)."""

    workers: int  # packs at once
    pack_size: int | None  # `--pack`: None auto, else runs per pack
    backend: Backend
    address: str | None  # a Ray cluster's, with the ray backend
    err: Console
    load: tuple[int, float] | None = None  # cores and load average (None: now)
    tensorboard: Path | None = None  # where the runs' curves are written too


def train_grid(
    store: Store,
    url: str,
    group: str,
    todo: list[Any],
    total: int,
    how: Training,
    head: Callable[[int], str],
    *,
    also: Store | None = None,
    again: str | None = None,
    methods: dict[str, str] | None = None,
) -> list[str]:
    """The one way a grid trains, `compare`'s and `study run`'s alike: the cells left to
    train (`grid.plan` has matched the rest to stored runs) fitted to the free cores,
    packed, said (`head` of the number of packs, what packing chose, the time estimate
    from the finished runs of `store` and `also`) and trained under the live view;
    returns one line per failed pack. `total`: the group's cells, kept ones too."""
    from mddpg_cli import grid

    if how.backend is Backend.local:  # before packing: a wide pack is measured as it will train
        todo = fit_grid_threads(todo, how.workers, how.err, how.load)
    notes: list[str] = []
    packs = grid.into_packs(todo, how.pack_size, how.workers, notes, how.err.print)
    how.err.print(head(len(packs)), markup=False, highlight=False)
    for note in notes:
        how.err.print(note)
    if not packs:
        return []
    found = grid_estimate(packs, store, how.workers, also)
    how.err.print(estimate_line(found, how.workers, len(packs)))
    return train_packs(
        store, url, group, packs, total, how.workers, how.backend, how.address, how.err,
        again=again, methods=methods, tensorboard=how.tensorboard,
    )  # fmt: skip


def show_plan(
    todo: list[Any],
    store: Store | None,
    how: Training,
    *,
    head: Callable[[int], str] | None = None,
    also: Store | None = None,
) -> None:
    """`--dry-run`, on stdout: `head` of the number of packs, then the packs the cells
    left to train make, each with its runs and time, and the grid's time from the
    finished runs of `store` and `also`. Nothing is trained or created, and a wide shape
    never measured on this machine is planned packed, not measured now."""
    from mddpg_cli import grid

    notes: list[str] = []
    packs = grid.into_packs(todo, how.pack_size, how.workers, notes, how.err.print, False)
    if head is not None:
        stdout_console().print(head(len(packs)), markup=False, highlight=False)
    if packs or head is None:  # without a head, "0 run(s)" says there is nothing to train
        print_plan(packs, store, how.workers, also, notes)


def train_packs(
    store: Store,
    url: str,
    group: str,
    packs: list[Any],
    total: int,
    workers: int,
    backend: Backend,
    address: str | None,
    err: Console,
    again: str | None = None,
    methods: dict[str, str] | None = None,
    tensorboard: Path | None = None,
) -> list[str]:
    """Train the packs of `group` (compare and study run) with the live table on a
    terminal, and off one (a log, a pipe) a line per finished run and a progress line
    every PROGRESS_EVERY_S; returns one line per failed pack. `methods`: a study's method
    name for each run name (the runs' table names runs by it). Ctrl-C marks the
    unfinished runs interrupted, and says how to continue (`again`: by default compare's
    --resume). `tensorboard`: the directory the runs' curves are written to as well."""
    from mddpg_cli import grid

    started = time.perf_counter()
    names = methods or {}
    for job in (j for pack in packs for j in pack if j.resume_id is not None):
        run = store.get_run(job.resume_id)
        err.print(
            f"resuming run {run.id} ({run.name or job.label}) from its checkpoint at "
            f"{run.checkpoint_env_steps or 0:,} of {run.budget:,} env steps",
            markup=False, highlight=False, soft_wrap=True,
        )  # fmt: skip
    live: Live | None = None
    log: ProgressLog | None = None
    if err.is_terminal:
        table = progress_table(store, group, total, err, names)
        live = Live(table, console=err, refresh_per_second=1)
        live.start()
    else:
        log = ProgressLog(store, group, packs, err)

    def poll() -> None:
        if live is not None:
            live.update(progress_table(store, group, total, err, names))
        if log is not None:
            log.poll()

    try:
        if backend is Backend.local:
            errors = grid.run_local(packs, url, group, workers, poll, tensorboard)
        else:
            errors = grid.run_ray(packs, url, group, workers, address, poll, tensorboard)
        poll()
    except KeyboardInterrupt:
        marked = grid.mark_unfinished_interrupted(store, group)
        poll()
        if live is not None:
            live.stop()
        err.print(
            f"interrupted: finished runs are kept, {marked} unfinished run(s) marked "
            "interrupted; continue with "
            + (again or f"the same command and --resume --group {group}")
        )
        raise
    if live is not None:
        live.stop()
    else:  # the log ends with the table the terminal would have shown
        err.print(progress_table(store, group, total, err, names))
    err.print(f"group {group} finished in {time.perf_counter() - started:.0f} s")
    for error in errors:
        err.print(f"[red]a run failed:[/] {error}")
    return errors


PROGRESS_EVERY_S = 60.0  # off a terminal: a progress line at least this often
ENDED = ("finished", "failed", "diverged", "pruned")


class ProgressLog:
    """A grid's progress as lines for a log: one per run that ends, and every
    PROGRESS_EVERY_S the runs ended, the env steps done of the grid's, the rate since
    the start and the time left at that rate."""

    def __init__(self, store: Store, group: str, packs: list[Any], err: Console) -> None:
        from mddpg_cli import grid

        self.store, self.group, self.err = store, group, err
        before = {r.id: r for r in grid.group_runs(store, group)}
        self.start = {  # env steps each run starts from (a resumed one: its checkpoint)
            job.resume_id: before[job.resume_id].checkpoint_env_steps or 0
            for pack in packs
            for job in pack
            if job.resume_id in before
        }
        self.before = set(before)
        self.ended = {r.id for r in before.values() if r.status in ENDED}
        self.runs = sum(len(pack) for pack in packs)
        self.steps = sum(
            (before[j.resume_id].budget if j.resume_id in before else j.config.steps)
            - self.start.get(j.resume_id, 0)
            for pack in packs
            for j in pack
        )
        self.t0 = self.said = time.monotonic()

    def poll(self) -> None:
        from mddpg_cli import grid

        runs = grid.group_runs(self.store, self.group)
        trained = [r for r in runs if r.id in self.start or r.id not in self.before]
        for run in trained:
            if run.status in ENDED and run.id not in self.ended:
                self.ended.add(run.id)
                last = "" if run.final_return is None else f", last eval {run.final_return:,.1f}"
                self.say(
                    f"run {run.id} ({run.name or run.algo}) {run.status} at "
                    f"{run.env_steps:,} env steps{last}"
                )
        now = time.monotonic()
        if now - self.said < PROGRESS_EVERY_S:
            return
        self.said = now
        done = sum(max(0, r.env_steps - self.start.get(r.id, 0)) for r in trained)
        ended = sum(r.status in ENDED for r in trained)
        steps = progress_text(done, self.steps, now - self.t0)
        self.say(f"{self.group}: {ended} of {self.runs} run(s) ended, {steps}")

    def say(self, line: str) -> None:
        stamped = f"{time.strftime('%H:%M:%S')} {line}"  # one line each: a log is grepped
        self.err.print(stamped, markup=False, highlight=False, soft_wrap=True)


def parse_sets(items: list[str], *, grid: bool = True) -> dict[str, Any]:
    """`KEY=VALUE` pairs, each VALUE read as a TOML value (so 64, 1e-3, true, "x" work;
    True and False too). `grid`: a grid's cells (compare, study) choose algo, env and
    seed themselves, and ALGO.KEY sets one method's runs; one run (train) takes them."""
    import tomllib

    from mddpg_cli.config import FIELDS
    from mddpg_cli.suggest import did_you_mean

    values: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep:
            raise MddpgError(f"--set {item!r} must be KEY=VALUE, such as hidden=64.")
        algo, dot, name = key.partition(".")
        target = values
        if dot and not grid:
            raise MddpgError(f"--set {item!r}: one run has one method; set KEY=VALUE.")
        if dot:  # ALGO.KEY: that method's runs only
            algo = algo.replace("_", "-")
            if algo not in {a.value for a in Algo}:
                raise MddpgError(
                    f"--set {item!r}: {algo!r} is not a method; use ddpg.KEY, "
                    "ddpg-param.KEY or multi.KEY."
                )
            target = values.setdefault("per_algo", {}).setdefault(algo, {})
            key = name
        if key not in FIELDS:
            hint = did_you_mean(
                key, FIELDS, "the settings are the options of `mddpg train --help`."
            )
            raise MddpgError(f"--set {item!r}: unknown setting {key!r}; {hint}")
        if grid and key in ("algo", "env", "seed"):
            raise MddpgError(
                f"--set {key}=... is chosen by the grid; use --algos, --envs or --seeds."
            )
        value = text.strip()
        if value in ("True", "False"):  # Python's spelling of a bool
            value = value.lower()
        try:
            target[key] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            target[key] = value  # a bare word, e.g. device=cpu
    return values


def grid_estimate(
    packs: list[Any], store: Store | None, workers: int, also: Store | None = None
) -> Estimate:
    """What the packs will take on `workers` processes (see `cost`): measured for a
    couple of seconds per pack shape (less for a small grid), and scaled to the finished
    packs of the same env and shapes in `store` (and in `also`: a study's tuning db)."""
    return _estimate(*_planned(packs, store), [store, also], workers)


def _planned(
    packs: list[Any], store: Store | None
) -> tuple[list[list[TrainConfig]], list[list[int]]]:
    """Each pack's run configs, and the env steps each run has done: a resumed run
    continues on its stored settings (and its stored path) from its checkpoint."""
    from mddpg_cli.config import stored_config

    configs, done = [], []
    for pack in packs:
        rows = [_row(store, job) for job in pack]
        configs.append(
            [
                stored_config(row.config) if row else job.config
                for job, row in zip(pack, rows, strict=True)
            ]
        )
        done.append([(row.checkpoint_env_steps or 0) if row else 0 for row in rows])
    return configs, done


def _estimate(
    configs: list[list[TrainConfig]],
    done: list[list[int]],
    stores: list[Store | None],
    workers: int,
) -> Estimate:
    from mddpg_cli import cost

    # At most about 2% of the grid's time at 1 ms per agent env step, within 0.2-2 s.
    budget = sum(c.steps for pack in configs for c in pack) * 1e-3 / max(workers, 1)
    seconds = min(cost.MEASURE_SECONDS, max(0.2, 0.02 * budget))
    found = [s for s in stores if s is not None]
    return cost.estimate(configs, workers, found, done, seconds=round(seconds, 1))


def _row(store: Store | None, job: Any) -> Any:
    """The stored run a job resumes, or None."""
    return store.get_run(job.resume_id) if store and job.resume_id is not None else None


def estimate_line(estimate: Estimate, workers: int, packs: int) -> str:
    """The grid's time in one line, with where its rates came from and whether other
    processes share the cores now."""
    by_source: dict[str, list[str]] = {}
    for env, source in estimate.sources.items():
        by_source.setdefault(source, []).append(env)
    said = [
        source if len(by_source) == 1 else f"{', '.join(envs)}: {source}"
        for source, envs in by_source.items()
    ]
    line = (
        f"estimate: {duration(estimate.seconds)} for {packs} pack(s), "
        f"{min(workers, packs)} at once ({'; '.join(said)})"
    )
    count, busy = machine_load()
    if busy >= 1.0:
        at_once = min(workers, packs)
        share = min(1.0, count / (at_once + busy))  # of a core, per pack at once
        line += (
            f"; the machine is busy now (load {busy:.1f} on {count} cores): while that "
            f"lasts each of the {at_once} pack(s) at once gets about {share:.0%} of a core, "
            f"{duration(estimate.seconds / share)} at that share"
        )
    return line


def print_plan(
    packs: list[Any],
    store: Store | None,
    jobs: int | None,
    also: Store | None = None,
    notes: list[str] | None = None,
) -> None:
    """`--dry-run`: every pack with its runs and budgets and the time it should take,
    what `--pack auto` chose for wide networks and why, then the grid's time on its
    workers."""
    out = stdout_console()
    workers = jobs or cores()
    all_configs, done = _planned(packs, store)
    found = _estimate(all_configs, done, [store, also], workers)
    for k, (pack, configs, seconds) in enumerate(zip(packs, all_configs, found.packs, strict=True)):
        cells = ", ".join(f"{job.method or job.algo} seed {job.seed}" for job in pack)
        steps = sorted({c.steps for c in configs})
        out.print(
            f"pack {k + 1}: {pack[0].env}, {len(pack)} run(s) ({cells}), "
            f"{'/'.join(map(str, steps))} env steps each, {duration(seconds)}"
        )
    for note in notes or []:
        out.print(note)
    total = sum(len(p) for p in packs)
    out.print(f"{total} run(s); " + estimate_line(found, workers, len(packs)))


def runs_per_pack(text: str) -> int | None:
    """`--pack`: None for auto, 1 for none, else the number of runs per pack."""
    choice = text.strip().lower()
    if choice == "auto":
        return None
    if choice == "none":
        return 1
    if choice.isdigit() and int(choice) >= 1:
        return int(choice)
    raise MddpgError(f"--pack must be auto, none or a number of runs (1 or more), got {text!r}.")


def cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def progress_table(
    store: Store, group: str, total: int, console: Console, methods: dict[str, str] | None = None
) -> Table:
    """The live table of the grid's runs, fitted to the terminal like the result tables:
    env ids are never cut; the rate, then the last eval, go first when it is narrow.
    `methods`: a study's method name for each run name (else a run shows its algo)."""
    from mddpg_cli import grid

    runs = grid.group_runs(store, group)
    waiting = [f"{total - len(runs)} waiting"] if len(runs) < total else []
    blank = [""] * len(waiting)

    def rate(r: Any) -> str:
        return f"{r.env_steps / r.wall_s:.0f}" if r.wall_s else "-"

    def last(r: Any) -> str:
        return "-" if r.final_return is None else f"{r.final_return:.1f}"

    columns = [
        Column("run", [str(r.id) for r in runs] + blank),
        Column("env", [r.env_id for r in runs] + waiting),
        Column(
            "method" if methods else "algo",
            [(methods or {}).get(r.name or "", r.algo) for r in runs] + blank,
        ),
        Column("seed", [str(r.seed) for r in runs] + blank),
        Column("status", [r.status for r in runs] + blank),
        Column("env steps", [f"{r.env_steps}/{r.budget}" for r in runs] + blank, priority=1),
        Column("last eval", [last(r) for r in runs] + blank, priority=2, justify="right"),
        Column("steps/s", [rate(r) for r in runs] + blank, priority=3, justify="right"),
    ]
    title = f"{group}: {sum(r.status == 'finished' for r in runs)}/{total} finished"
    return fitted_table(console, title, columns)
