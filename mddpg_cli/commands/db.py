"""`mddpg db`: the run database's schema revision, and upgrading an older database."""

from __future__ import annotations

import typer

from mddpg_cli.commands.options import DEFAULT_DB, DbOption
from mddpg_cli.database import SCHEMA_REVISION, schema_of, upgrade_database

HELP = (
    "The run database's schema: which revision it has, and upgrading one written by an "
    f"older mddpg to revision {SCHEMA_REVISION}."
)


def current(db: DbOption = DEFAULT_DB) -> None:
    """Print the database's schema revision (it writes nothing)."""
    schema = schema_of(db)
    if schema.revision is None:
        typer.echo("none")
        typer.echo(f"{db} has no mddpg tables yet; `mddpg train` creates them.", err=True)
        return
    typer.echo(schema.revision)
    if schema.revision != SCHEMA_REVISION:
        typer.echo(
            f"this mddpg uses revision {SCHEMA_REVISION}; `mddpg db upgrade --db {db}` "
            "migrates the database.",
            err=True,
        )


UPGRADE_HELP = (
    "Migrate a database written by an older mddpg to this one's schema revision, in one "
    "transaction. An SQLite file is first copied beside itself (DB.revN-DATE-TIME.bak); "
    "back a server database up yourself (e.g. pg_dump) before upgrading it."
)


def upgrade(db: DbOption = DEFAULT_DB) -> None:
    """Migrate an older database to this mddpg's schema revision (see UPGRADE_HELP)."""
    done = upgrade_database(db)
    if done.before == done.after:
        typer.echo(f"{db} is already at revision {done.after}; nothing to do.")
        return
    if done.backup is not None:
        typer.echo(f"backup of revision {done.before}: {done.backup}", err=True)
    typer.echo(f"upgraded {db} from revision {done.before} to {done.after}")
