"""Options shared by several commands."""

from __future__ import annotations

import os
import sys
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from mddpg_cli.axes import CLOCKS
from mddpg_cli.config import Algo

DEFAULT_DB = "runs.db"
ALGOS = tuple(a.value for a in Algo)
ALGO_METAVAR = f"<{'|'.join(ALGOS)}>"  # the choices in --help, as Typer shows an enum's

DbOption = Annotated[
    str,
    typer.Option(
        "--db",
        envvar="MDDPG_DB",
        help="Run database: a file path (SQLite) or any SQLAlchemy URL, e.g. "
        "postgresql://user@host/db.",
    ),
]


# `train`, `compare` and `study run`: the runs' curves in TensorBoard as they train.
TENSORBOARD_HELP = (
    "Also write the runs' curves as TensorBoard event files into this directory as they "
    "train, one folder per run, [GROUP/]ENV/METHOD/seedSEED-runID (a resumed run "
    "continues its curve); `tensorboard --logdir` on the directory shows them."
)
TensorboardOption = Annotated[
    Path | None, typer.Option("--tensorboard", metavar="<dir>", help=TENSORBOARD_HELP)
]


def given(ctx: typer.Context, name: str) -> bool:
    """Whether option `name` was typed on the command line (not a default or envvar)."""
    source = ctx.get_parameter_source(name)
    return source is not None and source.name == "COMMANDLINE"


def beside_db(db: str, name: str) -> Path:
    """Where a file a command writes by default goes: beside the database file (in the
    working directory for a server URL), not wherever the command happens to run."""
    from mddpg_cli.database import database_url, sqlite_file

    file = sqlite_file(database_url(db))
    return (file.parent if file is not None else Path(".")) / name


def announce_figure(path: Path) -> None:
    """Say on stderr which figure file is about to be written, and if it replaces one."""
    if path.exists():
        typer.echo(f"replacing the existing figure {path}", err=True)
    else:
        typer.echo(f"writing figure {path}", err=True)


def stdout_console() -> Console:
    """Results go to stdout; when piped (scripts, tests), as wide as COLUMNS says, else
    wide enough to never truncate."""
    if sys.stdout.isatty():
        return Console()
    columns = os.environ.get("COLUMNS", "")
    return Console(width=int(columns) if columns.isdigit() and int(columns) > 0 else 200)


# Choosing stored runs (plot, export): by id, by group, or by env (and method).
RunIdsArgument = Annotated[list[int] | None, typer.Argument(help="Run ids (see `mddpg runs`).")]
GroupOption = Annotated[
    str | None,
    typer.Option("--group", help="Every run of this group (`mddpg groups` lists them)."),
]
EnvOption = Annotated[str | None, typer.Option("--env", help="Every run on this env id.")]
AlgoOption = Annotated[
    str | None,
    typer.Option("--algo", metavar=ALGO_METAVAR, help="With --env: only this method."),
]


XAxis = StrEnum("XAxis", {k: k for k in CLOCKS})  # type: ignore[misc]
