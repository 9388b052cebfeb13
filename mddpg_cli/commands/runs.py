"""`mddpg runs` (list and filter stored runs) and `mddpg show RUN_ID`."""

from __future__ import annotations

import json
from typing import Annotated

import typer
from rich.table import Table

from mddpg_cli.commands.options import DEFAULT_DB, DbOption, stdout_console
from mddpg_cli.errors import MddpgError
from mddpg_cli.store import RUN_STATUSES, RunFilter, Store


def _num(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def runs(
    env: Annotated[str | None, typer.Option("--env", help="Only runs on this env id.")] = None,
    algo: Annotated[str | None, typer.Option("--algo", help="Only runs of this method.")] = None,
    status: Annotated[
        str | None,
        typer.Option("--status", help=f"Only runs with this status: {', '.join(RUN_STATUSES)}."),
    ] = None,
    group: Annotated[str | None, typer.Option("--group", help="Only runs of this group.")] = None,
    limit: Annotated[int | None, typer.Option("--limit", help="Only the newest N runs.")] = None,
    db: DbOption = DEFAULT_DB,
) -> None:
    """List the stored runs, newest last."""
    if status is not None and status not in RUN_STATUSES:
        raise MddpgError(
            f"--status {status!r} is not a status; use one of {', '.join(RUN_STATUSES)}."
        )
    if limit is not None and not 1 <= limit <= 10**9:
        raise MddpgError(f"--limit must be between 1 and 1000000000, got {limit}.")
    rows = Store(db, create=False).runs(
        RunFilter(env_id=env, algo=algo, status=status, group=group, limit=limit)
    )
    table = Table(title=f"{len(rows)} run(s) in {db}")
    for column in (
        "id",
        "algo",
        "env",
        "seed",
        "agents",
        "status",
        "env steps",
        "episodes",
        "final eval",
        "best eval",
        "wall s",
        "name",
    ):
        table.add_column(column, justify="right" if column in ("id", "seed") else "left")
    for r in rows:
        table.add_row(
            str(r.id),
            r.algo,
            r.env_id,
            str(r.seed),
            str(r.agents),
            r.status,
            f"{r.env_steps}/{r.budget}",
            str(r.episodes),
            _num(r.final_return),
            _num(r.best_return),
            _num(r.wall_s, 0),
            r.name or "",
        )
    stdout_console().print(table)


def show(
    run_id: Annotated[int, typer.Argument(help="The run id (see `mddpg runs`).")],
    db: DbOption = DEFAULT_DB,
) -> None:
    """Show one run: status, final numbers, evaluations and its full config."""
    store = Store(db, create=False)
    run = store.get_run(run_id)
    out = stdout_console()
    summary = Table(title=f"run {run.id}: {run.algo} on {run.env_id}", show_header=False)
    for key, value in (
        ("status", run.status + (f" ({run.message})" if run.message else "")),
        ("name", run.name or "-"),
        ("group", run.group_name or "-"),
        ("seed", str(run.seed)),
        ("agents", str(run.agents)),
        ("device", run.device),
        ("host / pid", f"{run.host} / {run.pid}"),
        ("started", f"{run.started_at:%Y-%m-%d %H:%M:%S} UTC"),
        ("ended", "-" if run.ended_at is None else f"{run.ended_at:%Y-%m-%d %H:%M:%S} UTC"),
        ("env steps", f"{run.env_steps} of {run.budget}"),
        ("agent steps", str(run.agent_steps)),
        ("episodes", str(run.episodes)),
        ("final eval return", _num(run.final_return)),
        ("best eval return", _num(run.best_return)),
        ("wall time", f"{run.wall_s:.1f} s"),
        ("env steps/s", _num(run.env_steps / run.wall_s if run.wall_s else None, 0)),
    ):
        summary.add_row(key, value)
    out.print(summary)
    evals = store.evaluations(run_id)
    if evals:
        table = Table(title="evaluations")
        for column in ("env steps", "agent steps", "wall s", "mean", "std", "min", "max"):
            table.add_column(column, justify="right")
        for e in evals:
            table.add_row(
                str(e.env_steps),
                str(e.agent_steps),
                _num(e.wall_s),
                _num(e.mean_return),
                _num(e.std_return),
                _num(e.min_return),
                _num(e.max_return),
            )
        out.print(table)
    out.print("config " + json.dumps(run.config, sort_keys=True), soft_wrap=True, markup=False)
    out.print("versions " + json.dumps(run.versions, sort_keys=True), soft_wrap=True, markup=False)
