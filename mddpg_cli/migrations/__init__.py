"""The run database's schema history: Alembic migrations shipped inside the package.

Revision 1 is the schema of the first release, whose databases have a `meta` row
`schema_version = 1` and no `alembic_version` table; they are stamped as revision 1
before they are upgraded. Every later schema change is one script in `versions/`.
Alembic runs from code (no alembic.ini): the script folder is this package.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from alembic.config import Config
    from sqlalchemy.engine import Connection

BASELINE = "1"


def _config(connection: Connection | None = None) -> Config:
    from alembic.config import Config

    config = Config()
    config.set_main_option("script_location", "mddpg_cli:migrations")
    config.attributes["connection"] = connection
    return config


def head() -> str:
    """The newest revision this package ships."""
    from alembic.script import ScriptDirectory

    revision = ScriptDirectory.from_config(_config()).get_current_head()
    assert revision is not None  # the baseline always exists
    return revision


def known(revision: str) -> bool:
    """Whether `revision` is one of ours (else a newer mddpg wrote the database)."""
    from alembic.script import ScriptDirectory
    from alembic.util import CommandError

    try:
        return ScriptDirectory.from_config(_config()).get_revision(revision) is not None
    except CommandError:
        return False


def upgrade(connection: Connection, *, stamp: str | None = None, to: str = "head") -> None:
    """Migrate (to head) inside the caller's transaction; `stamp` first records the revision
    of a database that has no `alembic_version` table yet (one of the first release)."""
    from alembic import command

    config = _config(connection)
    if stamp is not None:
        command.stamp(config, stamp)
    command.upgrade(config, to)
