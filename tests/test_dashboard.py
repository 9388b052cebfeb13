"""`mddpg dashboard`: what its pages show, that it never writes, that it escapes what users
wrote, that it answers unknown things with 404s, and that a real browser shows training
live (headless Chromium)."""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import signal
import socket
import sqlite3
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from starlette.testclient import TestClient
from typer.testing import CliRunner

from mddpg_cli.cli import app as cli_app
from mddpg_cli.dashboard.app import create_app
from mddpg_cli.dashboard.views import Database, StudySource, label_of
from mddpg_cli.store import Store
from tests.browser import chromium, dashboard

runner = CliRunner()
SCRIPT = "<script>alert(1)</script>"


def _query(db: Path, sql: str, *args: object) -> list[tuple[Any, ...]]:
    with contextlib.closing(sqlite3.connect(db)) as con:
        return con.execute(sql, args).fetchall()


def _client(*dbs: Path, studies: tuple[Any, ...] = ()) -> TestClient:
    stores = [Store(str(db), create=False, read_only=True) for db in dbs]
    sources = [Database(str(k), label_of(s), s) for k, s in enumerate(stores)]
    study_sources = [StudySource(str(k), s) for k, s in enumerate(studies)]
    return TestClient(create_app(sources, study_sources, warm=False))


def _copy(db: Path, to: Path) -> Path:
    """A copy of a database in WAL mode, as mddpg writes them (SQLite's backup: what is
    still in the source's WAL file comes along)."""
    with (
        contextlib.closing(sqlite3.connect(db)) as src,
        contextlib.closing(sqlite3.connect(to)) as dst,
    ):
        src.backup(dst)
        assert dst.execute("PRAGMA journal_mode=WAL").fetchone() == ("wal",)
    return to


# ------------------------------------------------------------------ what the pages show
def test_the_runs_page_lists_every_run_and_group_with_its_progress(
    grid_db: tuple[Path, str, Any],
) -> None:
    db, group, _ = grid_db
    data = _client(db).get("/api/runs").json()
    stored = _query(db, "SELECT id, algo, seed, status, env_steps, budget FROM runs ORDER BY id")
    assert [
        (r["id"], r["algo"], r["seed"], r["status"], r["env_steps"], r["budget"])
        for r in data["runs"]
    ] == [tuple(row) for row in stored]
    assert all(r["progress"] == 1.0 and r["rate"] is None for r in data["runs"])  # all finished
    assert data["groups"] == [
        {"db": "0", "name": group, "runs": 12, "finished": 12, "running": 0,
         "envs": ["InvertedPendulum-v5", "Pendulum-v1"]}
    ]  # fmt: skip


def test_a_run_page_has_every_episode_evaluation_and_agent_of_the_run(
    grid_db: tuple[Path, str, Any],
) -> None:
    db, _, _ = grid_db
    (run_id, agents), *_ = _query(
        db, "SELECT id, agents FROM runs WHERE algo = 'multi' ORDER BY id"
    )
    data = _client(db).get(f"/api/db/0/run/{run_id}").json()
    episodes = _query(
        db,
        "SELECT env_steps, episode_return, selected_agent, sigma FROM episodes "
        "WHERE run_id = ? ORDER BY idx",
        run_id,
    )
    assert data["episodes"]["env_steps"] == [e[0] for e in episodes]
    assert data["episodes"]["return"] == [e[1] for e in episodes]
    assert data["episodes"]["selected"] == [e[2] for e in episodes]
    assert data["episodes"]["sigma"] == [e[3] for e in episodes]
    evals = _query(
        db, "SELECT env_steps, mean_return FROM evaluations WHERE run_id = ? ORDER BY idx", run_id
    )
    assert list(zip(data["evals"]["env_steps"], data["evals"]["mean"], strict=True)) == evals
    # the agent-step clock is each agent's own experience
    assert data["evals"]["agent_steps"] == [e[0] / agents for e in evals]
    assert len(data["agents"]) == agents
    for k, returns in enumerate(data["agents"]):
        mine = _query(
            db,
            "SELECT episode_return FROM agent_episodes WHERE run_id = ? AND agent = ? "
            "ORDER BY episode",
            run_id,
            k,
        )
        assert returns == [r[0] for r in mine]
    assert data["config"]["algo"] == "multi" and data["delta"] == data["config"]["delta"]


def test_a_group_page_draws_each_method_per_env_and_tables_the_final_evaluations(
    grid_db: tuple[Path, str, Any],
) -> None:
    db, group, _ = grid_db
    data = _client(db).get("/api/db/0/group", params={"name": group, "x": "env_steps"}).json()
    assert [p["env"] for p in data["panels"]] == ["Pendulum-v1", "InvertedPendulum-v5"]
    for panel in data["panels"]:
        assert [line["label"].split(" (")[0] for line in panel["lines"]] == [
            "DDPG", "DDPG + parameter noise", "Multi-DDPG + parameter noise",
        ]  # fmt: skip
        for line in panel["lines"]:
            assert line["low"] == [] and line["high"] == []  # 2 seeds: no band, as in `plot`
            assert sorted(s["seed"] for s in line["seeds"]) == [0, 1]
    (table,) = data["tables"]
    assert not table["provisional"]
    for row in table["rows"]:
        finals = _query(
            db,
            "SELECT e.mean_return FROM runs r JOIN evaluations e ON e.run_id = r.id "
            "WHERE r.env_id = ? AND r.algo = ? "
            "AND e.idx = (SELECT max(idx) FROM evaluations WHERE run_id = r.id)",
            row["env"], row["algo"],
        )  # fmt: skip
        shown = float(row["cells"][4].split()[0].replace(",", ""))
        assert shown == pytest.approx(np.mean([f[0] for f in finals]), abs=0.051)
        assert row["cells"][4].endswith("no CI")  # 2 seeds


def test_an_unchanged_page_answers_unchanged_with_its_version(
    grid_db: tuple[Path, str, Any],
) -> None:
    db, group, _ = grid_db
    client = _client(db)
    for url, params in [
        ("/api/runs", {}),
        ("/api/db/0/run/1", {}),
        ("/api/db/0/group", {"name": group}),
    ]:
        first = client.get(url, params=params).json()
        again = client.get(url, params={**params, "since": first["version"]}).json()
        assert again == {"version": first["version"], "unchanged": True}
        assert len(client.get(url, params={**params, "since": "other"}).json()) > 2


# ------------------------------------------------------------------ safe by default
def test_it_reads_without_writing_a_byte_of_the_database(
    grid_db: tuple[Path, str, Any], tmp_path: Path
) -> None:
    db = _copy(grid_db[0], tmp_path / "copy.db")
    run_id = _query(db, "SELECT run_id FROM policies WHERE kind = 'final' ORDER BY run_id")[0][0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy.db"]
    before = hashlib.sha256(db.read_bytes()).hexdigest(), db.stat().st_mtime_ns
    client = _client(db).__enter__()  # started as the server starts it, and stopped below
    for url in [
        "/", "/api/runs", f"/db/0/run/{run_id}", f"/api/db/0/run/{run_id}",
        "/db/0/group?name=tiny", "/api/db/0/group?name=tiny&x=agent_steps",
        "/api/db/0/group?name=tiny&x=wall", "/api/db/0/run/999", "/static/plotly.min.js",
    ]:  # fmt: skip
        client.get(url)
    frames = client.get(f"/db/0/run/{run_id}/frames.png")
    assert frames.status_code == 200 and frames.content.startswith(b"\x89PNG")
    import imageio.v3 as iio

    image = iio.imread(frames.content)
    assert image.std() > 10  # a picture of the env, not a blank
    board = client.app.state.board  # type: ignore[attr-defined]
    with pytest.raises(Exception, match="readonly"), board.dbs["0"].store.engine.begin() as con:
        con.exec_driver_sql("UPDATE runs SET name = 'x'")
    assert (tmp_path / "copy.db-wal").exists()  # SQLite's, beside a WAL database it reads
    client.__exit__(None, None, None)
    assert (hashlib.sha256(db.read_bytes()).hexdigest(), db.stat().st_mtime_ns) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy.db"]  # as it found it


def test_a_server_database_is_read_in_read_only_sessions(postgres_url: str) -> None:
    from tests.postgres import new_database

    url = new_database(postgres_url, "dashboard")
    result = runner.invoke(
        cli_app,
        ["train", "--db", url, "--algo", "ddpg", "--env", "Pendulum-v1", "--steps", "200",
         "--hidden", "16", "--learning-starts", "100", "--eval-episodes", "1"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    store = Store(url, create=False, read_only=True)
    client = TestClient(create_app([Database("0", label_of(store), store)], [], warm=False))
    (run,) = client.get("/api/runs").json()["runs"]
    assert (run["algo"], run["status"], run["env_steps"]) == ("ddpg", "finished", 200)
    assert "password" not in label_of(store) and label_of(store).startswith("postgresql")
    with pytest.raises(Exception, match="read-only transaction"), store.engine.begin() as con:
        con.exec_driver_sql("UPDATE runs SET name = 'x'")


@pytest.fixture(scope="module")
def script_group(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A database with one run in a group named like a script, and a run named like one."""
    db = tmp_path_factory.mktemp("script") / "runs.db"
    result = runner.invoke(
        cli_app,
        ["compare", "--envs", "Pendulum-v1", "--algos", "ddpg", "--seeds", "1", "--steps", "300",
         "--group", SCRIPT, "--db", str(db), "--jobs", "1", "--set", "hidden=16",
         "--set", "learning_starts=100", "--set", "eval_every=100", "--set", "eval_episodes=1"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    return db


def test_user_strings_reach_the_page_as_text_never_as_html(script_group: Path) -> None:
    client = _client(script_group)
    page = client.get("/db/0/group", params={"name": SCRIPT}).text
    assert SCRIPT not in page and "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    data = client.get("/api/db/0/group", params={"name": SCRIPT}).json()
    assert data["title"] == SCRIPT  # data stay as they are; the page sets them as text
    missing = client.get(
        "/db/0/group", params={"name": SCRIPT + "x"}, headers={"Accept": "text/html"}
    )
    assert missing.status_code == 404 and SCRIPT not in missing.text


@pytest.mark.parametrize(
    ("url", "words"),
    [
        ("/db/0/run/999", "no run 999 in runs.db"),
        ("/api/db/0/run/999", "no run 999 in runs.db"),
        ("/api/db/0/run/99999999999999999999", "no run"),
        ("/db/7/run/1", "no database '7'"),
        ("/db/0/group?name=nope", "no group 'nope'"),
        ("/api/db/0/group", "give the group as ?name=GROUP"),
        ("/study/0", "no study '0'"),
        ("/db/0/run/abc", "no page /db/0/run/abc"),
        ("/nothing/here", "no page /nothing/here"),
        ("/api/db/0/group?name=x&x=sideways", "x must be one of env_steps, agent_steps, wall"),
    ],
)
def test_unknown_runs_groups_and_paths_answer_a_clear_message(
    script_group: Path, url: str, words: str
) -> None:
    answer = _client(script_group).get(url)
    assert answer.status_code in (400, 404)
    assert (answer.status_code == 400) == ("must be" in words or "give the" in words)
    assert words in answer.json()["error"] and "Traceback" not in answer.text


def test_a_database_that_does_not_exist_is_refused_in_one_line(tmp_path: Path) -> None:
    result = runner.invoke(cli_app, ["dashboard", "--db", str(tmp_path / "none.db")])
    assert result.exit_code == 1
    assert result.output.strip().splitlines() == [
        f"error: no database at --db {tmp_path / 'none.db'} (no such file); check the path with "
        f"`ls {tmp_path}`; only `mddpg train` and `mddpg compare` create one."
    ]
    assert not (tmp_path / "none.db").exists()


def test_a_port_in_use_is_refused_in_one_line(script_group: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = runner.invoke(
            cli_app, ["dashboard", "--db", str(script_group), "--port", str(port)]
        )
    assert result.exit_code == 1
    assert result.output.strip() == (
        f"error: port {port} is in use; pick another with --port N (--port 0: any free one)."
    )


def test_it_listens_on_loopback_unless_told_and_warns_when_told(script_group: Path) -> None:
    with dashboard("--db", str(script_group)) as url:
        assert url.startswith("http://127.0.0.1:")
    command = [
        sys.executable,
        "-m",
        "mddpg_cli.cli",
        "dashboard",
        "--db",
        str(script_group),
        "--port",
        "0",
        "--host",
        "0.0.0.0",
    ]
    process = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        assert process.stdout is not None and process.stderr is not None
        assert "http://0.0.0.0:" in process.stdout.readline()
        warning = process.stderr.readline()
        assert warning.startswith(
            "warning: listening on 0.0.0.0: anyone who can reach this machine"
        )
    finally:
        os.killpg(process.pid, signal.SIGTERM)
        process.wait()


# ------------------------------------------------------------------ a study and its tuning
STUDY = """
name = "dash"
seeds = 3
db = "{env}.db"
group = "dash-{env}"

[settings]
hidden = 16
batch_size = 32
learning_starts = 100
eval_episodes = 1

[env."Pendulum-v1"]
steps = 400
eval_every = 200

[methods]
ddpg = { algo = "ddpg" }
multi = { algo = "multi", agents = 2 }

[tune]
seeds = [100]
budget = "1/2"
evaluations = 2

[tune.space.ddpg]
ou_dt = [0.01, 1.0]
"""


@pytest.fixture(scope="module")
def small_study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A one-env study, tuned (ddpg's ou_dt) and run, in a folder of its own."""
    path = tmp_path_factory.mktemp("study") / "dash.toml"
    path.write_text(STUDY)
    for verb in ("tune", "run"):
        result = runner.invoke(cli_app, ["study", verb, str(path)])
        assert result.exit_code == 0, result.output
    return path


def test_a_study_page_names_its_methods_and_tables_them_as_the_report_does(
    small_study: Path,
) -> None:
    from mddpg_cli import study

    client = _client(studies=(study.load(small_study),))
    data = client.get("/api/study/0", params={"x": "env_steps"}).json()
    (panel,) = data["panels"]
    assert [line["label"] for line in panel["lines"]] == ["ddpg", "multi"]
    assert all(len(line["low"]) == len(line["x"]) for line in panel["lines"])  # 3 seeds: a band
    (table,) = data["tables"]
    assert [r["method"] for r in table["rows"]] == ["ddpg", "multi"] and not table["provisional"]
    report = runner.invoke(
        cli_app, ["study", "report", str(small_study), "--format", "json", "--no-frames"]
    )
    assert report.exit_code == 0, report.output
    import json

    records = {
        r["method"]: r
        for r in json.loads(report.stdout)
        if r.get("x") == "env_steps" and r["env_id"] == "Pendulum-v1"
    }
    for row in table["rows"]:
        r = records[row["method"]]
        assert row["cells"][4].startswith(
            f"{r['final_mean']:,.1f} [{r['ci_low']:,.1f}, {r['ci_high']:,.1f}]"
        )


def test_a_study_database_made_after_the_dashboard_started_is_shown_at_the_next_load(
    small_study: Path, tmp_path: Path
) -> None:
    from mddpg_cli import study

    for file in small_study.parent.glob("*.toml"):  # the study file and its tuned settings
        (tmp_path / file.name).write_text(file.read_text())
    client = _client(studies=(study.load(tmp_path / small_study.name),))
    before = client.get("/api/runs").json()
    assert before["databases"] == [] and before["runs"] == []  # no `study run` yet
    _copy(small_study.parent / "pendulum.db", tmp_path / "pendulum.db")  # as its run makes it
    after = client.get("/api/runs", params={"since": before["version"]}).json()
    assert after["databases"] == [{"key": "0", "label": "pendulum.db"}]
    assert len(after["runs"]) == 6 and [g["name"] for g in after["groups"]] == ["dash-pendulum"]
    assert client.get("/api/db/0/group", params={"name": "dash-pendulum"}).status_code == 200
    (panel,) = client.get("/api/study/0", params={"x": "env_steps"}).json()["panels"]
    assert [line["label"] for line in panel["lines"]] == ["ddpg", "multi"]


def test_the_tuning_page_scores_each_trial_and_marks_the_chosen_one(small_study: Path) -> None:
    import tomllib

    from mddpg_cli import study

    client = _client(studies=(study.load(small_study),))
    data = client.get("/api/study/0/tuning").json()
    trials = {t["settings"]: t for t in data["trials"]}
    assert set(trials) == {"ou_dt=0.01", "ou_dt=1.0"}
    assert all(t["state"] == "complete" and t["score"] is not None for t in trials.values())
    chosen = tomllib.loads((small_study.parent / "dash-tuned.toml").read_text())
    wanted = chosen["Pendulum-v1"]["ddpg"]["ou_dt"]
    assert [t["settings"] for t in trials.values() if t["chosen"]] == [f"ou_dt={wanted}"]
    best = max(trials.values(), key=lambda t: t["score"])
    assert best["chosen"]  # one method tuned alone: its best trial is the choice
    assert data["optuna"] is not None and Path(data["optuna"]).exists()


def test_optuna_dashboard_opens_the_studys_optuna_storage(small_study: Path) -> None:
    import json
    import urllib.error
    import urllib.request

    storage = small_study.parent / "dash-tuning.optuna.db"
    assert storage.exists()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    command = [
        str(Path(sys.executable).with_name("optuna-dashboard")),
        f"sqlite:///{storage}", "--host", "127.0.0.1", "--port", str(port),
    ]  # fmt: skip
    process = subprocess.Popen(
        command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
    )
    try:
        names = None
        while names is None:  # until it answers (or ends: then the assert below says why)
            assert process.poll() is None, process.stderr.read()  # type: ignore[union-attr]
            address = f"http://127.0.0.1:{port}/api/studies"
            with (
                contextlib.suppress(urllib.error.URLError, ConnectionError),
                urllib.request.urlopen(address, timeout=5) as r,
            ):
                names = [s["study_name"] for s in json.load(r)["study_summaries"]]
        assert names == ["dash-pendulum-ddpg"]
    finally:
        os.killpg(process.pid, signal.SIGTERM)
        process.wait()


# ------------------------------------------------------------------ live, in a browser
@contextlib.contextmanager
def _training(db: Path, group: str) -> Iterator[subprocess.Popen[str]]:
    """`mddpg compare` of one multi run that trains long enough for the test, in the
    background; stopped at the end."""
    command = [
        sys.executable, "-m", "mddpg_cli.cli", "compare", "--envs", "Pendulum-v1",
        "--algos", "multi", "--seeds", "1", "--steps", "400000", "--group", group,
        "--db", str(db), "--jobs", "1", "--set", "hidden=16", "--set", "batch_size=32",
        "--set", "learning_starts=100", "--set", "eval_every=600", "--set", "eval_episodes=1",
        "--set", "agents=2",
    ]  # fmt: skip
    process = subprocess.Popen(
        command,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        yield process
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        process.wait()


def _evaluations(db: Path) -> int:
    if not db.exists():
        return 0
    with contextlib.suppress(sqlite3.OperationalError):  # tables not made yet
        return int(_query(db, "SELECT count(*) FROM evaluations")[0][0])
    return 0


@pytest.mark.slow
def test_a_browser_shows_runs_run_and_group_pages_and_new_episodes_without_a_reload(
    tmp_path: Path,
) -> None:
    from selenium.common.exceptions import NoAlertPresentException
    from selenium.webdriver.support.ui import WebDriverWait

    db = tmp_path / "live.db"
    with _training(db, SCRIPT) as training:
        while _evaluations(db) < 1:  # a state: the run has evaluated once
            assert training.poll() is None, training.stderr.read()  # type: ignore[union-attr]
        with dashboard("--db", str(db)) as url, chromium() as browser:
            wait = WebDriverWait(browser, 600)

            def shown(script: str) -> Any:
                return wait.until(lambda b: b.execute_script(script))

            browser.get(url + "/")
            shown("return document.querySelector('#runs tbody tr[data-run=\"0/1\"]') !== null")
            row = browser.execute_script(
                "return document.querySelector('#runs tbody tr').textContent"
            )
            assert "Pendulum-v1" in row and "multi" in row and "running" in row
            browser.get(url + "/db/0/run/1")
            shown("return document.querySelector('#returns .main-svg') !== null")
            first = int(shown("return Number(document.body.dataset.episodes) || null"))
            browser.execute_script("window.notReloaded = true")
            count = "Number(document.body.dataset.episodes)"
            later = int(shown(f"return {count} > {first} && {count}"))
            assert later > first and browser.execute_script("return window.notReloaded === true")
            traces = browser.execute_script(
                "return document.getElementById('returns').data.map(t => t.name)"
            )
            assert traces[:2] == ["agent 0 (training)", "agent 1 (training)"]
            assert "evaluation return (deterministic)" in traces
            browser.get(url + "/db/0/group?name=" + SCRIPT.replace("<", "%3C").replace(">", "%3E"))
            shown("return document.querySelector('#panel-0 .main-svg') !== null")
            assert (
                browser.execute_script("return document.getElementById('title').textContent")
                == SCRIPT
            )
            with pytest.raises(NoAlertPresentException):
                browser.switch_to.alert.text  # noqa: B018 (the script ran nowhere)
            names = browser.execute_script(
                "return document.getElementById('panel-0').data.map(t => t.name)"
            )
            assert any(re.match(r"Multi-DDPG \+ parameter noise \(1 seed\)", n) for n in names)
