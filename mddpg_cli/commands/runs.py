"""`mddpg runs` (list and filter stored runs), `mddpg groups` and `mddpg show RUN_ID`."""

from __future__ import annotations

import json
import textwrap
from collections import Counter
from typing import Annotated, Any

import typer
from rich.table import Table

from mddpg_cli.commands.formats import FormatOption, OutputFormat, number, print_records
from mddpg_cli.commands.options import ALGO_METAVAR, ALGOS, DEFAULT_DB, DbOption, stdout_console
from mddpg_cli.errors import MddpgError
from mddpg_cli.models import RUN_STATUSES, RunRow
from mddpg_cli.store import RunFilter, Store
from mddpg_cli.tables import Column, fitted_table

# The fields of a run in JSON and CSV: every column of the runs table, named as in the
# database (and in `mddpg export`), `id` as run_id; config and versions are objects (JSON
# text in CSV).
RUN_FIELDS = [
    "run_id",
    "name",
    "group_name",
    "algo",
    "env_id",
    "seed",
    "agents",
    "status",
    "message",
    "env_steps",
    "budget",
    "agent_steps",
    "episodes",
    "final_return",
    "best_return",
    "wall_s",
    "device",
    "host",
    "pid",
    "pid_start",
    "pack",
    "checkpoint_path",
    "checkpoint_env_steps",
    "started_at",
    "ended_at",
    "config",
    "versions",
]

EVAL_FIELDS = [
    "env_steps",
    "agent_steps",
    "wall_s",
    "mean_return",
    "std_return",
    "min_return",
    "max_return",
    "episodes",
]


def run_record(r: RunRow) -> dict[str, Any]:
    record = {f: getattr(r, f) for f in RUN_FIELDS if f != "run_id"}
    for when in ("started_at", "ended_at"):
        record[when] = None if record[when] is None else record[when].isoformat()
    return {"run_id": r.id, **record}


def _steps(r: RunRow) -> str:
    return str(r.budget) if r.env_steps == r.budget else f"{r.env_steps}/{r.budget}"


def runs(
    env: Annotated[str | None, typer.Option("--env", help="Only runs on this env id.")] = None,
    algo: Annotated[
        str | None,
        typer.Option("--algo", metavar=ALGO_METAVAR, help="Only runs of this method."),
    ] = None,
    status: Annotated[
        str | None,
        typer.Option(
            "--status", metavar=f"<{'|'.join(RUN_STATUSES)}>", help="Only runs with this status."
        ),
    ] = None,
    group: Annotated[
        str | None,
        typer.Option("--group", help="Only runs of this group (`mddpg groups` lists them)."),
    ] = None,
    limit: Annotated[int | None, typer.Option("--limit", help="Only the newest N runs.")] = None,
    fmt: FormatOption = OutputFormat.table,
    db: DbOption = DEFAULT_DB,
) -> None:
    """List the stored runs, newest last."""
    if status is not None and status not in RUN_STATUSES:
        raise MddpgError(
            f"--status {status!r} is not a status; use one of {', '.join(RUN_STATUSES)}."
        )
    if algo is not None and algo not in ALGOS:
        raise MddpgError(f"--algo {algo!r} is not a method; use ddpg, ddpg-param or multi.")
    if limit is not None and not 1 <= limit <= 10**9:
        raise MddpgError(f"--limit must be between 1 and 1000000000, got {limit}.")
    rows = Store(db, create=False).runs(
        RunFilter(env_id=env, algo=algo, status=status, group=group, limit=limit)
    )
    if fmt is not OutputFormat.table:
        print_records([run_record(r) for r in rows], fmt, RUN_FIELDS)
        return
    out = stdout_console()
    groups = {r.group_name for r in rows}
    title = f"{len(rows)} run(s) in {db}"
    columns = [
        Column("id", [str(r.id) for r in rows], justify="right"),
        Column("algo", [r.algo for r in rows]),
        Column("env", [r.env_id for r in rows]),
        Column("seed", [str(r.seed) for r in rows], justify="right"),
        Column("status", [r.status for r in rows]),
        Column("final eval", [number(r.final_return) for r in rows], 1, "right"),
        Column("env steps", [_steps(r) for r in rows], 3, "right"),
    ]
    if len(groups) == 1 and None not in groups:  # one group for all: say it once, above
        title = f"{len(rows)} run(s) of group {groups.pop()} in {db}"
    elif groups - {None}:
        columns.insert(5, Column("group", [r.group_name or "" for r in rows], 2))
    if any(r.name for r in rows):
        columns.append(Column("name", [r.name or "" for r in rows], 4))
    columns += [
        Column("best eval", [number(r.best_return) for r in rows], 5, "right"),
        Column("episodes", [str(r.episodes) for r in rows], 6, "right"),
        Column("seconds", [number(r.wall_s, 0) for r in rows], 7, "right"),
    ]
    default_agents = {"multi": 3}
    if any(r.agents != default_agents.get(r.algo, 1) for r in rows):
        columns.insert(2, Column("agents", [str(r.agents) for r in rows], 8, "right"))
    out.print(fitted_table(out, title, columns))


def groups(
    fmt: FormatOption = OutputFormat.table,
    db: DbOption = DEFAULT_DB,
) -> None:
    """List the groups (of `mddpg compare`) with their runs, envs and methods."""
    by_group: dict[str, list[RunRow]] = {}
    for r in Store(db, create=False).runs():
        if r.group_name is not None:
            by_group.setdefault(r.group_name, []).append(r)
    records: list[dict[str, Any]] = [
        {
            "group_name": name,
            "runs": len(members),
            "finished": sum(r.status == "finished" for r in members),
            "statuses": dict(Counter(r.status for r in members)),
            "envs": sorted({r.env_id for r in members}),
            "algos": sorted({r.algo for r in members}),
            "seeds": len({r.seed for r in members}),
        }
        for name, members in sorted(by_group.items())
    ]
    if fmt is not OutputFormat.table:
        print_records(records, fmt, list(records[0]) if records else ["group_name", "runs"])
        return
    out = stdout_console()
    columns = [
        Column("group", [g["group_name"] for g in records]),
        Column("runs", [str(g["runs"]) for g in records], justify="right"),
        Column("finished", [str(g["finished"]) for g in records], justify="right"),
        Column("seeds", [str(g["seeds"]) for g in records], 1, "right"),
        Column("methods", [", ".join(g["algos"]) for g in records], 2),
        Column("envs", [", ".join(g["envs"]) for g in records], 3),
    ]
    out.print(fitted_table(out, f"{len(records)} group(s) in {db}", columns))


def show(
    run_id: Annotated[int, typer.Argument(help="The run id (see `mddpg runs`).")],
    fmt: FormatOption = OutputFormat.table,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Show one run: status, final numbers, evaluations and its full config.

    JSON holds all of it; CSV is the run's one row with its config (its evaluations:
    `mddpg export RUN_ID --table evals --out -`).
    """
    store = Store(db, create=False)
    run = store.get_run(run_id)
    evals = store.evaluations(run_id)
    record = run_record(run)
    if fmt is OutputFormat.csv:
        print_records([record], fmt, list(record))
        return
    if fmt is OutputFormat.json:
        record["evaluations"] = [{f: getattr(e, f) for f in EVAL_FIELDS} for e in evals]
        typer.echo(json.dumps(record, indent=2))
        return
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
        ("final eval return", number(run.final_return)),
        ("best eval return", number(run.best_return)),
        ("wall time", f"{run.wall_s:.1f} s"),
        ("env steps/s", number(run.env_steps / run.wall_s if run.wall_s else None, 0)),
    ):
        summary.add_row(key, value)
    out.print(summary)
    if evals:
        table = Table(title="evaluations")
        for column in ("env steps", "agent steps", "wall s", "mean", "std", "min", "max"):
            table.add_column(column, justify="right")
        for e in evals:
            table.add_row(
                str(e.env_steps),
                str(e.agent_steps),
                number(e.wall_s),
                number(e.mean_return),
                number(e.std_return),
                number(e.min_return),
                number(e.max_return),
            )
        out.print(table)
    # key=value pairs wrapped to the terminal (`--format json` has them for a script)
    for title, values in (("config", run.config), ("versions", run.versions)):
        pairs = " ".join(f"{k}={json.dumps(v)}" for k, v in sorted(values.items()))
        text = textwrap.fill(f"{title}: {pairs}", width=out.width, subsequent_indent="  ")
        out.print(text, markup=False, highlight=False, soft_wrap=True)
