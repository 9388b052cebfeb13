"""Which commands may create a database: commands that only read refuse a missing one and
create nothing; no command ever writes to a file that is not an SQLite database."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from mddpg_cli.cli import app
from mddpg_cli.database import sqlite_file
from tests.conftest import TINY_CLI, connected

runner = CliRunner()

READERS = [
    ["runs"],
    ["show", "1"],
    ["plot", "1", "--out", "figure.png"],
    ["export", "1", "--out", "export.csv"],
    ["replay", "1"],
    ["compare", "--report", "--group", "g"],
    ["train", "--resume", "1"],
    ["db", "current"],
    ["db", "upgrade"],
]
WRITERS = [
    ["train", *TINY_CLI, "--steps", "200"],
    ["compare", "--envs", "Pendulum-v1", "--algos", "ddpg", "--seeds", "1", "--steps", "200"],
]
NOTES = "my precious notes\n" * 100


def _name(command: list[str]) -> str:
    return " ".join(command[:2])


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.mark.parametrize("command", READERS, ids=_name)
def test_reading_a_missing_database_is_refused_and_creates_nothing(
    tmp_path: Path, command: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, [*command, "--db", "runs.db.smaple"])
    assert result.exit_code == 1, result.output
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.output
    assert "no database at --db runs.db.smaple" in result.stderr and "`ls " in result.stderr
    assert result.stdout == ""
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", READERS + WRITERS, ids=_name)
def test_a_text_file_as_database_is_refused_and_left_as_it_was(
    tmp_path: Path, command: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    Path("README.md").write_text(NOTES)
    result = runner.invoke(app, [*command, "--db", "README.md"])
    assert result.exit_code == 1, result.output
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.output
    assert "cannot open --db README.md: it is not an SQLite database" in result.stderr
    assert _files(tmp_path) == {"README.md": NOTES.encode()}


@pytest.mark.parametrize("command", READERS[:-2], ids=_name)
def test_reading_an_empty_database_is_refused_and_leaves_it_empty(
    tmp_path: Path, command: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    Path("empty.db").touch()  # SQLite takes an empty file for an empty database
    result = runner.invoke(app, [*command, "--db", "empty.db"])
    assert result.exit_code == 1, result.output
    assert "empty database without runs" in result.stderr and result.stderr.count("\n") == 1
    assert _files(tmp_path) == {"empty.db": b""}


def test_a_database_of_another_program_is_refused_and_left_alone(tmp_path: Path) -> None:
    other = tmp_path / "shop.db"
    with connected(other) as con:
        con.execute("create table customers (id integer primary key, name text)")
    before = other.read_bytes()
    result = runner.invoke(app, ["train", *TINY_CLI, "--steps", "200", "--db", str(other)])
    assert result.exit_code == 1, result.output
    assert "a database of something else (tables: customers)" in result.stderr
    assert other.read_bytes() == before and sorted(tmp_path.iterdir()) == [other]


def test_train_creates_a_missing_database(tmp_path: Path) -> None:
    db = tmp_path / "new.db"
    result = runner.invoke(app, ["train", *TINY_CLI, "--steps", "200", "--db", str(db)])
    assert result.exit_code == 0, result.output
    listed = runner.invoke(app, ["runs", "--db", str(db)])
    assert listed.exit_code == 0 and "1 run(s)" in listed.stdout


def test_a_refused_compare_creates_no_database(tmp_path: Path) -> None:
    db = tmp_path / "new.db"
    result = runner.invoke(app, ["compare", "--seeds", "0", "--db", str(db)])
    assert result.exit_code == 1 and "--seeds must be at least 1" in result.stderr
    assert list(tmp_path.iterdir()) == []


def test_sqlite_urls_and_uri_filenames_name_their_file(tmp_path: Path) -> None:
    assert sqlite_file(f"sqlite:///{tmp_path}/a.db") == tmp_path / "a.db"
    assert sqlite_file(f"sqlite:///file:{tmp_path}/a.db?mode=ro&uri=true") == tmp_path / "a.db"
    assert sqlite_file("sqlite://") is None
    assert sqlite_file("postgresql://u@localhost/db") is None


def test_reporting_a_group_missing_from_an_existing_database_names_the_group(
    tmp_path: Path,
) -> None:
    from mddpg_cli.store import Store

    db = tmp_path / "runs.db"
    Store(str(db))
    result = runner.invoke(app, ["compare", "--report", "--group", "missing", "--db", str(db)])
    assert result.exit_code == 1, result.output
    assert "no runs in group 'missing'" in result.stderr and result.stderr.count("\n") == 1
