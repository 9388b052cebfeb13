"""`mddpg train | runs | show` as a user types them, with the database checked row by row."""

from __future__ import annotations

import os
import re
import sqlite3
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from mddpg_cli.cli import app
from mddpg_cli.commands import grid_run
from mddpg_cli.settings import SETTINGS_DIR
from mddpg_cli.store import Store
from tests.conftest import TINY_CLI, connected

runner = CliRunner()
TINY_ARGS = TINY_CLI


def train(db: Path, *args: str) -> tuple[int, int]:
    """Run `mddpg train`; returns (exit code, run id or -1)."""
    result = runner.invoke(app, ["train", "--db", str(db), *TINY_ARGS, *args])
    lines = [line for line in result.stdout.splitlines() if line.startswith("run ")]
    run_id = int(lines[0].split()[1]) if result.exit_code == 0 else -1
    return result.exit_code, run_id


def rows(db: Path, sql: str) -> list[tuple]:
    with connected(db) as con:
        return con.execute(sql).fetchall()


@pytest.mark.parametrize("algo", ["ddpg", "ddpg-param", "multi"])
def test_train_stores_every_episode_agent_and_evaluation(tmp_path: Path, algo: str) -> None:
    db = tmp_path / "runs.db"
    result = runner.invoke(
        app,
        [
            "train",
            "--db",
            str(db),
            *TINY_ARGS,
            "--algo",
            algo,
            "--env",
            "Pendulum-v1",
            "--steps",
            "1200",
            "--eval-every",
            "500",
            "--name",
            "smoke",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "run 1" in result.stdout and "final eval return" in result.stdout
    agents = 3 if algo == "multi" else 1
    (run,) = rows(
        db,
        "select algo, env_id, seed, agents, status, env_steps, budget, episodes,"
        " final_return, best_return, name from runs",
    )
    assert run[:7] == (algo, "Pendulum-v1", 0, agents, "finished", 1200, 1200)
    assert run[10] == "smoke"
    episodes = rows(
        db,
        "select env_steps, agent_steps, selected_agent, episode_return, length,"
        " sigma, distance, critic_loss, actor_loss from episodes order by idx",
    )
    assert len(episodes) == run[7] == 1200 // (200 * agents)
    assert [e[0] for e in episodes] == [200 * agents * (i + 1) for i in range(len(episodes))]
    assert [e[1] for e in episodes] == [200 * (i + 1) for i in range(len(episodes))]
    for e in episodes:
        assert e[4] == 200 and e[7] is not None and e[8] is not None
        assert (e[5] is None) == (algo == "ddpg") and (e[6] is None) == (algo == "ddpg")
    per_agent = rows(db, "select episode, agent, episode_return from agent_episodes")
    assert len(per_agent) == len(episodes) * agents
    for (episode, selected_return), best in zip(
        rows(db, "select idx, episode_return from episodes order by idx"),
        [max(r for ep, _, r in per_agent if ep == i) for i in range(len(episodes))],
        strict=True,
    ):
        assert selected_return == best, episode
    evals = rows(db, "select env_steps, mean_return, episodes from evaluations order by idx")
    # At the first episode end at or after each 500 env steps, then once at the end.
    ends = [e[0] for e in episodes]
    due = [min(x for x in ends if x >= mark) for mark in (500, 1000)]
    assert [e[0] for e in evals] == sorted({*due[:-1], *(d for d in due if d < 1200), 1200})
    assert all(e[2] == 1 for e in evals)
    assert evals[-1][1] == pytest.approx(run[8])
    assert max(e[1] for e in evals) == pytest.approx(run[9])
    kinds = {k for (k,) in rows(db, "select kind from policies")}
    assert kinds == {"final", "best"}
    layout = Store(str(db)).policy(1, "final")
    assert layout.array().size > 0 and layout.layout["obs_dim"] == 3


def test_multi_trains_on_a_mujoco_env(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    code, _run_id = train(
        db, "--algo", "multi", "--env", "InvertedPendulum-v5", "--steps", "900", "--eval-every", "0"
    )
    assert code == 0
    ((status, steps, agents),) = rows(db, "select status, env_steps, agents from runs")
    assert (status, steps, agents) == ("finished", 900, 3)
    lengths = rows(db, "select sum(length) from agent_episodes")
    assert lengths == [(900,)]
    assert rows(db, "select count(*) from evaluations") == [(1,)]  # the final one


def test_bf16_precision_trains_and_is_stored_with_the_run(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    result = runner.invoke(
        app,
        [
            *("train", "--db", str(db), *TINY_ARGS, "--algo", "multi"),
            *("--env", "InvertedPendulum-v5", "--steps", "900", "--eval-every", "0"),
            *("--precision", "bf16"),
        ],
    )
    assert result.exit_code == 0, result.output
    assert "bf16 matmuls" in result.stderr
    ((status, steps),) = rows(db, "select status, env_steps from runs")
    assert (status, steps) == ("finished", 900)
    assert Store(str(db)).get_run(1).config["precision"] == "bf16"


def test_train_takes_no_more_threads_than_the_free_cores_and_says_so(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With the cores busy (a load average as high as the cores), `--threads` more than
    the free cores trains on the cores there are, says so, and stores what it used."""
    db = tmp_path / "runs.db"
    cores = grid_run.cores()
    monkeypatch.setattr(os, "getloadavg", lambda: (float(cores), 0.0, 0.0))
    args = ["train", "--db", str(db), *TINY_ARGS, "--steps", "300", "--threads", "2"]
    busy = runner.invoke(app, args)
    assert busy.exit_code == 0, busy.output
    assert f"--threads 2 asks for 2 cores and 1 of {cores} are free now" in busy.stderr
    assert Store(str(db)).get_run(1).config["threads"] == 1
    monkeypatch.setattr(os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    quiet = runner.invoke(app, [*args[:-1], str(cores)])
    assert quiet.exit_code == 0, quiet.output
    assert "free now" not in quiet.stderr
    assert Store(str(db)).get_run(2).config["threads"] == cores


def test_config_file_sets_values_and_cli_overrides_them(tmp_path: Path) -> None:
    exp = tmp_path / "exp.toml"
    exp.write_text(
        'env = "Pendulum-v1"\nsteps = 400\ngamma = 0.9\n[per_algo.multi]\nsigma0 = 0.05\n'
    )
    db = tmp_path / "runs.db"
    code, run_id = train(db, "--config", str(exp), "--algo", "multi", "--steps", "600")
    assert code == 0
    config = Store(str(db)).get_run(run_id).config
    assert (config["steps"], config["gamma"], config["sigma0"], config["agents"]) == (
        600,
        0.9,
        0.05,
        3,
    )


def test_runs_lists_and_filters_and_show_prints_one_run(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    assert train(db, "--algo", "ddpg", "--steps", "200")[0] == 0
    assert train(db, "--algo", "ddpg-param", "--steps", "200")[0] == 0
    listed = runner.invoke(app, ["runs", "--db", str(db)])
    assert listed.exit_code == 0, listed.output
    assert "ddpg-param" in listed.stdout and "2 run(s)" in listed.stdout
    only = runner.invoke(app, ["runs", "--db", str(db), "--algo", "ddpg-param"])
    assert "1 run(s)" in only.stdout
    shown = runner.invoke(app, ["show", "2", "--db", str(db)])
    assert shown.exit_code == 0, shown.output
    assert "ddpg-param on Pendulum-v1" in shown.stdout and " sigma0=0.1 " in shown.stdout


def test_mddpg_db_environment_variable_picks_the_database(tmp_path: Path) -> None:
    db = tmp_path / "env.db"
    result = runner.invoke(
        app, ["train", *TINY_ARGS, "--algo", "ddpg", "--steps", "200"], env={"MDDPG_DB": str(db)}
    )
    assert result.exit_code == 0, result.output
    assert rows(db, "select count(*) from runs") == [(1,)]


# ------------------------------------------------------------------ bad input
BAD_TRAIN = [
    (["--algo", "sac"], "--algo must be one of"),
    (["--env", "NoSuchEnv-v0"], "unknown env id"),
    (["--env", "CartPole-v1"], "Discrete action space"),
    (["--algo", "multi", "--agents", "-1"], "--agents must be at least 0"),
    (["--steps", "0"], "--steps must be greater than 0"),
    (["--steps", "-5"], "--steps must be greater than 0"),
    (["--algo", "multi", "--sigma0", "0"], "--sigma0 must be greater than 0"),
    (["--algo", "multi", "--alpha", "-1"], "--alpha must be greater than 0"),
    (["--algo", "multi", "--alpha", "1"], "--alpha must be greater than 1"),
    (["--algo", "ddpg", "--agents", "3"], "applies to multi only"),
    (["--algo", "ddpg-param", "--agents", "2"], "applies to multi only"),
    (["--algo", "ddpg", "--perturbed-training"], "--perturbed-training applies to multi only"),
    (["--algo", "ddpg-param", "--perturbed-training"], "--perturbed-training applies to multi"),
    (["--gamma", "nan"], "finite"),
    (["--device", "tpu"], "--device must be one of"),
    (["--steps", "100000000000000000000"], "--steps must be at most"),
    (["--algo", "multi", "--agents", "1000"], "--agents must be at most 256"),
    (["--tau", "inf"], "finite"),
    (["--tau", "2"], "must lie in (0, 1]"),
    (["--env", ""], "--env is empty"),
    (["--sigma-min", "0.5", "--sigma-max", "0.1"], "--sigma-min is above --sigma-max"),
    (["--distance-states", "both"], "--distance-states must be one of"),
    (["--precision", "fp16"], "--precision must be one of"),
    (["--resume", "1", "--seed", "10"], "drop --seed"),
    (["--resume", "99999999999999999999"], "no run with id"),
    (["--resume", "1"], "already finished"),
]


@pytest.mark.parametrize(("args", "message"), BAD_TRAIN)
def test_bad_train_input_is_one_line_and_writes_nothing(
    tmp_path: Path, args: list[str], message: str
) -> None:
    db = tmp_path / "runs.db"
    assert train(db, "--algo", "ddpg", "--steps", "200")[0] == 0  # an existing good run
    before = rows(db, "select * from runs")
    result = runner.invoke(app, ["train", "--db", str(db), *args])
    assert result.exit_code == 1, result.output
    assert message in result.stderr
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.output
    assert rows(db, "select * from runs") == before


def test_missing_directory_for_db_is_refused(tmp_path: Path) -> None:
    result = runner.invoke(
        app, ["train", "--db", str(tmp_path / "no" / "runs.db"), "--steps", "200"]
    )
    assert result.exit_code == 1
    assert "does not exist" in result.stderr and result.stderr.count("\n") == 1
    assert not (tmp_path / "no").exists()


def test_a_file_that_is_not_a_database_is_refused_and_left_alone(tmp_path: Path) -> None:
    notes = tmp_path / "notes.txt"
    notes.write_text("my precious notes\n" * 100)
    for command in (["train", "--steps", "200"], ["runs"], ["show", "1"]):
        result = runner.invoke(app, [*command, "--db", str(notes)])
        assert result.exit_code == 1, result.output
        assert "cannot open --db" in result.stderr and result.stderr.count("\n") == 1
    assert notes.read_text() == "my precious notes\n" * 100


@pytest.mark.parametrize("run_id", ["42", "0", "99999999999999999999"])
def test_unknown_run_id_is_refused(tmp_path: Path, run_id: str) -> None:
    db = tmp_path / "runs.db"
    assert train(db, "--algo", "ddpg", "--steps", "200")[0] == 0
    for command in ("show", "replay", "plot", "export"):
        result = runner.invoke(app, [command, run_id, "--db", str(db)])
        assert result.exit_code == 1, result.output
        assert f"no run with id {run_id}" in result.stderr and result.stderr.count("\n") == 1


def test_bad_experiment_files_are_refused(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    cases = {
        "unknown.toml": ("learning_rate = 0.1\n", "unknown setting 'learning_rate'"),
        "broken.toml": ("steps = = 3\n", "not valid TOML"),
        "wrongtype.toml": ('steps = "many"\n', "steps must be a whole number"),
    }
    for name, (text, message) in cases.items():
        (tmp_path / name).write_text(text)
        result = runner.invoke(app, ["train", "--db", str(db), "--config", str(tmp_path / name)])
        assert result.exit_code == 1, result.output
        assert message in result.stderr, result.stderr
    result = runner.invoke(app, ["train", "--db", str(db), "--config", str(tmp_path / "no.toml")])
    assert result.exit_code == 1 and "does not exist" in result.stderr
    assert not db.exists()


def test_bad_runs_filters_are_refused(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    result = runner.invoke(app, ["runs", "--db", str(db), "--status", "sleeping"])
    assert result.exit_code == 1 and "--status 'sleeping'" in result.stderr


@pytest.mark.parametrize("path", sorted(SETTINGS_DIR.glob("*.toml")), ids=lambda p: p.stem)
def test_shipped_experiment_files_load(path: Path) -> None:
    from mddpg_cli.config import build_config, load_experiment
    from mddpg_cli.settings import FILES

    for algo in ("ddpg", "ddpg-param", "multi"):
        config = build_config({**load_experiment(path, algo), "algo": algo})
        assert FILES[config.env] == path.name and config.steps > 0  # the file of its own env


@pytest.mark.parametrize(
    "args",
    [
        ["train", "--steps", "abc"],
        ["train", "--gamma", "high"],
        ["train", "--no-such-option"],
        ["show", "not-a-number"],
        ["plot", "--x", "minutes"],
        ["no-such-command"],
    ],
)
def test_usage_errors_are_one_line_with_exit_code_1_as_every_error(
    tmp_path: Path, args: list[str]
) -> None:
    result = runner.invoke(app, args)
    assert result.exit_code == 1, result.output
    assert result.stderr.startswith("error: ") and result.stderr.count("\n") == 1, result.stderr
    assert "--help" in result.stderr and "Traceback" not in result.output


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["runs", "--format", "xml"], "error: --format must be table, json or csv ("),
        (
            ["export", "--table", "logs"],
            "error: --table must be runs, episodes, agents, evals or eval_episodes (",
        ),
        (["plot", "--y", "reward"], "--y must be eval, train, sigma, distance, critic_loss or "),
    ],
)
def test_a_value_outside_an_option_s_choices_names_the_choices(
    args: list[str], message: str
) -> None:
    result = runner.invoke(app, args)
    assert result.exit_code == 1 and message in result.stderr, result.stderr
    assert "Value error" not in result.stderr and result.stderr.count("\n") == 1


@pytest.mark.parametrize(
    "args",
    [
        ["train", "--algo", "mult"],  # found by the settings
        ["export", "--table", "episode"],  # found by the option parser
        ["export-policy", "1", "--checkpoint", "worst"],
    ],
)
def test_a_value_outside_its_choices_exits_1_whoever_finds_it(
    tmp_path: Path, args: list[str]
) -> None:
    result = runner.invoke(app, [*args, "--db", str(tmp_path / "runs.db")])
    assert result.exit_code == 1, result.output
    assert result.stderr.startswith("error: ") and result.stderr.count("\n") == 1, result.stderr
    assert not (tmp_path / "runs.db").exists()


def test_a_negative_run_id_is_named_as_one_not_as_an_unknown_option() -> None:
    result = runner.invoke(app, ["show", "-1"])
    assert result.exit_code == 1
    assert result.stderr.startswith(
        "error: -1 is not a run id: run ids are 1 or more (`mddpg runs` lists them)"
    ), result.stderr


def test_an_unknown_group_points_to_the_command_that_lists_groups() -> None:
    sample = str(Path(__file__).resolve().parents[1] / "runs.db.sample")
    result = runner.invoke(app, ["export", "--group", "nope", "--out", "-", "--db", sample])
    assert result.exit_code == 1 and "`mddpg groups` lists the groups" in result.stderr


def test_an_absurd_learning_rate_ends_as_diverged_and_keeps_the_data(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    result = runner.invoke(
        app,
        [
            "train",
            "--db",
            str(db),
            *TINY_ARGS,
            "--algo",
            "ddpg",
            "--steps",
            "2000",
            "--critic-lr",
            "1e30",
            "--actor-lr",
            "1e30",
        ],
    )
    assert result.exit_code == 1
    assert "diverged" in result.stderr and "env step" in result.stderr
    ((status, message),) = rows(db, "select status, message from runs")
    assert status == "diverged" and "non-finite" in message and "env step" in message
    assert _integrity(db) == "ok"


def _integrity(db: Path) -> str:
    return rows(db, "PRAGMA integrity_check")[0][0]


def test_a_read_only_database_is_refused_for_writing_and_left_as_it_was(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    assert train(db, "--algo", "ddpg", "--steps", "200")[0] == 0
    with connected(db) as con:
        con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    before = db.read_bytes()
    read_only = f"sqlite:///file:{db}?mode=ro&uri=true"
    result = runner.invoke(app, ["train", "--db", read_only, *TINY_ARGS, "--steps", "200"])
    assert result.exit_code == 1
    assert "readonly database" in result.stderr and result.stderr.count("\n") == 1
    listed = runner.invoke(app, ["runs", "--db", read_only])
    assert listed.exit_code == 0 and "1 run(s)" in listed.stdout  # reading still works
    assert db.read_bytes() == before


@pytest.fixture
def small_disk(tmp_path: Path) -> Any:
    """A 2 MB tmpfs, as a disk that fills up (needs root; skipped elsewhere)."""
    import subprocess

    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mount)], capture_output=True
    )
    if done.returncode != 0:
        pytest.skip("mounting a tmpfs needs root")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=False)


def test_a_full_disk_is_one_line_and_leaves_the_database_sound(small_disk: Path) -> None:
    db = small_disk / "runs.db"
    assert train(db, "--algo", "ddpg", "--steps", "200")[0] == 0
    before = rows(db, "select id, status, env_steps from runs")
    filler = small_disk / "filler"
    try:  # fill the disk to the last block
        with open(filler, "wb", buffering=0) as f:
            while True:
                f.write(b"\0" * 4096)
    except OSError:
        pass
    result = runner.invoke(
        app, ["train", "--db", str(db), *TINY_ARGS, "--steps", "2000", "--eval-every", "200"]
    )
    assert result.exit_code == 1, result.output
    assert result.stderr.startswith("error: ") and "Traceback" not in result.output
    # full at SQLite's next write, or at the checkpoint file's: either says the disk is full
    assert re.fullmatch(
        r"error: (database error: database or disk is full; check that --db is writable, "
        r"its disk has space and its server is up|cannot write \S+: No space left on device)\n",
        result.stderr,
    ), result.stderr
    filler.unlink()
    assert rows(db, "PRAGMA integrity_check") == [("ok",)]
    assert rows(db, "select id, status, env_steps from runs")[: len(before)] == before


# ------------------------------------------------------------ output formats
def _stored_runs(db: Path) -> list[dict[str, Any]]:
    with connected(db) as con:
        con.row_factory = sqlite3.Row
        return [dict(r) for r in con.execute("select * from runs order by id")]


@pytest.fixture
def listed_db(tmp_path: Path) -> Path:
    """Three runs unlike each other: a long env id and a name, a plain one, and an
    interrupted one of a compare group."""
    import dataclasses

    from tests.conftest import tiny_config

    db = tmp_path / "runs.db"
    long_env = ("--algo", "ddpg-param", "--env", "InvertedDoublePendulum-v5")
    assert train(db, *long_env, "--steps", "200", "--name", "first try")[0] == 0
    assert train(db, "--algo", "ddpg", "--steps", "200")[0] == 0
    store = Store(str(db))
    config = dataclasses.asdict(tiny_config(algo="multi", env="HalfCheetah-v5"))
    run_id = store.create_run(config, device="cpu", group="compare-20250101-120000")
    store.finish_run(run_id, "interrupted")
    return db


def test_runs_json_has_every_run_as_stored(listed_db: Path) -> None:
    import json

    result = runner.invoke(app, ["runs", "--db", str(listed_db), "--format", "json"])
    assert result.exit_code == 0, result.output
    listed = json.loads(result.stdout)
    stored = _stored_runs(listed_db)
    assert [r["run_id"] for r in listed] == [r["id"] for r in stored] == [1, 2, 3]
    for got, row in zip(listed, stored, strict=True):
        for key in ("name", "group_name", "algo", "env_id", "seed", "status", "env_steps"):
            assert got[key] == row[key], key
        assert got["final_return"] == row["final_return"]
    assert listed[2]["group_name"] == "compare-20250101-120000"
    assert listed[2]["status"] == "interrupted"
    columns = [name for _, name, *_ in rows(listed_db, "pragma table_info(runs)")]
    assert sorted(listed[0]) == sorted("run_id" if c == "id" else c for c in columns)  # every one
    assert listed[2]["config"] == Store(str(listed_db)).get_run(3).config  # objects, not text


def test_runs_csv_has_a_header_and_one_row_per_run(listed_db: Path) -> None:
    import csv
    import io

    result = runner.invoke(app, ["runs", "--db", str(listed_db), "--format", "csv"])
    assert result.exit_code == 0, result.output
    rows_read = list(csv.DictReader(io.StringIO(result.stdout)))
    stored = _stored_runs(listed_db)
    assert [int(r["run_id"]) for r in rows_read] == [r["id"] for r in stored]
    assert [r["env_id"] for r in rows_read] == [r["env_id"] for r in stored]
    assert [r["name"] for r in rows_read] == ["first try", "", ""]
    assert float(rows_read[0]["final_return"]) == pytest.approx(stored[0]["final_return"])


def test_show_json_has_the_run_its_config_and_evaluations(listed_db: Path) -> None:
    import json

    result = runner.invoke(app, ["show", "1", "--db", str(listed_db), "--format", "json"])
    assert result.exit_code == 0, result.output
    shown = json.loads(result.stdout)
    assert (shown["run_id"], shown["env_id"], shown["name"]) == (
        1,
        "InvertedDoublePendulum-v5",
        "first try",
    )
    assert shown["config"] == Store(str(listed_db)).get_run(1).config
    evals = rows(listed_db, "select env_steps, mean_return from evaluations where run_id = 1")
    assert [(e["env_steps"], e["mean_return"]) for e in shown["evaluations"]] == evals


def test_show_csv_is_one_row_with_the_config(listed_db: Path) -> None:
    import csv
    import io
    import json

    result = runner.invoke(app, ["show", "2", "--db", str(listed_db), "--format", "csv"])
    assert result.exit_code == 0, result.output
    (row,) = list(csv.DictReader(io.StringIO(result.stdout)))
    assert (row["run_id"], row["algo"]) == ("2", "ddpg")
    assert json.loads(row["config"])["hidden"] == 32


def test_runs_table_shows_the_group_column_when_runs_differ_in_it(listed_db: Path) -> None:
    result = runner.invoke(app, ["runs", "--db", str(listed_db)])
    assert result.exit_code == 0, result.output
    header = next(line for line in result.stdout.splitlines() if line.startswith("id "))
    assert "group" in header and "name" in header
    assert "compare-20250101-120000" in result.stdout


def test_runs_table_leaves_out_an_all_empty_name_column(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    assert train(db, "--algo", "ddpg", "--steps", "200")[0] == 0
    result = runner.invoke(app, ["runs", "--db", str(db)])
    header = next(line for line in result.stdout.splitlines() if line.startswith("id "))
    assert "name" not in header and "group" not in header


def test_runs_table_fits_80_columns_of_a_real_terminal_uncut(listed_db: Path) -> None:
    from tests.terminal import in_terminal

    code, lines = in_terminal(["runs", "--db", str(listed_db)], columns=80)
    screen = "\n".join(lines)
    assert code == 0, screen
    assert max(len(line) for line in lines) <= 80, screen
    assert "…" not in screen
    for run in _stored_runs(listed_db):  # each run's identity whole, on one line
        assert any(
            line.split()[:2] == [str(run["id"]), run["algo"]]
            and f" {run['env_id']} " in line
            and f" {run['status']} " in line
            for line in lines
        ), (run["id"], screen)


@pytest.mark.parametrize("command", [["groups"], ["show", "1"]])
def test_other_tables_fit_80_columns_of_a_real_terminal(
    listed_db: Path, command: list[str]
) -> None:
    from tests.terminal import in_terminal

    code, lines = in_terminal([*command, "--db", str(listed_db)], columns=80)
    assert code == 0, "\n".join(lines)
    # show's config and versions wrap as key=value pairs (JSON has them for a script)
    assert max(len(line) for line in lines) <= 80, "\n".join(lines)
    assert "…" not in "\n".join(lines)


def test_piped_output_takes_its_width_from_columns(listed_db: Path) -> None:
    import os
    import subprocess
    import sys

    command = [sys.executable, "-m", "mddpg_cli.cli", "show", "1", "--db", str(listed_db)]
    env = {**os.environ, "COLUMNS": "60"}
    shown = subprocess.run(command, capture_output=True, text=True, env=env, check=True)
    lines = shown.stdout.splitlines()
    assert max(len(line) for line in lines) <= 60, shown.stdout
    assert any(line.startswith("config: ") for line in lines)
    assert "hidden=" in shown.stdout and "torch=" in shown.stdout


def test_groups_lists_each_group_with_its_run_counts(tmp_path: Path) -> None:
    import dataclasses
    import json

    from tests.conftest import tiny_config

    db = tmp_path / "runs.db"
    store = Store(str(db))
    for group, seed, status in [("a", 0, "finished"), ("a", 1, "failed"), ("b", 0, "finished")]:
        config = dataclasses.asdict(tiny_config(algo="ddpg", seed=seed))
        store.finish_run(store.create_run(config, device="cpu", group=group), status)
    store.create_run(dataclasses.asdict(tiny_config()), device="cpu")  # in no group
    result = runner.invoke(app, ["groups", "--db", str(db), "--format", "json"])
    assert result.exit_code == 0, result.output
    listed = {g["group_name"]: (g["runs"], g["finished"]) for g in json.loads(result.stdout)}
    assert listed == {"a": (2, 1), "b": (1, 1)}
    table = runner.invoke(app, ["groups", "--db", str(db)])
    assert "2 group(s)" in table.stdout


def test_a_missing_group_points_to_mddpg_groups(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    Store(str(db))  # an existing database: a missing one is refused as such first
    result = runner.invoke(app, ["compare", "--report", "--group", "nope", "--db", str(db)])
    assert result.exit_code == 1
    assert "no runs in group 'nope'" in result.stderr
    assert "`mddpg groups` lists the groups" in result.stderr


# ------------------------------------------------------------------- help
def _help(*command: str) -> str:
    result = runner.invoke(app, [*command, "--help"], env={"COLUMNS": "80"})
    assert result.exit_code == 0, result.output
    return result.stdout


@pytest.mark.parametrize(
    ("command", "flag"),
    [
        ([], "--help"),
        ([], "--version"),
        (["train"], "--critic-layer-norm"),
        (["replay"], "--render"),
        (["compare"], "--report"),
        (["compare"], "--resume"),
    ],
)
def test_help_shows_no_value_type_after_a_flag(command: list[str], flag: str) -> None:
    text = _help(*command)
    assert "<bool>" not in text
    line = next(line for line in text.splitlines() if line.startswith(f"│ {flag} "))
    assert not line.split(flag, 1)[1].split()[0].startswith("<"), line


@pytest.mark.parametrize("command", ["train", "runs"])
def test_algo_help_lists_the_choices(command: str) -> None:
    assert "<ddpg|ddpg-param|multi>" in _help(command)


@pytest.mark.parametrize("command", ["train", "runs", "compare", "export", "plot", "replay"])
def test_defaults_are_written_one_way(command: str) -> None:
    text = _help(command)
    assert "(default:" not in text
    if command == "train":
        assert "[default: 0.99]" in text  # --gamma


def test_hyper_parameter_help_keeps_a_readable_width_at_80_columns() -> None:
    (line,) = [line for line in _help("train").splitlines() if "--gamma" in line]
    assert len(line) <= 80 and line.index("Discount") <= 80 - 30, line


def test_perturbed_training_help_explains_itself_without_outside_files() -> None:
    text = " ".join(_help("train").split())
    assert "DESIGN" not in text and "piles up" in text and "318" in text


def test_bare_mddpg_prints_the_help_and_exits_cleanly() -> None:
    result = runner.invoke(app, [])
    assert result.exit_code == 0, result.output
    assert "Commands" in result.stdout and "error" not in result.output


def test_version_prints_the_package_version() -> None:
    from mddpg_cli import __version__

    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and result.stdout.strip() == f"mddpg {__version__}"


def test_shell_completion_completes_command_names() -> None:
    result = runner.invoke(
        app,
        [],
        prog_name="mddpg",
        env={"_MDDPG_COMPLETE": "complete_bash", "COMP_WORDS": "mddpg gro", "COMP_CWORD": "1"},
    )
    assert result.exit_code == 0, result.output
    assert "groups" in result.stdout and "train" not in result.stdout


# ----------------------------------------------------------------- train small things
def test_the_progress_bar_ends_on_the_stored_episode_count(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    result = runner.invoke(
        app, ["train", "--db", str(db), *TINY_ARGS, "--algo", "ddpg", "--steps", "1200"]
    )
    assert result.exit_code == 0, result.output
    ((episodes,),) = rows(db, "select episodes from runs")
    assert episodes == 6 and f"ep {episodes} " in result.stderr, result.stderr


def test_a_switch_turned_on_by_an_experiment_file_can_be_turned_off(tmp_path: Path) -> None:
    exp = tmp_path / "exp.toml"
    exp.write_text("critic_layer_norm = true\n")
    db = tmp_path / "runs.db"
    code, run_id = train(
        db, "--config", str(exp), "--algo", "ddpg", "--steps", "200", "--no-critic-layer-norm"
    )
    assert code == 0
    assert Store(str(db)).get_run(run_id).config["critic_layer_norm"] is False
    code, run_id = train(db, "--config", str(exp), "--algo", "ddpg", "--steps", "200")
    assert Store(str(db)).get_run(run_id).config["critic_layer_norm"] is True


def test_a_switch_and_its_opposite_together_are_refused(tmp_path: Path) -> None:
    result = runner.invoke(
        app,
        ["train", "--db", str(tmp_path / "r.db"), "--critic-layer-norm", "--no-critic-layer-norm"],
    )
    assert result.exit_code == 1 and "not both" in result.stderr


def test_replay_of_a_missing_policy_suggests_the_other_kind(tmp_path: Path) -> None:
    import dataclasses

    from tests.conftest import tiny_config

    db = tmp_path / "runs.db"
    store = Store(str(db))
    run_id = store.create_run(dataclasses.asdict(tiny_config(algo="ddpg")), device="cpu")
    store.finish_run(run_id, "interrupted")
    for kind, other in (("best", "final"), ("final", "best")):
        result = runner.invoke(app, ["replay", str(run_id), "--checkpoint", kind, "--db", str(db)])
        assert result.exit_code == 1, result.output
        assert f"try --checkpoint {other}" in result.stderr, result.stderr


def test_runs_refuses_an_unknown_algo(tmp_path: Path) -> None:
    result = runner.invoke(app, ["runs", "--db", str(tmp_path / "r.db"), "--algo", "sac"])
    assert result.exit_code == 1 and "--algo 'sac'" in result.stderr


def test_train_s_summary_and_show_give_the_same_wall_time_and_rate(tmp_path: Path) -> None:
    db = str(tmp_path / "runs.db")
    trained = runner.invoke(app, ["train", "--db", db, *TINY_CLI, "--steps", "300"])
    shown = runner.invoke(app, ["show", "1", "--db", db])
    assert trained.exit_code == 0 and shown.exit_code == 0, trained.output + shown.output

    def row(text: str, key: str) -> str:
        return next(line for line in text.splitlines() if f" {key} " in line).split("│")[2]

    for key in ("wall time", "env steps/s"):
        assert row(trained.stdout, key).strip() == row(shown.stdout, key).strip(), key


def _damage(db: Path, table: str | None) -> None:
    """Overwrite the root page of `table` (None: every page but the first) with junk."""
    with connected(db) as con:
        size = con.execute("pragma page_size").fetchone()[0]
        pages = con.execute("pragma page_count").fetchone()[0]
        found = con.execute("select rootpage from sqlite_master where name = ?", (table,))
        roots = [r for (r,) in found] if table else list(range(2, pages + 1))
    con.close()
    data = bytearray(db.read_bytes())
    for page in roots:  # pages count from 1
        data[(page - 1) * size : page * size] = b"\x55" * size
    db.write_bytes(bytes(data))


@pytest.mark.parametrize(
    ("table", "args", "says"),
    [
        (None, ["runs"], "error: --db {db} is damaged (SQLite: database disk image is malformed)"),
        (
            "episodes",
            ["export", "1", "--table", "episodes", "--out", "-"],
            "error: the --db file (DB) is damaged (SQLite: database disk image is malformed)",
        ),
    ],
)
def test_a_damaged_database_is_named_damaged_with_how_to_recover_it(
    tmp_path: Path, table: str | None, args: list[str], says: str
) -> None:
    db = tmp_path / "runs.db"
    cli = [sys.executable, "-m", "mddpg_cli.cli"]  # processes of their own: no open engine
    made = subprocess.run([*cli, "train", "--db", str(db), *TINY_ARGS, "--steps", "300"])
    assert made.returncode == 0 and not Path(f"{db}-wal").exists()  # all in the file
    _damage(db, table)
    before = db.read_bytes()
    result = subprocess.run([*cli, *args, "--db", str(db)], capture_output=True, text=True)
    assert result.returncode == 1 and result.stderr.count("\n") == 1, result.stderr
    assert result.stderr.startswith(says.format(db=db)), result.stderr
    assert ".recover | sqlite3 recovered.db" in result.stderr
    assert db.read_bytes() == before  # nothing written to it


def test_the_package_names_its_license_and_ships_the_text() -> None:
    from importlib.metadata import metadata

    root = Path(__file__).resolve().parents[1]
    assert metadata("mddpg")["License-Expression"] == "MIT"
    assert (root / "LICENSE").read_text().startswith("MIT License\n")
    assert "## 0.1.0" in (root / "CHANGELOG.md").read_text()
