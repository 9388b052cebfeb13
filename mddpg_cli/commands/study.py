"""`mddpg study tune | run | report FILE`: a study file tuned, run and reported in-process."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console

from mddpg_cli.commands.grid_run import (
    Backend,
    Training,
    cores,
    estimate_line,
    grid_estimate,
    machine_load,
    parse_sets,
    runs_per_pack,
    show_plan,
    train_grid,
)
from mddpg_cli.commands.options import TensorboardOption, stdout_console
from mddpg_cli.errors import MddpgError

HELP = (
    "Tune, run and report a study from one TOML file: envs and budgets, named methods, "
    "study seeds, held-out tuning seeds and search spaces, the comparison and its clocks."
)

StudyFile = Annotated[
    Path, typer.Argument(help="The study file (TOML), e.g. experiments/paper/paper.toml.")
]
EnvsOption = Annotated[
    str | None,
    typer.Option("--envs", help="A comma-separated list of the study's envs (default: all)."),
]
DbOverride = Annotated[
    str | None,
    typer.Option(
        "--db",
        help="One run database for every env (a path or an SQLAlchemy URL); without it, "
        "the study file's `db` (by default one file per env beside the study file).",
    ),
]


class ReportFormat(StrEnum):
    table = "table"
    json = "json"
    md = "md"


def _load(path: Path) -> Any:
    from mddpg_cli import study

    return study.load(path)


def _envs(study: Any, text: str | None) -> list[str]:
    if text is None:
        return list(study.envs)
    envs = [e.strip() for e in text.split(",") if e.strip()]
    for env in envs:
        if env not in study.envs:
            raise MddpgError(
                f"--envs {env}: not an env of {study.path}; use some of {', '.join(study.envs)}."
            )
    return envs


def tune(
    file: StudyFile,
    envs: EnvsOption = None,
    parallel: Annotated[
        int | None,
        typer.Option(
            "--parallel",
            min=1,
            help="Trials at once, one process each; without it, the file's or one per core.",
        ),
    ] = None,
) -> None:
    """Tune every method's settings on the study's tuning seeds only (Optuna: the grid
    sampler over choices, TPE over ranges, an optional median pruner), then write the
    chosen settings, which `mddpg study run` applies, and print the trial table.
    Stopped (Ctrl-C, kill), the same command resumes where it stopped."""
    from mddpg_cli import tuning
    from mddpg_cli.study import read_tuned

    study = _load(file)
    if study.tune is None:
        raise MddpgError(f"{file}: has no [tune] table; add one to tune (see docs/study-file.md).")
    chosen_envs = _envs(study, envs)
    workers = parallel or study.tune.parallel or cores()
    err = Console(stderr=True)
    err.print(
        f"study {study.name}: tuning {', '.join(chosen_envs)} on seeds "
        f"{', '.join(map(str, study.tune.seeds))} ({study.tune.sampler} sampler, "
        f"{workers} trial(s) at once) -> {study.tune.db}"
    )

    def say(line: str) -> None:  # one line each, off a terminal too: a log is grepped
        err.print(line, markup=False, highlight=False, soft_wrap=True)

    def price(packs: list[Any], store: Any) -> str:
        """The trials' time (each trial one pack; the finished ones in the tuning
        database scale it), at the study file's settings of each method for the trials
        not asked for yet."""
        found = grid_estimate(packs, store, workers)
        return estimate_line(found, workers, len(packs)).replace(" pack(s)", " trial(s)", 1)

    try:
        results = tuning.tune(study, chosen_envs, parallel=workers, say=say, price=price)
    except KeyboardInterrupt:
        err.print(f"interrupted: continue with `mddpg study tune {file}`")
        raise
    chosen = {**read_tuned(study), **tuning.choose(study, results)}
    tuning.write_tuned(study, chosen)
    out = stdout_console()
    out.print("| env | method | settings | state | score |")
    out.print("|---|---|---|---|---:|")
    for r in sorted(results, key=lambda r: (list(study.envs).index(r.env), r.method, r.group)):
        mark = " (chosen)" if tuning.is_chosen(chosen, r) else ""
        score = "-" if r.score is None else f"{r.score:,.1f}"
        settings = ", ".join(f"{k}={v}" for k, v in r.values.items()) or "-"
        out.print(f"| {r.env} | {r.method} | {settings} | {r.state}{mark} | {score} |")
    err.print(f"chosen settings written to {study.tune.out}")
    failed = [r for r in results if r.state == "failed"]
    if failed:
        raise MddpgError(
            f"{len(failed)} trial(s) failed, e.g. {failed[0].group}; see `mddpg runs --db "
            f"{study.tune.db} --group {failed[0].group}`."
        )


def run(
    file: StudyFile,
    envs: EnvsOption = None,
    jobs: Annotated[
        int | None,
        typer.Option(
            "--jobs", min=1, help="Packs at once; without it, the file's or one per core."
        ),
    ] = None,
    pack: Annotated[
        str,
        typer.Option(
            "--pack",
            help="auto (each env's runs split over the --jobs workers; networks wider "
            "than 128 pack where a pack measured faster than one run alone on this "
            "machine), none (a process per run), or at most N runs per pack.",
        ),
    ] = "auto",
    backend: Annotated[
        Backend, typer.Option("--backend", help="local processes or Ray tasks.")
    ] = Backend.local,
    address: Annotated[
        str | None, typer.Option("--address", help="Ray cluster address (with --backend ray).")
    ] = None,
    overrides: Annotated[
        list[str] | None,
        typer.Option(
            "--set", help="Override a setting of every run, KEY=VALUE (over the study file)."
        ),
    ] = None,
    db: DbOverride = None,
    dry_run: Annotated[
        bool,
        typer.Option("--dry-run", help="Print each env's packs, runs and budgets; train nothing."),
    ] = False,
    tensorboard: TensorboardOption = None,
) -> None:
    """Run (or resume) the study's grid: every env x method x study seed, with the tuned
    settings, each env's runs a group of their own. Finished runs are kept, interrupted
    ones resumed, missing ones started."""
    from mddpg_cli import grid
    from mddpg_cli import study as studies
    from mddpg_cli.tensorboard import prepare

    study = _load(file)
    chosen_envs = _envs(study, envs)
    extra = parse_sets(overrides or [])
    if "per_algo" in extra:
        raise MddpgError(
            "--set ALGO.KEY=VALUE is compare's; in a study, set it in the method's entry."
        )
    _check_tuned(study, file, dry_run)
    how = Training(
        workers=jobs or study.jobs or cores(), pack_size=runs_per_pack(pack), backend=backend,
        address=address, err=Console(stderr=True),
        load=machine_load(),  # once: a later env's grid must not read the earlier one's load
        tensorboard=None if tensorboard is None or dry_run else prepare(tensorboard),
    )  # fmt: skip
    tuned = studies.read_tuned(study)
    cells_of = {
        env: studies.jobs_for(
            study, env, list(study.methods), study.seeds_of(env), tuned, extra=extra
        )
        for env in chosen_envs
    }
    if backend is Backend.local and not dry_run:
        grid.warm_workers(grid.compiles_any([job for jobs in cells_of.values() for job in jobs]))
    tuning = _tuning_store(study)  # its finished trials scale the estimate
    for env in chosen_envs:
        _run_env(study, file, env, cells_of[env], db, how, tuning, dry_run)


def _check_tuned(study: Any, file: Path, dry_run: bool) -> None:
    """A study with a tuning runs with its tuned settings: refused before they exist (a
    dry run says it plans with the file's own)."""
    if study.tune is None or study.tune.out.exists():
        return
    if not dry_run:
        raise MddpgError(
            f"{file}: no tuned settings yet ({study.tune.out}); run `mddpg study tune "
            f"{file}` first."
        )
    stdout_console().print(
        f"not tuned yet ({study.tune.out}): the plan below has the study file's settings"
    )


def _run_env(
    study: Any,
    file: Path,
    env: str,
    cells: list[Any],
    db: str | None,
    how: Training,
    tuning: Any,
    dry_run: bool,
) -> None:
    """Plan the env's cells against its stored group, then print the plan (a dry run)
    or train what is left."""
    from mddpg_cli import grid
    from mddpg_cli.database import database_url
    from mddpg_cli.store import Store

    path, group = study.db_path(env, db), study.group_name(env)
    exists = "://" in path or Path(path).exists()
    store = Store(path, create=False) if exists else None
    if store is not None:
        store.mark_gone_runs()
    laid = grid.plan(store, group, cells)

    def head(packs: int) -> str:
        return _plan_head(env, group, path, cells, laid, packs)

    if dry_run:
        show_plan(laid.todo, store, how, head=head, also=tuning)
        return
    if not laid.todo:
        how.err.print(head(0), markup=False, highlight=False)
        return
    if store is None and "://" not in path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
    errors = train_grid(
        store or Store(path), database_url(path), group, laid.todo, len(cells), how, head,
        also=tuning, again=f"`mddpg study run {file}`",
        methods={j.label: j.method for j in cells},
    )  # fmt: skip
    if errors:
        raise MddpgError(
            f"{len(errors)} run(s) of {group} failed; see `mddpg runs --db {path} --group {group}`."
        )


def _plan_head(env: str, group: str, path: str, cells: list[Any], laid: Any, packs: int) -> str:
    """The env's line: its cells, those kept, resumed and new, and the stored runs of its
    group that match no cell, each with how it differs."""
    from mddpg_cli import grid

    head = (
        f"{env}: group {group} in {path}: {len(cells)} cells, {len(laid.kept)} kept, "
        f"{sum(j.resume_id is not None for j in laid.todo)} resumed, "
        f"{sum(j.resume_id is None for j in laid.todo)} new, in {packs} pack(s)"
    )
    if laid.stray:
        head += (
            f"; {len(laid.stray)} stored run(s) of the group match no cell (other "
            "settings) and are left out:"
        )
        head += "".join(f"\n  {grid.left_out(run, cells)}" for run in laid.stray)
    return head


def _tuning_store(study: Any) -> Any:
    """The study's tuning database, where it exists: its finished trials scale the
    estimate of the study's grid."""
    from mddpg_cli.store import Store

    if study.tune is None or not study.tune.db.exists():
        return None
    return Store(str(study.tune.db), create=False)


def report(
    file: StudyFile,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="Folder of report.md, report.json and the figures; without it, the file's.",
        ),
    ] = None,
    fmt: Annotated[
        ReportFormat,
        typer.Option("--format", help="What to print: table, json (the records) or md."),
    ] = ReportFormat.table,
    db: DbOverride = None,
    no_frames: Annotated[
        bool, typer.Option("--no-frames", help="Skip the frame strip (it replays policies).")
    ] = False,
) -> None:
    """Write the study's report (report.md, report.json) and figures (Figure 4 at each
    clock, sigma and d, the frame strip), and print it."""
    import json

    from mddpg_cli import study as studies

    study = _load(file)
    studies.stored_runs(study, db)  # refused before the figures' imports when none has runs
    from mddpg_cli import study_report

    found = study_report.groups(study, db)
    folder = out or study.report.out
    text, records, files = study_report.write(study, found, folder, frames=not no_frames)
    for path in files:
        typer.echo(f"wrote {path}", err=True)
    if fmt is ReportFormat.json:
        typer.echo(json.dumps(records, indent=1))
    elif fmt is ReportFormat.md:
        typer.echo(text, nl=False)
    else:  # the summary: rendered on a terminal, as its markdown off one (no padding)
        import sys

        from rich.markdown import Markdown

        summary = "## Summary" + text.split("## Summary", 1)[1].split("\n## ", 1)[0]
        if sys.stdout.isatty():
            stdout_console().print(Markdown(summary))
        else:
            typer.echo(summary.rstrip("\n"))


PLAN_HELP = (
    "The seeds the study's last report asked for: every comparison it could not decide, "
    "with the seeds per method that would give it 80% power at its observed effect, then, "
    "per env, the runs those seeds add and what they would cost on this machine (the "
    "time estimate of `study run --dry-run`). Trains nothing; set the env's `seeds` in "
    "the study file and `mddpg study run` to run them."
)


def plan(
    file: StudyFile,
    report_json: Annotated[
        Path | None,
        typer.Option(
            "--report", help="The report.json to read; without it, the one in the file's out."
        ),
    ] = None,
    jobs: Annotated[
        int | None, typer.Option("--jobs", min=1, help="Packs at once; without it, one per core.")
    ] = None,
    db: DbOverride = None,
) -> None:
    """Print the seeds the last report asked for and their cost (see PLAN_HELP)."""
    from mddpg_cli import grid
    from mddpg_cli import study as studies
    from mddpg_cli.store import Store
    from mddpg_cli.study_plan import asks, more_seeds, read_records

    study = _load(file)
    path = report_json or study.report.out / "report.json"
    wanted = asks(read_records(path))
    out = stdout_console()
    if not wanted:
        out.print(f"{path}: every comparison is decided, or none asks for more seeds.")
        return
    workers = jobs or study.jobs or cores()
    tuned = studies.read_tuned(study)
    tuning = _tuning_store(study)
    for env, items in wanted.items():
        out.print(f"{env}:", markup=False)
        for item in items:
            out.print(f"  {item.text()}", markup=False)
        if env not in study.envs:
            out.print(f"  ({env} is not an env of {file} any more: nothing to plan)")
            continue
        counts = [i.seeds for i in items if i.seeds is not None]
        if not counts:
            out.print("  no seed count reaches 80% power here: more seeds would not decide it")
            continue
        seeds = more_seeds(study, env, max(counts))
        cells = studies.jobs_for(study, env, list(study.methods), seeds, tuned)
        target = study.db_path(env, db)
        store = Store(target, create=False) if "://" in target or Path(target).exists() else None
        laid = grid.plan(store, study.group_name(env), cells)
        notes: list[str] = []
        packs = grid.into_packs(laid.todo, None, workers, notes, out.print, False)
        line = (
            f"  {len(seeds)} seeds per method: {len(laid.kept)} run(s) kept, "
            f"{len(laid.todo)} to train"
        )
        if packs:
            found = grid_estimate(packs, store, workers, tuning)
            line += "; " + estimate_line(found, workers, len(packs))
        out.print(line, markup=False)
        out.print(
            f'  to run them: seeds = {len(seeds)} in [env."{env}"], then study run', markup=False
        )
