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


BACKFILL_HELP = (
    "Give runs trained before the database kept evaluation episodes (revision 3) their "
    "final evaluation's episodes: each finished run's stored final policy is played on "
    "its evaluation episodes (the same reset seeds), and the rows are marked with this "
    "CPU, since a re-simulated episode can differ from the one the run evaluated on "
    "another CPU. Runs that have episodes already are left as they are."
)


def backfill(db: DbOption = DEFAULT_DB) -> None:
    """Re-simulate the final evaluation of runs without evaluation episodes (BACKFILL_HELP)."""
    from mddpg_cli.backfill import backfill as fill
    from mddpg_cli.cost import cpu
    from mddpg_cli.store import Store

    done = fill(Store(db, create=False), cpu(), lambda line: typer.echo(line, err=True))
    typer.echo(
        f"backfilled {done.runs} run(s) of {db}: {done.episodes} evaluation episode(s) "
        f"simulated on {done.cpu}"
    )
