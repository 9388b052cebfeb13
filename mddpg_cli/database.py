"""The run database file and schema: URLs, checks of an SQLite file before SQLite touches
it, engines, the schema revision (refused unless current) and `mddpg db upgrade`.

SQLite by default (foreign keys on, WAL, a busy timeout, set by a connect listener on the
store's engine); any SQLAlchemy URL works. The schema is versioned by Alembic
(`mddpg_cli/migrations`): a new database is made by running every migration, an older one
is refused until `mddpg db upgrade` has migrated it (after a backup copy of an SQLite file).
Opening never creates a file unless asked (`create=True`: train, compare), and never writes
to a file that is not an SQLite database: it is checked before SQLite touches it. Every
engine is closed when the process exits, so SQLite removes a WAL file's `-wal` and `-shm`
companions behind a command that only read it.
"""

from __future__ import annotations

import atexit
import contextlib
import sqlite3
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

from sqlalchemy import create_engine, event, inspect, make_url, text
from sqlalchemy.engine import Connection, Engine
from sqlalchemy.exc import ArgumentError, DatabaseError, OperationalError, SQLAlchemyError
from sqlalchemy.pool import NullPool

from mddpg_cli import migrations
from mddpg_cli.errors import MddpgError

# The newest migration in mddpg_cli/migrations/versions (a test keeps the two equal).
SCHEMA_REVISION = "3"
SQLITE_HEADER = b"SQLite format 3\x00"


def database_url(target: str) -> str:
    """A path becomes an SQLite URL; anything with `://` is taken as a SQLAlchemy URL."""
    if "://" in target:
        return target
    if not target.strip():
        raise MddpgError("--db is empty; give a file path such as runs.db or a SQLAlchemy URL.")
    path = Path(target).expanduser()
    if path.is_dir():
        raise MddpgError(f"--db {target} is a directory; give a file path such as {path}/runs.db.")
    if not path.parent.exists():
        raise MddpgError(
            f"the directory of --db {target} does not exist; create {path.parent} first."
        )
    return f"sqlite:///{path.resolve()}"


def sqlite_file(url: str) -> Path | None:
    """The file behind an SQLite URL (also `sqlite:///file:PATH?uri=true`); None for a
    server or an in-memory database."""
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite" or not parsed.database:
        return None
    name = parsed.database
    if name.startswith("file:"):  # an SQLite URI filename
        name = name.removeprefix("file:").split("?")[0]
        name = name.removeprefix("//localhost").removeprefix("//")  # file:///abs -> /abs
        if parsed.query.get("mode") == "memory":
            return None
    return None if name == ":memory:" else Path(name).expanduser()


def open_database(target: str, *, create: bool, read_only: bool = False) -> tuple[str, Engine]:
    """The URL of `target` and an engine on it (SQLite: with our pragmas), its file and
    schema revision checked first; `create=True` makes a new database where none is,
    `create=False` refuses a missing file or an empty database. `read_only=True` (the
    dashboard): an existing database that the engine cannot write to at all."""
    if read_only and create:
        raise ValueError("a read-only database cannot be created")
    url, plain, file = _checked_engine(target, create=create, read_only=read_only)
    try:
        _prepare(plain, target, create)
    finally:
        plain.dispose()
    if read_only:
        engine = _engine(read_only_url(url, file), target)
        event.listen(engine, "connect", _read_only_session(engine.dialect.name))
    else:
        engine = _engine(url, target)
        if engine.dialect.name == "sqlite":
            event.listen(engine, "connect", _on_sqlite_connect)
    _OPEN.add(engine)
    return url, engine


def read_only_url(url: str, file: Path | None) -> str:
    """An SQLite file opened in SQLite's read-only mode (as a URI filename); a server's
    URL as it is (its sessions are made read-only on connect)."""
    if file is None:
        return url
    return f"sqlite:///file:{quote(str(file.resolve()))}?mode=ro&uri=true"


def remove_wal_companions(file: Path) -> bool:
    """Let SQLite remove the `-wal` and `-shm` files that read-only connections leave beside
    a WAL database, where the `-wal` holds nothing: one read, then the close, which as the
    last connection deletes them (with another connection open, SQLite keeps them, and a
    `-wal` with frames is left alone, so the database file is not written; a writer that
    adds frames in the moment between the check and the close has them checkpointed, as
    any reader's last close would). True if they are gone."""
    wal, shm = Path(f"{file}-wal"), Path(f"{file}-shm")
    if not wal.exists() or wal.stat().st_size > 0:
        return not wal.exists() and not shm.exists()
    con = sqlite3.connect(file)
    try:
        con.execute("PRAGMA schema_version").fetchone()
    finally:
        con.close()
    return not wal.exists() and not shm.exists()


def _read_only_session(dialect: str) -> Callable[[Any, Any], None]:
    """A connect listener that makes every connection refuse writes: SQLite's
    query_only (on top of the read-only file mode), a server's read-only sessions."""
    statements = {
        "sqlite": ["PRAGMA query_only=ON", "PRAGMA busy_timeout=30000"],
        "postgresql": ["SET SESSION CHARACTERISTICS AS TRANSACTION READ ONLY"],
        "mysql": ["SET SESSION TRANSACTION READ ONLY"],
        "mariadb": ["SET SESSION TRANSACTION READ ONLY"],
    }.get(dialect)
    if statements is None:
        raise MddpgError(
            f"cannot open a {dialect} database read-only; use SQLite, PostgreSQL or MySQL."
        )

    def on_connect(dbapi_connection: Any, _record: Any) -> None:
        cursor = dbapi_connection.cursor()
        for statement in statements:
            cursor.execute(statement)
        cursor.close()
        if dialect != "sqlite":
            dbapi_connection.commit()

    return on_connect


# Engines still open, closed at exit (a pooled SQLite connection left open at exit leaves
# the database's -wal and -shm files behind).
_OPEN: weakref.WeakSet[Engine] = weakref.WeakSet()


@atexit.register
def _close_all() -> None:
    for engine in list(_OPEN):
        engine.dispose()


def _engine(url: str, target: str, **options: Any) -> Engine:
    try:
        return create_engine(url, **options)
    except (ArgumentError, SQLAlchemyError, ImportError) as exc:
        raise MddpgError(
            f"cannot use --db {target}: {exc}; give a path or a valid SQLAlchemy URL."
        ) from None


def _on_sqlite_connect(dbapi_connection: Any, _record: Any) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA busy_timeout=30000")
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA synchronous=NORMAL")
    cursor.close()


def _prepare(plain: Engine, target: str, create: bool) -> None:
    """Check the revision; a database without tables gets every migration, if asked."""
    try:
        with plain.connect() as con:
            schema = _read_schema(con, target)
        if schema.revision is None and create:
            with plain.begin() as con:
                migrations.upgrade(con)
        elif schema.revision is None:
            raise MddpgError(
                f"--db {target} is an empty database without runs; check the path, "
                "or train into it first."
            )
        elif schema.revision != SCHEMA_REVISION:
            _refuse_revision(schema, target)
    except (DatabaseError, sqlite3.DatabaseError) as exc:  # OperationalError included
        raise _cannot_open(target, exc) from None


def _checked_engine(
    target: str, *, create: bool, read_only: bool = False
) -> tuple[str, Engine, Path | None]:
    """The URL, a plain engine and the SQLite file (if any) of `target`, checked (on a
    read-only URL with `read_only`)."""
    url = database_url(target)
    try:
        file = sqlite_file(url)
    except ArgumentError as exc:
        raise MddpgError(
            f"cannot use --db {target}: {exc}; give a path or a valid SQLAlchemy URL."
        ) from None
    if file is not None:
        _check_sqlite_file(file, target, create=create)
    plain = read_only_url(url, file) if read_only else url
    return url, _plain_engine(plain, target), file


def _check_sqlite_file(path: Path, target: str, *, create: bool) -> None:
    """Refuse, before SQLite can create or touch it, a missing file (unless `create`) and
    a file that is not an SQLite database (SQLite would turn it into one, or fail later)."""
    if not path.exists():
        if create:
            return
        raise MddpgError(
            f"no database at --db {target} (no such file); check the path with "
            f"`ls {path.parent}`; only `mddpg train` and `mddpg compare` create one."
        )
    if path.is_dir():
        raise MddpgError(f"--db {target} is a directory; give a file path such as {path}/runs.db.")
    if _open_here(path):
        return  # checked when it was opened; a handle of our own would drop SQLite's locks
    with open(path, "rb") as f:
        header = f.read(len(SQLITE_HEADER))
    if header and header != SQLITE_HEADER:  # an empty file is an empty SQLite database
        raise MddpgError(
            f"cannot open --db {target}: it is not an SQLite database and was left as it "
            "was; point --db at an mddpg database or a new file."
        )


def _open_here(path: Path) -> bool:
    """Whether an engine of this process is open on the SQLite file `path`. Its header is
    then not read by a file handle of our own: POSIX record locks belong to a process, so
    closing any handle on the file drops the locks SQLite's connections hold on it, and
    another process's last close would then checkpoint and delete a WAL that our
    connections still read from, taking the rows they had not checkpointed with it (a
    study with two envs in one database lost its second env's runs so)."""
    mine = path.resolve()
    for engine in list(_OPEN):
        file = sqlite_file(engine.url.render_as_string(hide_password=False))
        if file is not None and file.resolve() == mine:
            return True
    return False


def _plain_engine(url: str, target: str) -> Engine:
    """An engine without our pragmas and without a pool, to read the schema revision (the
    WAL pragma would rewrite a refused file's header) and to run migrations (a migration
    that rebuilds a table must not cascade deletes through foreign keys)."""
    engine = _engine(url, target, poolclass=NullPool)
    if engine.dialect.name == "sqlite":
        event.listen(engine, "connect", _sqlite_transactional)
        event.listen(engine, "begin", lambda con: con.exec_driver_sql("BEGIN"))
    return engine


def _sqlite_transactional(dbapi_connection: Any, _record: Any) -> None:
    # pysqlite runs DDL outside transactions; let SQLAlchemy's BEGIN cover migrations too.
    dbapi_connection.isolation_level = None


@dataclass(frozen=True)
class Schema:
    """Which schema revision a database has; None for a database without tables."""

    revision: str | None
    stamped: bool  # False: written by the first release (no alembic_version table yet)


def schema_of(target: str) -> Schema:
    """The schema revision of an existing database, read without writing anything."""
    _, engine, _ = _checked_engine(target, create=False)
    try:
        with engine.connect() as con:
            return _read_schema(con, target)
    except (DatabaseError, sqlite3.DatabaseError) as exc:
        raise _cannot_open(target, exc) from None
    finally:
        engine.dispose()


def _read_schema(con: Connection, target: str) -> Schema:
    tables = set(inspect(con).get_table_names())
    if not tables:
        return Schema(None, stamped=False)
    if "alembic_version" in tables:
        versions = list(con.execute(text("SELECT version_num FROM alembic_version")).scalars())
        if len(versions) == 1:
            return Schema(str(versions[0]), stamped=True)
        raise MddpgError(
            f"--db {target} records {len(versions)} schema revisions instead of one; "
            "its alembic_version table is damaged."
        )
    if {"meta", "runs"} <= tables:
        version = con.execute(text("SELECT value FROM meta WHERE key = 'schema_version'")).scalar()
        if version == "1":
            return Schema("1", stamped=False)
        raise MddpgError(
            f"{target} has schema version {version}, which no mddpg release wrote; "
            "use a new --db file."
        )
    raise MddpgError(
        f"--db {target} is a database of something else (tables: "
        f"{', '.join(sorted(tables)[:5])}); point --db at an mddpg database or a new file."
    )


def _refuse_revision(schema: Schema, target: str) -> None:
    """An open database must be at head: older ones are upgraded on request only."""
    if schema.revision is not None and not migrations.known(schema.revision):
        raise MddpgError(
            f"--db {target} has schema revision {schema.revision}, newer than this mddpg "
            f"knows (up to {SCHEMA_REVISION}); install a newer mddpg to read it."
        )
    raise MddpgError(
        f"--db {target} has schema revision {schema.revision} and this mddpg needs "
        f"{SCHEMA_REVISION}; run `mddpg db upgrade --db {target}` (it keeps a backup)."
    )


def damaged(exc: BaseException) -> str | None:
    """SQLite's words where `exc` (or what caused it) says the database file is damaged
    (SQLITE_CORRUPT: a damaged page; SQLITE_NOTADB: a damaged header), else None."""
    import sqlite3

    seen: BaseException | None = exc
    while seen is not None:
        orig = getattr(seen, "orig", seen)
        if getattr(orig, "sqlite_errorcode", None) in (
            sqlite3.SQLITE_CORRUPT,
            sqlite3.SQLITE_NOTADB,
        ):
            return str(orig).splitlines()[0]
        seen = seen.__cause__ or seen.__context__
    return None


def recover_hint(file: str) -> str:
    """What to do with a damaged SQLite file."""
    return (
        f"`sqlite3 {file} 'pragma integrity_check'` shows the damage, `sqlite3 {file} "
        ".recover | sqlite3 recovered.db` saves what is readable (then --db recovered.db); "
        "or restore a copy"
    )


def _cannot_open(target: str, exc: BaseException) -> MddpgError:
    reason = damaged(exc)
    if reason is not None:
        return MddpgError(f"--db {target} is damaged (SQLite: {reason}); {recover_hint(target)}.")
    if isinstance(exc, OperationalError):
        return MddpgError(f"cannot open --db {target} ({_short(exc)}).")
    return MddpgError(
        f"cannot open --db {target} as a run database ({_short(exc)}); "
        "point --db at an mddpg database or a new file."
    )


@dataclass(frozen=True)
class Upgrade:
    before: str
    after: str
    backup: Path | None  # the copy of an SQLite file made first


def upgrade_database(target: str) -> Upgrade:
    """Migrate an existing database to this mddpg's revision, in one transaction; an
    SQLite file is copied beside itself first."""
    _, engine, file = _checked_engine(target, create=False)
    try:
        with engine.connect() as con:
            schema = _read_schema(con, target)
        if schema.revision is None:
            raise MddpgError(
                f"--db {target} has no mddpg tables, so nothing to upgrade; check the path."
            )
        if schema.revision == SCHEMA_REVISION:
            return Upgrade(schema.revision, schema.revision, None)
        if not migrations.known(schema.revision):
            _refuse_revision(schema, target)
        backup = _backup(file, schema.revision) if file is not None else None
        try:
            with engine.begin() as con:
                migrations.upgrade(con, stamp=None if schema.stamped else schema.revision)
        except (SQLAlchemyError, sqlite3.Error) as exc:
            kept = f"; a copy from before is {backup}" if backup is not None else ""
            raise MddpgError(
                f"upgrading --db {target} failed ({_short(exc)}); it was left at revision "
                f"{schema.revision}{kept}."
            ) from None
    except (DatabaseError, sqlite3.DatabaseError) as exc:
        raise _cannot_open(target, exc) from None
    finally:
        engine.dispose()
    return Upgrade(schema.revision, SCHEMA_REVISION, backup)


def _backup(file: Path, revision: str) -> Path:
    """A consistent copy (SQLite's backup API, which also takes what is still in the WAL)."""
    copy = file.with_name(f"{file.name}.rev{revision}-{time.strftime('%Y%m%d-%H%M%S')}.bak")
    source = sqlite3.connect(file)
    try:
        destination = sqlite3.connect(copy)
        with contextlib.closing(destination):
            source.backup(destination)
    finally:
        source.close()
    return copy


def _short(exc: BaseException) -> str:
    text = str(getattr(exc, "orig", exc) or exc)
    return text.splitlines()[0] if text else type(exc).__name__
