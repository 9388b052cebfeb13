"""The run store: SQLAlchemy 2.0 models and the metrics sink that writes them.

SQLite by default (foreign keys on, WAL, a busy timeout, set by a connect
listener on our engine); any SQLAlchemy URL works. Writes are batched: one short
transaction per episode (its row and its per-agent rows), per evaluation and
per stored policy; never one per environment step.

The schema is versioned by Alembic (`mddpg_cli/migrations`): a new database is
made by running every migration, an older one is refused until `mddpg db
upgrade` has migrated it (after a backup copy of an SQLite file). Opening never
creates a file unless asked (`create=True`: train, compare), and never writes to
a file that is not an SQLite database: it is checked before SQLite touches it.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import socket
import sqlite3
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    ForeignKeyConstraint,
    Integer,
    LargeBinary,
    String,
    create_engine,
    delete,
    event,
    inspect,
    make_url,
    select,
    text,
)
from sqlalchemy.engine import Connection, Engine
from sqlalchemy.exc import ArgumentError, DatabaseError, OperationalError, SQLAlchemyError
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker
from sqlalchemy.pool import NullPool

from mddpg_cli import migrations
from mddpg_cli.errors import MddpgError
from mddpg_cli.records import EpisodeRecord, EvalRecord, PolicySnapshot

if TYPE_CHECKING:
    import pandas as pd

# The newest migration in mddpg_cli/migrations/versions (a test keeps the two equal).
SCHEMA_REVISION = "2"
SQLITE_HEADER = b"SQLite format 3\x00"
RUN_STATUSES = ("running", "finished", "interrupted", "failed", "diverged", "pruned")


class Base(DeclarativeBase):
    pass


class Meta(Base):
    __tablename__ = "meta"
    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(String(256))


class RunRow(Base):
    __tablename__ = "runs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str | None] = mapped_column(String(200))
    group_name: Mapped[str | None] = mapped_column(String(200), index=True)
    algo: Mapped[str] = mapped_column(String(32), index=True)
    env_id: Mapped[str] = mapped_column(String(200), index=True)
    seed: Mapped[int] = mapped_column(Integer)
    agents: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16), index=True)
    message: Mapped[str | None] = mapped_column(String(2000))
    config: Mapped[dict[str, Any]] = mapped_column(JSON)
    versions: Mapped[dict[str, str]] = mapped_column(JSON)
    device: Mapped[str] = mapped_column(String(32))
    host: Mapped[str] = mapped_column(String(200))
    pid: Mapped[int] = mapped_column(Integer)
    pid_start: Mapped[int | None] = mapped_column(BigInteger)  # to tell a reused pid apart
    checkpoint_path: Mapped[str | None] = mapped_column(String(1000))
    checkpoint_env_steps: Mapped[int | None] = mapped_column(Integer)
    started_at: Mapped[datetime] = mapped_column(DateTime)
    ended_at: Mapped[datetime | None] = mapped_column(DateTime)
    budget: Mapped[int] = mapped_column(Integer)
    env_steps: Mapped[int] = mapped_column(Integer, default=0)
    agent_steps: Mapped[int] = mapped_column(Integer, default=0)
    episodes: Mapped[int] = mapped_column(Integer, default=0)
    wall_s: Mapped[float] = mapped_column(Float, default=0.0)
    final_return: Mapped[float | None] = mapped_column(Float)
    best_return: Mapped[float | None] = mapped_column(Float)
    pack: Mapped[str | None] = mapped_column(String(64), default=None)  # runs trained together


class Episode(Base):
    __tablename__ = "episodes"
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True)
    index: Mapped[int] = mapped_column("idx", Integer, primary_key=True)
    env_steps: Mapped[int] = mapped_column(Integer)
    agent_steps: Mapped[int] = mapped_column(Integer)
    wall_s: Mapped[float] = mapped_column(Float)
    selected_agent: Mapped[int] = mapped_column(Integer)
    episode_return: Mapped[float] = mapped_column(Float)  # the selected agent's
    length: Mapped[int] = mapped_column(Integer)
    sigma: Mapped[float | None] = mapped_column(Float)
    distance: Mapped[float | None] = mapped_column(Float)
    critic_loss: Mapped[float | None] = mapped_column(Float)
    actor_loss: Mapped[float | None] = mapped_column(Float)
    # True: ran to its end; False: the budget cut it off; None: not recorded (revision 1).
    complete: Mapped[bool | None] = mapped_column(Boolean, default=None)


class AgentEpisode(Base):
    __tablename__ = "agent_episodes"
    __table_args__ = (
        ForeignKeyConstraint(
            ["run_id", "episode"], ["episodes.run_id", "episodes.idx"], ondelete="CASCADE"
        ),
    )
    run_id: Mapped[int] = mapped_column(Integer, primary_key=True)
    episode: Mapped[int] = mapped_column(Integer, primary_key=True)
    agent: Mapped[int] = mapped_column(Integer, primary_key=True)
    episode_return: Mapped[float] = mapped_column(Float)
    length: Mapped[int] = mapped_column(Integer)


class Evaluation(Base):
    __tablename__ = "evaluations"
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True)
    index: Mapped[int] = mapped_column("idx", Integer, primary_key=True)
    env_steps: Mapped[int] = mapped_column(Integer)
    agent_steps: Mapped[int] = mapped_column(Integer)
    wall_s: Mapped[float] = mapped_column(Float)
    mean_return: Mapped[float] = mapped_column(Float)
    std_return: Mapped[float] = mapped_column(Float)
    min_return: Mapped[float] = mapped_column(Float)
    max_return: Mapped[float] = mapped_column(Float)
    episodes: Mapped[int] = mapped_column(Integer)


class Policy(Base):
    """An unperturbed actor, stored as raw float32 with its layout (no pickle)."""

    __tablename__ = "policies"
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True)
    kind: Mapped[str] = mapped_column(String(16), primary_key=True)  # final | best
    env_steps: Mapped[int] = mapped_column(Integer)
    eval_return: Mapped[float | None] = mapped_column(Float)
    layout: Mapped[dict[str, Any]] = mapped_column(JSON)
    params: Mapped[bytes] = mapped_column(LargeBinary)

    def array(self) -> np.ndarray:
        return np.frombuffer(self.params, dtype=np.float32).copy()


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


def _on_sqlite_connect(dbapi_connection: Any, _record: Any) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA busy_timeout=30000")
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA synchronous=NORMAL")
    cursor.close()


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in ("mddpg", "torch", "numpy", "gymnasium", "mujoco", "sqlalchemy"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "unknown"
    return versions


def process_start(pid: int) -> int | None:
    """When process `pid` started (clock ticks since boot, Linux), or None if unknown."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[19])


def process_alive(pid: int, started: int | None) -> bool:
    """Whether the process that wrote a run still runs (a reused pid does not count)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    if _process_state(pid) in ("Z", "X"):  # a zombie: killed, not yet reaped by its parent
        return False
    now = process_start(pid)
    return started is None or now is None or now == started


def _process_state(pid: int) -> str | None:
    """The state letter of /proc/PID/stat (R, S, Z, ...), or None if unknown."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return None


def _now() -> datetime:
    return datetime.now(UTC).replace(tzinfo=None)


@dataclass(frozen=True)
class RunFilter:
    env_id: str | None = None
    algo: str | None = None
    status: str | None = None
    group: str | None = None
    limit: int | None = None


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
    with open(path, "rb") as f:
        header = f.read(len(SQLITE_HEADER))
    if header and header != SQLITE_HEADER:  # an empty file is an empty SQLite database
        raise MddpgError(
            f"cannot open --db {target}: it is not an SQLite database and was left as it "
            "was; point --db at an mddpg database or a new file."
        )


def _sqlite_transactional(dbapi_connection: Any, _record: Any) -> None:
    # pysqlite runs DDL outside transactions; let SQLAlchemy's BEGIN cover migrations too.
    dbapi_connection.isolation_level = None


def _plain_engine(url: str, target: str) -> Engine:
    """An engine without our pragmas and without a pool, to read the schema revision (the
    WAL pragma would rewrite a refused file's header) and to run migrations (a migration
    that rebuilds a table must not cascade deletes through foreign keys)."""
    try:
        engine = create_engine(url, poolclass=NullPool)
    except (ArgumentError, SQLAlchemyError, ImportError) as exc:
        raise MddpgError(
            f"cannot use --db {target}: {exc}; give a path or a valid SQLAlchemy URL."
        ) from None
    if engine.dialect.name == "sqlite":
        event.listen(engine, "connect", _sqlite_transactional)
        event.listen(engine, "begin", lambda con: con.exec_driver_sql("BEGIN"))
    return engine


@dataclass(frozen=True)
class Schema:
    """Which schema revision a database has; None for a database without tables."""

    revision: str | None
    stamped: bool  # False: written by the first release (no alembic_version table yet)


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


def _cannot_open(target: str, exc: BaseException) -> MddpgError:
    if isinstance(exc, OperationalError):
        return MddpgError(f"cannot open --db {target} ({_short(exc)}).")
    return MddpgError(
        f"cannot open --db {target} as a run database ({_short(exc)}); "
        "point --db at an mddpg database or a new file."
    )


def _checked_engine(target: str, *, create: bool) -> tuple[str, Engine, Path | None]:
    """The URL, a plain engine and the SQLite file (if any) of `target`, checked."""
    url = database_url(target)
    try:
        file = sqlite_file(url)
    except ArgumentError as exc:
        raise MddpgError(
            f"cannot use --db {target}: {exc}; give a path or a valid SQLAlchemy URL."
        ) from None
    if file is not None:
        _check_sqlite_file(file, target, create=create)
    return url, _plain_engine(url, target), file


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


class Store:
    """Opens a run database at this mddpg's schema revision.

    `create=True` (train, compare) makes a new database where none is; `create=False`
    (every command that only reads) refuses a missing file or an empty database.
    """

    def __init__(self, target: str, *, create: bool = True) -> None:
        self.target = target
        self.url, plain, _ = _checked_engine(target, create=create)
        try:
            self._prepare(plain, create)
        finally:
            plain.dispose()
        try:
            self.engine: Engine = create_engine(self.url)
        except (ArgumentError, SQLAlchemyError, ImportError) as exc:
            raise MddpgError(
                f"cannot use --db {target}: {exc}; give a path or a valid SQLAlchemy URL."
            ) from None
        if self.engine.dialect.name == "sqlite":
            event.listen(self.engine, "connect", _on_sqlite_connect)
        self.sessions = sessionmaker(self.engine, expire_on_commit=False)
        self._episodes: list[tuple[int, EpisodeRecord]] = []  # queued by the run sinks
        self._flushed = time.monotonic()
        with contextlib.suppress(OperationalError):  # a read-only file can still be read
            self.mark_gone_runs()

    def _prepare(self, plain: Engine, create: bool) -> None:
        """Check the revision; a database without tables gets every migration, if asked."""
        try:
            with plain.connect() as con:
                schema = _read_schema(con, self.target)
            if schema.revision is None and create:
                with plain.begin() as con:
                    migrations.upgrade(con)
            elif schema.revision is None:
                raise MddpgError(
                    f"--db {self.target} is an empty database without runs; check the path, "
                    "or train into it first."
                )
            elif schema.revision != SCHEMA_REVISION:
                _refuse_revision(schema, self.target)
        except (DatabaseError, sqlite3.DatabaseError) as exc:  # OperationalError included
            raise _cannot_open(self.target, exc) from None

    def session(self) -> Session:
        return self.sessions()

    # --------------------------------------------------------------- writing
    def create_run(
        self,
        config: dict[str, Any],
        *,
        device: str,
        name: str | None = None,
        group: str | None = None,
        pack: str | None = None,
    ) -> int:
        run = RunRow(
            name=name,
            group_name=group,
            pack=pack,
            algo=config["algo"],
            env_id=config["env"],
            seed=config["seed"],
            agents=config["agents"],
            status="running",
            config=config,
            versions=package_versions(),
            device=device,
            host=socket.gethostname(),
            pid=os.getpid(),
            pid_start=process_start(os.getpid()),
            started_at=_now(),
            budget=config["steps"],
            env_steps=0,
            agent_steps=0,
            episodes=0,
            wall_s=0.0,
        )
        with self.sessions.begin() as session:
            session.add(run)
        return run.id

    def queue_episode(self, run_id: int, record: EpisodeRecord) -> None:
        self._episodes.append((run_id, record))
        if time.monotonic() - self._flushed >= EPISODE_FLUSH_S:
            self.flush_episodes()

    def flush_episodes(self) -> None:
        """Write every queued episode (with its per-agent rows) in one transaction."""
        self._flushed = time.monotonic()
        if not self._episodes:
            return
        queued, self._episodes = self._episodes, []
        with self.sessions.begin() as session:
            session.add_all(
                Episode(
                    run_id=run_id,
                    index=r.index,
                    env_steps=r.env_steps,
                    agent_steps=r.agent_steps,
                    wall_s=r.wall_s,
                    selected_agent=r.selected_agent,
                    episode_return=r.returns[r.selected_agent],
                    length=r.lengths[r.selected_agent],
                    sigma=r.sigma,
                    distance=r.distance,
                    critic_loss=r.critic_loss,
                    actor_loss=r.actor_loss,
                    complete=r.complete,
                )
                for run_id, r in queued
            )
            session.flush()
            session.add_all(
                AgentEpisode(
                    run_id=run_id, episode=r.index, agent=i, episode_return=ret, length=length
                )
                for run_id, r in queued
                for i, (ret, length) in enumerate(zip(r.returns, r.lengths, strict=True))
            )
            last = {run_id: r for run_id, r in queued}  # each run's newest episode
            for run_id, r in last.items():
                run = session.get_one(RunRow, run_id)
                run.env_steps = r.env_steps
                run.agent_steps = r.agent_steps
                run.episodes = r.index + 1
                run.wall_s = r.wall_s

    def finish_run(self, run_id: int, status: str, message: str | None = None) -> None:
        with self.sessions.begin() as session:
            run = session.get(RunRow, run_id)
            if run is None:
                return
            run.status = status
            run.message = message
            run.ended_at = _now()

    def sink(self, run_id: int) -> RunSink:
        return RunSink(self, run_id)

    # ------------------------------------------------------ crashes, resume
    def mark_gone_runs(self) -> list[int]:
        """Runs of this host left `running` by a process that is gone become `interrupted`."""
        host = socket.gethostname()
        with self.sessions.begin() as session:
            stale = [
                run
                for run in session.scalars(
                    select(RunRow).where(RunRow.status == "running", RunRow.host == host)
                )
                if not process_alive(run.pid, run.pid_start)
            ]
            for run in stale:
                run.status = "interrupted"
                run.message = f"its process (pid {run.pid}) ended without finishing the run"
                run.ended_at = _now()
            return [run.id for run in stale]

    def checkpoint_dir(self, run_id: int) -> Path:
        """`<db file>.checkpoints/run-N` beside an SQLite file; `./mddpg-checkpoints/...` else."""
        if self.engine.dialect.name == "sqlite" and self.engine.url.database:
            db_file = Path(self.engine.url.database)
            return db_file.with_name(db_file.name + ".checkpoints") / f"run-{run_id}"
        name = self.engine.url.database or "db"
        return Path("mddpg-checkpoints").resolve() / f"{name}-run-{run_id}"

    def save_checkpoint(self, run_id: int, state: dict[str, Any]) -> Path:
        """Write atomically (temp file, then rename) and record the path in the run."""
        import torch

        folder = self.checkpoint_dir(run_id)
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / "checkpoint.pt"
        temp = folder / "checkpoint.pt.tmp"
        torch.save(state, temp)
        with open(temp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(temp, path)
        with self.sessions.begin() as session:
            run = session.get_one(RunRow, run_id)
            run.checkpoint_path = str(path)
            run.checkpoint_env_steps = int(state["counters"]["env_steps"])
        return path

    def load_checkpoint(self, run: RunRow) -> dict[str, Any] | None:
        import torch

        if run.checkpoint_path is None:
            return None
        path = Path(run.checkpoint_path)
        if not path.exists():
            raise MddpgError(
                f"run {run.id}'s checkpoint {path} is missing; it cannot be "
                "resumed (start a new run)."
            )
        try:
            state: dict[str, Any] = torch.load(path, weights_only=True)
        except Exception as exc:
            raise MddpgError(
                f"run {run.id}'s checkpoint {path} cannot be read ({exc}); start a new run."
            ) from None
        return state

    def remove_checkpoint(self, run_id: int) -> None:
        folder = self.checkpoint_dir(run_id)
        for name in ("checkpoint.pt", "checkpoint.pt.tmp"):
            (folder / name).unlink(missing_ok=True)
        with contextlib.suppress(OSError):
            folder.rmdir()
        with self.sessions.begin() as session:
            session.get_one(RunRow, run_id).checkpoint_path = None

    def set_budget(self, run_id: int, config: dict[str, Any]) -> None:
        """A run continued to a larger budget: its stored config and budget say so."""
        with self.sessions.begin() as session:
            run = session.get_one(RunRow, run_id)
            run.config, run.budget = config, config["steps"]

    def rewind(
        self, run_id: int, counters: dict[str, Any] | None, best: PolicySnapshot | None
    ) -> None:
        """Drop what a run wrote after its checkpoint (or everything, without one), so a
        resumed run rewrites it exactly; the run is `running` again, in this process."""
        episodes = counters["episodes"] if counters else 0
        evals = counters["evals"] if counters else 0
        history = counters["eval_history"] if counters else []
        with self.sessions.begin() as session:
            session.execute(
                delete(AgentEpisode).where(
                    AgentEpisode.run_id == run_id, AgentEpisode.episode >= episodes
                )
            )
            session.execute(
                delete(Episode).where(Episode.run_id == run_id, Episode.index >= episodes)
            )
            session.execute(
                delete(Evaluation).where(Evaluation.run_id == run_id, Evaluation.index >= evals)
            )
            session.execute(delete(Policy).where(Policy.run_id == run_id))
            run = session.get_one(RunRow, run_id)
            run.status, run.message, run.ended_at = "running", None, None
            run.pid, run.pid_start, run.host = (
                os.getpid(),
                process_start(os.getpid()),
                socket.gethostname(),
            )
            run.env_steps = counters["env_steps"] if counters else 0
            run.agent_steps = counters["agent_steps"] if counters else 0
            run.episodes = episodes
            run.final_return = history[-1] if history else None
            run.best_return = max(history) if history else None
        if best is not None:
            self.sink(run_id).policy(best)

    # --------------------------------------------------------------- reading
    def get_run(self, run_id: int) -> RunRow:
        run = None
        if 0 < run_id < 2**63:  # anything else cannot be an id (and overflows SQL integers)
            with self.session() as session:
                run = session.get(RunRow, run_id)
        if run is None:
            raise MddpgError(f"no run with id {run_id} in {self.target}; `mddpg runs` lists them.")
        return run

    def runs(self, where: RunFilter | None = None) -> list[RunRow]:
        f = where or RunFilter()
        query = select(RunRow).order_by(RunRow.id)
        if f.env_id:
            query = query.where(RunRow.env_id == f.env_id)
        if f.algo:
            query = query.where(RunRow.algo == f.algo)
        if f.status:
            query = query.where(RunRow.status == f.status)
        if f.group:
            query = query.where(RunRow.group_name == f.group)
        if f.limit:
            query = query.order_by(None).order_by(RunRow.id.desc()).limit(f.limit)
        with self.session() as session:
            rows = list(session.scalars(query))
        return sorted(rows, key=lambda r: r.id)

    def episodes(self, run_id: int) -> list[Episode]:
        with self.session() as session:
            return list(
                session.scalars(
                    select(Episode).where(Episode.run_id == run_id).order_by(Episode.index)
                )
            )

    def agent_episodes(self, run_id: int) -> list[AgentEpisode]:
        with self.session() as session:
            return list(
                session.scalars(
                    select(AgentEpisode)
                    .where(AgentEpisode.run_id == run_id)
                    .order_by(AgentEpisode.episode, AgentEpisode.agent)
                )
            )

    def evaluations(self, run_id: int) -> list[Evaluation]:
        with self.session() as session:
            return list(
                session.scalars(
                    select(Evaluation).where(Evaluation.run_id == run_id).order_by(Evaluation.index)
                )
            )

    def policy(self, run_id: int, kind: str = "final") -> Policy:
        with self.session() as session:
            row = session.get(Policy, (run_id, kind))
        if row is None:
            other = "final" if kind == "best" else "best"
            raise MddpgError(
                f"run {run_id} has no stored {kind} policy; it may not have "
                f"finished an evaluation (try --checkpoint {other} or another run)."
            )
        return row


TABLES: dict[str, type[Base]] = {
    "runs": RunRow,
    "episodes": Episode,
    "agents": AgentEpisode,
    "evals": Evaluation,
}


def read_frame(store: Store, table: str, run_ids: list[int]) -> pd.DataFrame:
    """One table's rows of `run_ids` as a DataFrame (column names as in the database)."""
    import pandas as pd  # only the readers need it

    model = TABLES[table]
    key = model.id if model is RunRow else model.run_id  # type: ignore[attr-defined]
    query = select(model.__table__).where(key.in_(run_ids))
    with store.engine.connect() as con:
        frame = pd.read_sql(query, con)
    if table == "runs":
        for column in ("config", "versions"):
            frame[column] = frame[column].map(lambda v: json.dumps(v, sort_keys=True))
        frame = frame.rename(columns={"id": "run_id"})
    return frame


def _short(exc: BaseException) -> str:
    text = str(getattr(exc, "orig", exc) or exc)
    return text.splitlines()[0] if text else type(exc).__name__


EPISODE_FLUSH_S = 1.0  # episode rows wait at most this long before they are written


class RunSink:
    """The trainer's metrics sink for one run.

    Episode rows are queued on the store and written together, the queue of every run
    of a pack in one transaction, once a second and before anything else is written
    (an evaluation, a policy, a checkpoint, the run's end): a pack of short episodes
    would otherwise queue on the database lock. What a kill -9 loses is at most the
    last second's episodes, all after the last checkpoint, which a resume redoes.
    """

    def __init__(self, store: Store, run_id: int) -> None:
        self.store = store
        self.run_id = run_id

    def episode(self, record: EpisodeRecord) -> None:
        self.store.queue_episode(self.run_id, record)

    def evaluation(self, record: EvalRecord) -> None:
        self.store.flush_episodes()
        r = np.asarray(record.returns)
        with self.store.sessions.begin() as session:
            session.add(
                Evaluation(
                    run_id=self.run_id,
                    index=record.index,
                    env_steps=record.env_steps,
                    agent_steps=record.agent_steps,
                    wall_s=record.wall_s,
                    mean_return=float(r.mean()),
                    std_return=float(r.std()),
                    min_return=float(r.min()),
                    max_return=float(r.max()),
                    episodes=len(r),
                )
            )
            run = session.get_one(RunRow, self.run_id)
            run.final_return = float(r.mean())
            if run.best_return is None or r.mean() > run.best_return:
                run.best_return = float(r.mean())

    def checkpoint(self, state: dict[str, Any]) -> None:
        self.store.flush_episodes()
        self.store.save_checkpoint(self.run_id, state)

    def end(self, status: str, message: str | None) -> None:
        self.store.flush_episodes()
        self.store.finish_run(self.run_id, status, message)
        run = self.store.get_run(self.run_id)
        if status == "finished" and not run.config.get("keep_checkpoint", False):
            self.store.remove_checkpoint(self.run_id)

    def policy(self, snapshot: PolicySnapshot) -> None:
        self.store.flush_episodes()
        with self.store.sessions.begin() as session:
            row = session.get(Policy, (self.run_id, snapshot.kind))
            if row is None:
                row = Policy(run_id=self.run_id, kind=snapshot.kind)
                session.add(row)
            row.env_steps = snapshot.env_steps
            row.eval_return = snapshot.eval_return
            row.layout = snapshot.layout
            row.params = snapshot.params.astype(np.float32).tobytes()
