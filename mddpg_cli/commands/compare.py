"""`mddpg compare`: run the methods x envs x seeds grid in parallel, then report it."""

from __future__ import annotations

import math
import time
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.live import Live
from rich.table import Table

from mddpg_cli.commands.formats import FormatOption, OutputFormat, print_records
from mddpg_cli.commands.options import (
    DEFAULT_DB,
    DbOption,
    XAxis,
    announce_figure,
    beside_db,
    stdout_console,
)
from mddpg_cli.config import PAPER_ENVS, Algo
from mddpg_cli.errors import MddpgError
from mddpg_cli.store import Store, database_url
from mddpg_cli.tables import Column, fitted_table


class Backend(StrEnum):
    local = "local"
    ray = "ray"


def compare(
    envs: Annotated[
        str,
        typer.Option(
            "--envs", help="all (the four paper envs) or a comma-separated list of env ids."
        ),
    ] = "all",
    algos: Annotated[
        str,
        typer.Option("--algos", help="all or a comma-separated list of ddpg, ddpg-param, multi."),
    ] = "all",
    seeds: Annotated[int, typer.Option("--seeds", help="Seeds per env x method.")] = 3,
    first_seed: Annotated[
        int,
        typer.Option(
            "--first-seed",
            help="The seeds are FIRST_SEED, FIRST_SEED + 1, ... (e.g. 100 for tuning runs "
            "kept apart from the seeds results are reported on).",
        ),
    ] = 0,
    steps: Annotated[
        int | None,
        typer.Option(
            "--steps",
            help="Budget per run in total env steps; without it, each env's experiment file "
            "sets it.",
        ),
    ] = None,
    jobs: Annotated[
        int | None,
        typer.Option("--jobs", help="Runs at once; without it, one per CPU core."),
    ] = None,
    group: Annotated[
        str | None,
        typer.Option(
            "--group",
            help="Name of the group; without it, compare-DATE-TIME. With --report or "
            "--resume: the stored group (`mddpg groups` lists them).",
        ),
    ] = None,
    backend: Annotated[
        Backend, typer.Option("--backend", help="local processes or Ray tasks.")
    ] = Backend.local,
    address: Annotated[
        str | None,
        typer.Option(
            "--address", help="Ray cluster address; without it, a local Ray instance starts."
        ),
    ] = None,
    resume: Annotated[
        bool,
        typer.Option(
            "--resume",
            help="Continue the stored --group: keep finished runs, "
            "resume interrupted ones, start missing ones (same grid options).",
        ),
    ] = False,
    report: Annotated[
        bool,
        typer.Option(
            "--report", help="Only report the stored --group (and write its figure); train nothing."
        ),
    ] = False,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="Figure file: .png, .svg or .pdf; without it, GROUP.png beside the database.",
        ),
    ] = None,
    x: Annotated[
        XAxis,  # type: ignore[valid-type]
        typer.Option(
            "--x",
            help="The clock the methods are compared on (and the figure's x-axis): "
            "env_steps (all agents' steps together), agent_steps (one agent's steps: "
            "multi's N agents share its env steps) or wall.",
        ),
    ] = XAxis.env_steps,  # type: ignore[attr-defined]
    at: Annotated[
        float | None,
        typer.Option(
            "--at",
            help="Compare every run, of every env of the group, at this point of the --x "
            "clock; without it, each env at the furthest point all its runs reach (with "
            "equal budgets in env steps, the budget).",
        ),
    ] = None,
    overrides: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="Override a setting of every run, KEY=VALUE (repeatable), e.g. "
            "--set hidden=64 --set eval_every=1000; ALGO.KEY=VALUE sets it for that "
            "method's runs only, e.g. --set ddpg.ou_dt=1.",
        ),
    ] = None,
    fmt: FormatOption = OutputFormat.table,
    dry_run: Annotated[
        bool,
        typer.Option(
            "--dry-run",
            help="Print the packs, their runs and budgets, and an estimated time from "
            "the rates of finished runs in --db; train nothing, create nothing.",
        ),
    ] = False,
    pack: Annotated[
        str,
        typer.Option(
            "--pack",
            help="Runs trained together as one batched population per process: auto "
            "(each env's runs split evenly over the --jobs workers, for networks up to "
            "128 wide; wider ones, such as the default 256, run one process per run, "
            "which measured faster), none (every run in a process of its own), or at "
            "most N runs per pack.",
        ),
    ] = "auto",
    db: DbOption = DEFAULT_DB,
) -> None:
    """Train every method x env x seed as one group in parallel, then print the comparison
    and write the group's figure.

    Per env and method over seeds, at one point of the --x clock: the mean eval return
    with its 95% CI, IQM, AUC, steps to the env's threshold and P(multi > method); over
    envs with a score range, the normalized IQM and P(multi > method) with stratified
    bootstrap intervals. An interval needs 3 seeds; below 5 it is marked rough.
    """
    from mddpg_cli import grid, plots

    if out is not None:
        plots.check_output(out)
    if at is not None and not (math.isfinite(at) and at >= 0):
        raise MddpgError(f"--at must be a finite number of steps or seconds >= 0, got {at}.")
    if report:
        if group is None:
            raise MddpgError("--report needs --group NAME; `mddpg groups` lists them.")
        _report(Store(db, create=False), group, out, fmt, x, at)
        return
    pack_size = _pack_size(pack)
    if seeds < 1:
        raise MddpgError(f"--seeds must be at least 1, got {seeds}.")
    if first_seed < 0:
        raise MddpgError(f"--first-seed must be at least 0, got {first_seed}.")
    if jobs is not None and jobs < 1:
        raise MddpgError(f"--jobs must be at least 1, got {jobs}.")
    if steps is not None and steps < 1:
        raise MddpgError(f"--steps must be greater than 0, got {steps}.")
    if backend is Backend.local and address is not None:
        raise MddpgError("--address applies to --backend ray only; drop it or add --backend ray.")
    url = database_url(db)
    if address is not None and url.startswith("sqlite"):
        raise MddpgError(
            "a Ray cluster's workers cannot share a local SQLite file; give "
            "--db a server URL every worker reaches (e.g. postgresql://...)."
        )
    if backend is Backend.ray:
        try:
            import ray  # noqa: F401
        except ImportError:
            raise MddpgError("--backend ray needs Ray: pip install 'mddpg[ray]'.") from None
    env_ids = grid.parse_list(envs, PAPER_ENVS, "envs")
    algo_names = grid.parse_list(algos, tuple(a.value for a in Algo), "algos")
    job_list = grid.build_grid(
        env_ids, algo_names, seeds, steps, _parse_sets(overrides or []), first_seed=first_seed
    )
    _check_envs(env_ids, job_list)
    if dry_run:
        existing = Path(db).exists() if "://" not in db else True
        plan_store = Store(db, create=False) if existing else None
        if resume and plan_store is not None and group is not None:
            job_list, _ = grid.plan_resume(plan_store, group, job_list)
        _print_plan(grid.into_packs(job_list, pack_size, jobs or _cores()), plan_store, jobs)
        return
    store = Store(db, create=not resume)  # only now: a refused grid leaves no new file
    kept = 0
    if resume:
        if group is None or not grid.group_runs(store, group):
            raise MddpgError(
                "--resume needs the --group NAME of a stored group; `mddpg groups` lists them."
            )
        job_list, kept = grid.plan_resume(store, group, job_list)
    group = group or time.strftime("compare-%Y%m%d-%H%M%S")
    if not resume and grid.group_runs(store, group):
        raise MddpgError(
            f"group {group!r} already has runs in {db}; pick another --group, --resume it, "
            "or --report it."
        )
    workers = jobs or _cores()
    packs = grid.into_packs(job_list, pack_size, workers)
    err = Console(stderr=True)
    resumed = sum(job.resume_id is not None for job in job_list)
    err.print(
        f"group {group}: {len(job_list)} runs to do ({len(env_ids)} env(s) x "
        f"{len(algo_names)} method(s) x {seeds} seed(s)"
        + (f"; {kept} kept, {resumed} resumed" if resume else "")
        + f") in {len(packs)} pack(s), {workers} at once, {backend.value} backend -> {db}"
    )
    errors = train_packs(
        store, url, group, packs, len(job_list) + kept, workers, backend, address, err
    )
    _report(store, group, out, fmt, x, at)
    if errors:
        raise MddpgError(
            f"{len(errors)} run(s) of group {group} failed; see `mddpg runs --group {group}`."
        )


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
) -> list[str]:
    """Train the packs of `group` with the live table on stderr (compare and study run);
    returns one line per failed pack. Ctrl-C marks the unfinished runs interrupted, and
    says how to continue (`again`: by default compare's --resume)."""
    from mddpg_cli import grid

    started = time.perf_counter()
    with Live(_progress_table(store, group, total, err), console=err, refresh_per_second=1) as live:

        def poll() -> None:
            live.update(_progress_table(store, group, total, err))

        try:
            if backend is Backend.local:
                errors = grid.run_local(packs, url, group, workers, poll)
            else:
                errors = grid.run_ray(packs, url, group, workers, address, poll)
        except KeyboardInterrupt:
            marked = grid.mark_unfinished_interrupted(store, group)
            live.update(_progress_table(store, group, total, err))
            err.print(
                f"interrupted: finished runs are kept, {marked} unfinished run(s) marked "
                "interrupted; continue with "
                + (again or f"the same command and --resume --group {group}")
            )
            raise
        poll()
    if not err.is_terminal:
        err.line()  # off a terminal the live table's last render ends without a newline
    err.print(f"group {group} finished in {time.perf_counter() - started:.0f} s")
    for error in errors:
        err.print(f"[red]a run failed:[/] {error}")
    return errors


def _parse_sets(items: list[str], *, grid: bool = True) -> dict[str, Any]:
    """`KEY=VALUE` pairs, each VALUE read as a TOML value (so 64, 1e-3, true, "x" work;
    True and False too). `grid`: a grid's cells (compare, study) choose algo, env and
    seed themselves, and ALGO.KEY sets one method's runs; one run (train) takes them."""
    import tomllib

    from mddpg_cli.config import FIELDS
    from mddpg_cli.suggest import close_names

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
            close = close_names(key, FIELDS)
            hint = (
                f"did you mean {', '.join(close)}?"
                if close
                else "the settings are the options of `mddpg train --help`."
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


def _print_plan(packs: list[Any], store: Store | None, jobs: int | None) -> None:
    """`--dry-run`: every pack with its runs and budgets, and the time it should take.

    A run's rate is the median env steps/s of the finished runs in the database with its
    env, method and network width; a pack takes as long as its slowest run, and the
    packs go to the workers longest first."""
    import statistics

    from mddpg_cli.runner import resolve

    rates: dict[tuple[str, str, int], list[float]] = {}
    for run in store.runs() if store is not None else []:
        if run.status == "finished" and run.wall_s > 0:
            key = (run.env_id, run.algo, int(run.config.get("hidden", 0)))
            rates.setdefault(key, []).append(run.env_steps / run.wall_s)
    out = stdout_console()
    seconds: list[float] = []
    unknown = set()
    for k, pack in enumerate(packs):
        configs = [resolve(job.settings) for job in pack]
        times = []
        for config in configs:
            measured = rates.get((config.env, config.algo, config.hidden))
            if measured:
                times.append(config.steps / statistics.median(measured))
            else:
                unknown.add(f"{config.env} {config.algo} at hidden {config.hidden}")
        cells = ", ".join(f"{job.method or job.algo} seed {job.seed}" for job in pack)
        steps = sorted({c.steps for c in configs})
        out.print(
            f"pack {k + 1}: {pack[0].env}, {len(pack)} run(s) ({cells}), "
            f"{'/'.join(map(str, steps))} env steps each"
            + (f", about {max(times) / 60:.0f} min" if len(times) == len(configs) else "")
        )
        seconds.append(max(times) if len(times) == len(configs) else float("nan"))
    workers = [0.0] * (jobs or _cores())
    for t in sorted(seconds, reverse=True):
        workers[workers.index(min(workers))] += t
    total = sum(len(p) for p in packs)
    from mddpg_cli.grid import PACK_UP_TO_HIDDEN

    hidden = {c.hidden for p in packs for c in map(_config, p)}
    wide = sorted(h for h in hidden if h > PACK_UP_TO_HIDDEN)
    if wide and all(len(p) == 1 for p in packs):
        out.print(
            f"one process per run: networks {'/'.join(map(str, wide))} wide do not pack "
            f"(--pack auto packs up to {PACK_UP_TO_HIDDEN} wide, where a batched update pays)"
        )
    if unknown:
        out.print(
            f"{total} run(s) in {len(packs)} pack(s); no estimate: no finished run of "
            f"{', '.join(sorted(unknown))} in the database to take the rate from"
        )
    else:
        out.print(
            f"{total} run(s) in {len(packs)} pack(s), {len(workers)} at once: about "
            f"{max(workers) / 60:.0f} min, from the rates of finished runs in the database"
        )


def _config(job: Any) -> Any:
    from mddpg_cli.runner import resolve

    return resolve(job.settings)


def _pack_size(text: str) -> int | None:
    """`--pack`: None for auto, 1 for none, else the number of runs per pack."""
    choice = text.strip().lower()
    if choice == "auto":
        return None
    if choice == "none":
        return 1
    if choice.isdigit() and int(choice) >= 1:
        return int(choice)
    raise MddpgError(f"--pack must be auto, none or a number of runs (1 or more), got {text!r}.")


def _cores() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _check_envs(env_ids: list[str], jobs: list[Any]) -> None:
    """Every env id must make a drivable env before any worker starts."""
    from mddpg_cli.envs import make_env
    from mddpg_cli.runner import resolve

    for env_id in env_ids:
        env, _ = make_env(env_id)
        env.close()
    for job in jobs:
        resolve(job.settings)  # every cell's config is valid


def _progress_table(store: Store, group: str, total: int, console: Console) -> Table:
    """The live table of the grid's runs, fitted to the terminal like the result tables:
    env ids are never cut; the rate, then the last eval, go first when it is narrow."""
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
        Column("algo", [r.algo for r in runs] + blank),
        Column("seed", [str(r.seed) for r in runs] + blank),
        Column("status", [r.status for r in runs] + blank),
        Column("env steps", [f"{r.env_steps}/{r.budget}" for r in runs] + blank, priority=1),
        Column("last eval", [last(r) for r in runs] + blank, priority=2, justify="right"),
        Column("steps/s", [rate(r) for r in runs] + blank, priority=3, justify="right"),
    ]
    title = f"{group}: {sum(r.status == 'finished' for r in runs)}/{total} finished"
    return fitted_table(console, title, columns)


def _report(
    store: Store,
    group: str,
    out: Path | None,
    fmt: OutputFormat,
    x: str = "env_steps",
    at: float | None = None,
) -> None:
    from mddpg_cli import plots
    from mddpg_cli.report import AGGREGATE_FIELDS, FIELDS, group_report, render

    report = group_report(store, group, str(x), at)
    if fmt is OutputFormat.table:
        console = stdout_console()
        console.print(render(report, console))
    else:
        print_records(report.script_records(), fmt, FIELDS + AGGREGATE_FIELDS)
    fig = plots.figure(
        store,
        report.run_ids,
        x=str(x),
        title=f"group {group}: evaluation return (mean over seeds, 95% CI)",
    )
    path = out or beside_db(store.target, f"{group}.png")
    announce_figure(path)
    # A script reading JSON or CSV from stdout gets nothing else there.
    typer.echo(f"figure {plots.write(fig, path)}", err=fmt is not OutputFormat.table)
