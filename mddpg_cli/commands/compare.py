"""`mddpg compare`: run the methods x envs x seeds grid in parallel, then report it."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console

from mddpg_cli.commands.formats import FormatOption, OutputFormat, print_records
from mddpg_cli.commands.grid_run import (
    Backend,
    Training,
    cores,
    parse_sets,
    runs_per_pack,
    show_plan,
    train_grid,
)
from mddpg_cli.commands.options import (
    DEFAULT_DB,
    DbOption,
    TensorboardOption,
    XAxis,
    announce_figure,
    beside_db,
    stdout_console,
)
from mddpg_cli.config import PAPER_ENVS, Algo
from mddpg_cli.database import database_url
from mddpg_cli.errors import MddpgError
from mddpg_cli.outputs import file_name
from mddpg_cli.store import Store
from mddpg_cli.tensorboard import prepare as tensorboard_dir
from mddpg_cli.tensorboard import require as tensorboard_package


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
    seeds: Annotated[int, typer.Option("--seeds", min=1, help="Seeds per env x method.")] = 3,
    first_seed: Annotated[
        int,
        typer.Option(
            "--first-seed",
            min=0,
            help="The seeds are FIRST_SEED, FIRST_SEED + 1, ... (e.g. 100 for tuning runs "
            "kept apart from the seeds results are reported on).",
        ),
    ] = 0,
    steps: Annotated[
        int | None,
        typer.Option(
            "--steps",
            min=1,
            help="Budget per run in total env steps; without it, each env's experiment file "
            "sets it.",
        ),
    ] = None,
    jobs: Annotated[
        int | None,
        typer.Option("--jobs", min=1, help="Runs at once; without it, one per CPU core."),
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
            "(each env's runs split evenly over the --jobs workers; networks wider than "
            "128, such as the default 256, pack only where a pack measured faster than "
            "one run alone on this machine, measured once and kept), none (every run "
            "in a process of its own), or at most N runs per pack.",
        ),
    ] = "auto",
    tensorboard: TensorboardOption = None,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Train every method x env x seed as one group in parallel, then print the comparison
    and write the group's figure.

    Per env and method over seeds, at one point of the --x clock: the mean eval return
    with its 95% CI, IQM, AUC, steps to the env's threshold and P(multi > method); over
    envs with a score range, the normalized IQM and P(multi > method) with stratified
    bootstrap intervals. An interval needs 3 seeds; below 5 it is marked rough.
    """
    from mddpg_cli import grid

    if out is not None:
        from mddpg_cli import plots  # matplotlib loads only where a figure is asked for

        plots.check_output(out)
    if at is not None and not (math.isfinite(at) and at >= 0):
        raise MddpgError(f"--at must be a finite number of steps or seconds >= 0, got {at}.")
    if report:
        _check_report(group, tensorboard)
        assert group is not None
        _report(Store(db, create=False), group, out, fmt, x, at)
        return
    if tensorboard is not None:
        tensorboard_package()  # before anything starts; the directory is made to train
    pack_size = runs_per_pack(pack)
    url = _check_backend(backend, address, db)
    env_ids = grid.parse_list(envs, PAPER_ENVS, "envs")
    algo_names = grid.parse_list(algos, tuple(a.value for a in Algo), "algos")
    job_list = grid.build_grid(
        env_ids, algo_names, seeds, steps, parse_sets(overrides or []), first_seed=first_seed
    )
    how = Training(
        workers=jobs or cores(), pack_size=pack_size, backend=backend,
        address=address, err=Console(stderr=True),
        tensorboard=None if tensorboard is None or dry_run else tensorboard_dir(tensorboard),
    )  # fmt: skip
    if dry_run:
        _dry_run(db, group if resume else None, job_list, how)
        return
    if backend is Backend.local:
        grid.warm_workers(grid.compiles_any(job_list))
    store = Store(db, create=not resume)  # only now: a refused grid leaves no new file
    group, todo, kept = _group_jobs(store, group, job_list, resume)

    def head(packs: int) -> str:
        resumed = sum(job.resume_id is not None for job in todo)
        return (
            f"group {group}: {len(todo)} runs to do ({len(env_ids)} env(s) x "
            f"{len(algo_names)} method(s) x {seeds} seed(s)"
            + (f"; {kept} kept, {resumed} resumed" if resume else "")
            + f") in {packs} pack(s), {how.workers} at once, {backend.value} backend -> {db}"
        )

    errors = train_grid(store, url, group, todo, len(job_list), how, head)
    _report(store, group, out, fmt, x, at)
    if errors:
        raise MddpgError(
            f"{len(errors)} run(s) of group {group} failed; see `mddpg runs --group {group}`."
        )


def _check_report(group: str | None, tensorboard: Path | None) -> None:
    """`--report` needs a group, and trains nothing for --tensorboard to write."""
    if group is None:
        raise MddpgError("--report needs --group NAME; `mddpg groups` lists them.")
    if tensorboard is not None:
        raise MddpgError(
            "--report trains nothing, so --tensorboard has no runs to write as they "
            f"train; write the stored ones with `mddpg export --tensorboard DIR --group "
            f"{group}`."
        )


def _check_backend(backend: Backend, address: str | None, db: str) -> str:
    """The database's URL, once the backend can reach it (and is installed)."""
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
    return url


def _dry_run(db: str, resumed: str | None, job_list: list[Any], how: Training) -> None:
    """Print the packs and their time estimate; nothing is trained or created. `resumed`:
    the group a resume would continue."""
    existing = Path(db).exists() if "://" not in db else True
    plan_store = Store(db, create=False) if existing else None
    if resumed is not None and plan_store is not None:
        job_list, _ = _resumed(plan_store, resumed, job_list)
    show_plan(job_list, plan_store, how)


def _resumed(store: Store, group: str, job_list: list[Any]) -> tuple[list[Any], int]:
    """`--resume`: the grid's cells planned against its group's stored runs (the planner
    of `study run`: finished runs kept, interrupted ones resumed, missing ones started),
    with how many are kept. A stored run that is no cell of this grid is refused:
    resuming would mix two grids' settings in one group."""
    from mddpg_cli import grid

    laid = grid.plan(store, group, job_list)
    if laid.stray:
        raise MddpgError(
            f"group {group!r} has {len(laid.stray)} run(s) that are no cell of this grid, "
            f"e.g. {grid.left_out(laid.stray[0], job_list)}; --resume it with the options "
            "it started with, or pick another --group."
        )
    return laid.todo, len(laid.kept)


def _group_jobs(
    store: Store, group: str | None, job_list: list[Any], resume: bool
) -> tuple[str, list[Any], int]:
    """The group's name and the jobs left to train, with how many runs it keeps: a
    resumed group's stored runs, or a new group (refused where its name is taken)."""
    from mddpg_cli import grid

    kept = 0
    if resume:
        if group is None or not grid.group_runs(store, group):
            raise MddpgError(
                "--resume needs the --group NAME of a stored group; `mddpg groups` lists them."
            )
        job_list, kept = _resumed(store, group, job_list)
    group = group or time.strftime("compare-%Y%m%d-%H%M%S")
    if not resume and grid.group_runs(store, group):
        raise MddpgError(
            f"group {group!r} already has runs in {store.target}; pick another --group, "
            "--resume it, or --report it."
        )
    return group, job_list, kept


def _report(
    store: Store,
    group: str,
    out: Path | None,
    fmt: OutputFormat,
    x: str = "env_steps",
    at: float | None = None,
) -> None:
    from mddpg_cli import curves, plots
    from mddpg_cli.report import AGGREGATE_FIELDS, FIELDS, group_report, render

    report = group_report(store, group, str(x), at)
    if fmt is OutputFormat.table:
        console = stdout_console()
        console.print(render(report, console))
    else:
        print_records(report.script_records(), fmt, FIELDS + AGGREGATE_FIELDS)
    fig = plots.draw(
        curves.lines(store, report.run_ids, x=str(x)),
        x=str(x),
        title=f"group {group}: evaluation return (mean over seeds, 95% CI)",
    )
    path = out or beside_db(store.target, f"{file_name(group)}.png")
    announce_figure(path)
    # A script reading JSON or CSV from stdout gets nothing else there.
    typer.echo(f"figure {plots.write(fig, path)}", err=fmt is not OutputFormat.table)
