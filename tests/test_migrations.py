"""Schema migrations: a database of the first release (tests/data/release-1.db, that
release's runs.db.sample) is refused until `mddpg db upgrade`, which keeps every row; a
revision-1 database built from the baseline migration upgrades on SQLite and PostgreSQL
alike."""

from __future__ import annotations

import json
import shutil
import sqlite3
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from typer.testing import CliRunner

from mddpg_cli import migrations
from mddpg_cli.cli import app
from mddpg_cli.database import SCHEMA_REVISION, database_url
from mddpg_cli.models import Base
from mddpg_cli.store import Store, read_frame
from tests.conftest import TINY_CLI, connected

runner = CliRunner()
SAMPLE = Path(__file__).parent / "data" / "release-1.db"  # runs.db.sample of the first release
MODELS = {table.name: table for table in Base.metadata.sorted_tables}
KEYS = {"runs": "id", "episodes": "run_id, idx", "agent_episodes": "run_id, episode, agent"}


@pytest.fixture
def release_1_db(tmp_path: Path) -> Path:
    db = tmp_path / "runs.db"
    shutil.copy(SAMPLE, db)
    return db


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _sqlite_rows(db: Path) -> dict[str, list[dict[str, Any]]]:
    """Every row of every table as plain sqlite3 reads it, with JSON and dates decoded."""
    tables: dict[str, list[dict[str, Any]]] = {}
    with connected(db) as con:
        con.row_factory = sqlite3.Row
        for name in ("runs", "episodes", "agent_episodes", "evaluations", "policies"):
            order = KEYS.get(name, "run_id, idx" if name == "evaluations" else "run_id, kind")
            rows = [dict(r) for r in con.execute(f"select * from {name} order by {order}")]
            for row in rows:
                for column, value in row.items():
                    kind = MODELS[name].columns[column].type
                    if isinstance(kind, sa.JSON):
                        row[column] = json.loads(value)
                    elif isinstance(kind, sa.DateTime) and value is not None:
                        row[column] = datetime.fromisoformat(value)
            tables[name] = rows
    return tables


def _store_rows(store: Store, columns: dict[str, list[str]]) -> dict[str, list[dict[str, Any]]]:
    """The same rows as mddpg reads them back (the models; agent episodes as a frame)."""

    def values(obj: Any, table: str) -> dict[str, Any]:
        mapper = sa.inspect(type(obj))
        by_column = {attr.columns[0].name: attr.key for attr in mapper.column_attrs}
        return {column: getattr(obj, by_column[column]) for column in columns[table]}

    runs = store.runs()
    tables: dict[str, list[dict[str, Any]]] = {
        "runs": [values(r, "runs") for r in runs],
        "episodes": [],
        "agent_episodes": [],
        "evaluations": [],
        "policies": [],
    }
    for run in runs:
        tables["episodes"] += [values(e, "episodes") for e in store.episodes(run.id)]
        agents = read_frame(store, "agents", [run.id]).sort_values(["episode", "agent"])
        tables["agent_episodes"] += agents[columns["agent_episodes"]].to_dict("records")
        tables["evaluations"] += [values(e, "evaluations") for e in store.evaluations(run.id)]
        for kind in ("best", "final"):
            tables["policies"].append(values(store.policy(run.id, kind), "policies"))
    return tables


def test_the_shipped_sample_database_is_at_the_current_revision() -> None:
    from mddpg_cli.database import schema_of

    sample = Path(__file__).parent.parent / "runs.db.sample"
    assert schema_of(str(sample)).revision == SCHEMA_REVISION


def test_a_release_1_database_is_recognised_as_revision_1(release_1_db: Path) -> None:
    before = _files(release_1_db.parent)
    result = runner.invoke(app, ["db", "current", "--db", str(release_1_db)])
    assert result.exit_code == 0, result.output
    assert result.stdout == "1\n"
    assert "mddpg db upgrade" in result.stderr
    assert _files(release_1_db.parent) == before


@pytest.mark.parametrize(
    "command",
    [
        ["runs"],
        ["show", "19"],
        ["plot", "19", "--out", "figure.png"],
        ["export", "19", "--out", "export.csv"],
        ["replay", "19"],
        ["compare", "--report", "--group", "sample"],
        ["train", "--resume", "19"],
        ["train", *TINY_CLI, "--steps", "200"],
    ],
    ids=lambda c: " ".join(c[:2]),
)
def test_commands_refuse_a_release_1_database_and_leave_it_as_it_was(
    release_1_db: Path, command: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(release_1_db.parent)  # where --out files would land
    before = _files(release_1_db.parent)
    result = runner.invoke(app, [*command, "--db", str(release_1_db)])
    assert result.exit_code == 1, result.output
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.output
    assert f"run `mddpg db upgrade --db {release_1_db}`" in result.stderr
    assert _files(release_1_db.parent) == before


def test_upgrade_keeps_every_run_episode_evaluation_and_policy(release_1_db: Path) -> None:
    before = _sqlite_rows(release_1_db)
    assert len(before["runs"]) == 24 and len(before["episodes"]) > 1000
    result = runner.invoke(app, ["db", "upgrade", "--db", str(release_1_db)])
    assert result.exit_code == 0, result.output
    assert result.stdout == f"upgraded {release_1_db} from revision 1 to {SCHEMA_REVISION}\n"
    columns = {table: list(rows[0]) for table, rows in before.items()}
    assert _store_rows(Store(str(release_1_db), create=False), columns) == before


def test_upgrade_adds_the_later_columns_and_tables_empty(release_1_db: Path) -> None:
    assert runner.invoke(app, ["db", "upgrade", "--db", str(release_1_db)]).exit_code == 0
    store = Store(str(release_1_db), create=False)
    assert {run.pack for run in store.runs()} == {None}  # revision 2
    assert {e.complete for e in store.episodes(19)} == {None}
    assert store.runs_with_eval_episodes() == set()  # revision 3
    with connected(release_1_db) as con:
        assert con.execute("select version_num from alembic_version").fetchall() == [("3",)]
        assert con.execute("select value from meta").fetchall() == [("3",)]


def test_an_upgraded_database_has_the_schema_of_a_new_one(release_1_db: Path) -> None:
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    assert runner.invoke(app, ["db", "upgrade", "--db", str(release_1_db)]).exit_code == 0
    with Store(str(release_1_db), create=False).engine.connect() as con:
        assert compare_metadata(MigrationContext.configure(con), Base.metadata) == []


def test_upgrade_first_copies_the_database_as_it_was(release_1_db: Path) -> None:
    before = _sqlite_rows(release_1_db)
    result = runner.invoke(app, ["db", "upgrade", "--db", str(release_1_db)])
    assert result.exit_code == 0, result.output
    (backup,) = release_1_db.parent.glob("runs.db.rev1-*.bak")
    assert f"backup of revision 1: {backup}" in result.stderr
    assert _sqlite_rows(backup) == before
    current = runner.invoke(app, ["db", "current", "--db", str(backup)])
    assert current.stdout == "1\n"


def test_upgrading_twice_changes_nothing_the_second_time(release_1_db: Path) -> None:
    assert runner.invoke(app, ["db", "upgrade", "--db", str(release_1_db)]).exit_code == 0
    files = _files(release_1_db.parent)
    again = runner.invoke(app, ["db", "upgrade", "--db", str(release_1_db)])
    assert again.exit_code == 0, again.output
    assert f"already at revision {SCHEMA_REVISION}" in again.stdout
    assert _files(release_1_db.parent).keys() == files.keys()  # no second backup


def test_a_failed_upgrade_leaves_the_database_at_its_revision(release_1_db: Path) -> None:
    with connected(release_1_db) as con:  # revision 2 cannot add this column again
        con.execute("alter table runs add column pack varchar(64)")
    before = _sqlite_rows(release_1_db)
    result = runner.invoke(app, ["db", "upgrade", "--db", str(release_1_db)])
    assert result.exit_code == 1, result.output
    assert "failed" in result.stderr and "left at revision 1" in result.stderr
    assert result.stderr.count("\n") == 1
    with connected(release_1_db) as con:
        tables = {name for (name,) in con.execute("select name from sqlite_master")}
        episode_columns = {row[1] for row in con.execute("pragma table_info(episodes)")}
    assert "alembic_version" not in tables and "complete" not in episode_columns
    assert _sqlite_rows(release_1_db) == before


def _release_1_database(url: str) -> None:
    """A database as the first release wrote it: the baseline schema, one run with an
    episode and an evaluation, and no alembic_version table."""
    engine = sa.create_engine(url)
    with engine.begin() as con:
        migrations.upgrade(con, to="1")
        con.execute(sa.text("drop table alembic_version"))
        tables = sa.MetaData()
        tables.reflect(con)
        con.execute(
            tables.tables["runs"].insert(),
            {
                "id": 1,
                "algo": "ddpg",
                "env_id": "Pendulum-v1",
                "seed": 0,
                "agents": 1,
                "status": "finished",
                "config": {"algo": "ddpg", "steps": 400},
                "versions": {"python": "3.11"},
                "device": "cpu",
                "host": "elsewhere",
                "pid": 1,
                "started_at": datetime(2026, 1, 2, 3, 4, 5),
                "budget": 400,
                "env_steps": 200,
                "agent_steps": 200,
                "episodes": 1,
                "wall_s": 1.5,
                "final_return": -1234.5,
            },
        )
        con.execute(
            tables.tables["episodes"].insert(),
            {
                "run_id": 1,
                "idx": 0,
                "env_steps": 200,
                "agent_steps": 200,
                "wall_s": 1.0,
                "selected_agent": 0,
                "episode_return": -1500.25,
                "length": 200,
            },
        )
        con.execute(
            tables.tables["evaluations"].insert(),
            {
                "run_id": 1,
                "idx": 0,
                "env_steps": 200,
                "agent_steps": 200,
                "wall_s": 1.5,
                "mean_return": -1234.5,
                "std_return": 10.0,
                "min_return": -1244.5,
                "max_return": -1224.5,
                "episodes": 2,
            },
        )
    engine.dispose()


def test_a_revision_1_database_upgrades_on_sqlite_and_postgresql(db_url: str) -> None:
    _release_1_database(database_url(db_url))
    refused = runner.invoke(app, ["runs", "--db", db_url])
    assert refused.exit_code == 1 and "mddpg db upgrade" in refused.stderr
    assert runner.invoke(app, ["db", "current", "--db", db_url]).stdout == "1\n"
    result = runner.invoke(app, ["db", "upgrade", "--db", db_url])
    assert result.exit_code == 0, result.output
    assert runner.invoke(app, ["db", "current", "--db", db_url]).stdout == f"{SCHEMA_REVISION}\n"
    store = Store(db_url, create=False)
    (run,) = store.runs()
    assert (run.algo, run.config, run.final_return, run.pack) == (
        "ddpg",
        {"algo": "ddpg", "steps": 400},
        -1234.5,
        None,
    )
    assert run.started_at == datetime(2026, 1, 2, 3, 4, 5)
    (episode,) = store.episodes(1)
    assert (episode.episode_return, episode.complete) == (-1500.25, None)
    (evaluation,) = store.evaluations(1)
    assert (evaluation.mean_return, evaluation.episodes) == (-1234.5, 2)
    assert store.eval_episodes(1) == []  # none stored before revision 3
