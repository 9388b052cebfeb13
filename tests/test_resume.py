"""Runs survive Ctrl-C, SIGTERM and kill -9, and resume bit for bit."""

from __future__ import annotations

import os
import random
import re
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mddpg_cli.trainer import StopRequested
from tests.conftest import TINY_CLI, ListSink, connected, solo

SETTINGS = dict(algo="multi", env="Pendulum-v1", steps=2400, eval_every=500, checkpoint_every=600)


def _returns(sink: ListSink) -> list[tuple[list[float], float | None, float | None]]:
    return [(r.returns, r.sigma, r.distance) for r in sink.episodes]


def test_a_run_resumed_from_its_checkpoint_equals_one_never_stopped() -> None:
    reference = ListSink()
    solo(**SETTINGS).run([reference])

    first = ListSink()
    stopping = solo(**SETTINGS)

    def stop_soon(_run: int, p) -> None:  # type: ignore[no-untyped-def]
        if p.env_steps >= 900:
            stopping.request_stop()

    with pytest.raises(StopRequested):
        stopping.run([first], progress=stop_soon)
    assert first.episodes[-1].env_steps == 1200  # it finished the episode it was in
    resumed = solo(**SETTINGS)
    resumed.runs[0].restore(first.checkpoints[-1])
    second = ListSink()
    resumed.run([second])
    assert _returns(first) + _returns(second) == _returns(reference)
    assert [e.returns for e in first.evaluations + second.evaluations] == [
        e.returns for e in reference.evaluations
    ]


def test_periodic_checkpoints_are_taken_at_episode_ends() -> None:
    sink = ListSink()
    solo(**SETTINGS).run([sink])
    assert [c["counters"]["env_steps"] for c in sink.checkpoints] == [600, 1200, 1800]


# ------------------------------------------------------------ real processes
CLI = [
    sys.executable,
    "-m",
    "mddpg_cli.cli",
    "train",
    "--algo",
    "multi",
    "--env",
    "Pendulum-v1",
    "--steps",
    "4800",  # 8 episodes: a stop after at most 3 episodes and 0.5 s comes before the end
    *TINY_CLI,
    "--eval-every",
    "600",
    "--checkpoint-every",
    "600",
]


def _episode_returns(db: Path, run_id: int) -> list[tuple[int, int, float]]:
    with connected(db) as con:
        return con.execute(
            "select episode, agent, episode_return from agent_episodes where "
            "run_id = ? order by episode, agent",
            (run_id,),
        ).fetchall()


def _status(db: Path, run_id: int) -> str:
    with connected(db) as con:
        return con.execute("select status from runs where id = ?", (run_id,)).fetchone()[0]


def _integrity(db: Path) -> str:
    with connected(db) as con:
        return con.execute("PRAGMA integrity_check").fetchone()[0]


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> list[tuple[int, int, float]]:
    db = tmp_path_factory.mktemp("ref") / "runs.db"
    subprocess.run([*CLI, "--db", str(db)], check=True, capture_output=True)
    return _episode_returns(db, 1)


def _default_sigint() -> None:
    """Children of a background job inherit an ignored SIGINT; a terminal's Ctrl-C is not."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(db: Path, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [*CLI, "--db", str(db), *extra],
        preexec_fn=_default_sigint,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for_episodes(db: Path, count: int, proc: subprocess.Popen[str]) -> None:
    """Until `count` episodes are stored, however long a busy machine takes (or the
    command ended: what follows then fails on what it left)."""
    while proc.poll() is None:
        if db.exists():
            try:
                with connected(db) as con:
                    done = con.execute("select count(*) from episodes").fetchone()[0]
                if done >= count:
                    return
            except sqlite3.OperationalError:
                pass
        time.sleep(0.05)


def _resume(db: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "mddpg_cli.cli", "train", "--resume", "1", "--db", str(db)],
        capture_output=True,
        text=True,
    )


@pytest.mark.parametrize("trial", range(3))
def test_ctrl_c_saves_a_checkpoint_and_resume_matches_an_unstopped_run(
    tmp_path: Path, reference: list[tuple[int, int, float]], trial: int
) -> None:
    db = tmp_path / "runs.db"
    proc = _start(db)
    _wait_for_episodes(db, random.Random(trial).randint(0, 3), proc)
    time.sleep(random.Random(trial).uniform(0.0, 0.5))
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "resume it with: mddpg train --resume 1" in err
    assert _status(db, 1) == "interrupted" and _integrity(db) == "ok"
    resumed = _resume(db)
    assert resumed.returncode == 0, resumed.stderr
    assert _status(db, 1) == "finished"
    assert _episode_returns(db, 1) == reference


def test_sigterm_stops_like_ctrl_c(tmp_path: Path, reference: list[tuple[int, int, float]]) -> None:
    db = tmp_path / "runs.db"
    proc = _start(db)
    _wait_for_episodes(db, 2, proc)
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=120)
    assert proc.returncode == 130 and _status(db, 1) == "interrupted"
    assert _resume(db).returncode == 0
    assert _episode_returns(db, 1) == reference


@pytest.mark.parametrize("trial", range(3))
def test_kill_9_leaves_a_sound_database_and_the_run_resumes_exactly(
    tmp_path: Path, reference: list[tuple[int, int, float]], trial: int
) -> None:
    db = tmp_path / "runs.db"
    proc = _start(db)
    _wait_for_episodes(db, 1 + trial, proc)
    time.sleep(random.Random(10 + trial).uniform(0.0, 0.4))
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=60)
    assert _integrity(db) == "ok"
    with connected(db) as con:
        written = con.execute("select count(*) from episodes").fetchone()[0]
    assert written >= 1 + trial and _status(db, 1) == "running"
    listed = subprocess.run(
        [sys.executable, "-m", "mddpg_cli.cli", "runs", "--db", str(db)],
        capture_output=True,
        text=True,
    )
    assert listed.returncode == 0 and _status(db, 1) == "interrupted"
    resumed = _resume(db)
    assert resumed.returncode == 0, resumed.stderr
    assert _episode_returns(db, 1) == reference


def test_a_live_run_is_never_marked_interrupted(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    proc = _start(db, "--steps", "1000000")
    try:
        _wait_for_episodes(db, 1, proc)
        listed = subprocess.run(
            [sys.executable, "-m", "mddpg_cli.cli", "runs", "--db", str(db)],
            capture_output=True,
            text=True,
        )
        assert listed.returncode == 0 and _status(db, 1) == "running"
        resumed = _resume(db)
        assert resumed.returncode == 1 and "still running" in resumed.stderr
    finally:
        proc.kill()
        proc.communicate()


def _train_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "mddpg_cli.cli", "train", *args], capture_output=True, text=True
    )


def test_resume_refuses_finished_runs_and_extra_settings(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    subprocess.run([*CLI, "--steps", "300", "--db", str(db)], check=True, capture_output=True)
    for more in ([], ["--steps", "900"]):  # no advice to give a budget it cannot train to
        done = _train_cli("--resume", "1", *more, "--db", str(db))
        assert done.returncode == 1 and done.stderr.splitlines() == [
            "error: run 1 already finished and kept no final checkpoint, so it cannot train "
            "on; train runs you may continue with --keep-checkpoint."
        ]
    extra = _train_cli("--resume", "1", "--seed", "3", "--db", str(db))
    assert extra.returncode == 1 and "drop --seed" in extra.stderr
    assert not (tmp_path / "runs.db.checkpoints").exists()  # removed on finish, folder too


def test_a_finished_run_with_a_checkpoint_says_how_to_train_on_and_checks_the_budget(
    tmp_path: Path,
) -> None:
    db = tmp_path / "runs.db"
    args = ["--algo", "ddpg", "--env", "Pendulum-v1", *TINY_CLI, "--eval-every", "200"]
    first = _train_cli(
        *args, "--steps", "400", "--keep-checkpoint", "--compile", "on", "--db", str(db)
    )
    assert first.returncode == 0, first.stderr
    done = _resume(db)
    assert done.returncode == 1 and "already finished" in done.stderr and "--steps N" in done.stderr
    smaller = _train_cli("--resume", "1", "--steps", "10", "--db", str(db))
    assert smaller.returncode == 1  # one line: nothing said of compiling what will not train
    assert smaller.stderr.splitlines() == [
        "error: --steps 10 is not beyond run 1's 400 env steps; give a larger budget."
    ]
    longer = _train_cli("--resume", "1", "--steps", "600", "--db", str(db))
    assert longer.returncode == 0, longer.stderr
    assert longer.stderr.startswith("compiling the update")  # before the compile's wait


def test_a_finished_run_with_its_kept_checkpoint_trains_on_to_a_larger_budget(
    tmp_path: Path,
) -> None:
    db = tmp_path / "runs.db"
    args = ["--algo", "ddpg", "--env", "Pendulum-v1", *TINY_CLI, "--eval-every", "200"]
    first = _train_cli(*args, "--steps", "600", "--keep-checkpoint", "--db", str(db))
    assert first.returncode == 0, first.stderr
    assert list((tmp_path / "runs.db.checkpoints").glob("run-1/checkpoint.pt"))
    longer = _train_cli("--resume", "1", "--steps", "1000", "--db", str(db))
    assert longer.returncode == 0, longer.stderr
    with connected(db) as con:
        status, budget, steps = con.execute(
            "select status, budget, env_steps from runs where id = 1"
        ).fetchone()
        ends = [e for (e,) in con.execute("select env_steps from episodes order by idx")]
        evals = [e for (e,) in con.execute("select env_steps from evaluations order by idx")]
        kinds = {k for (k,) in con.execute("select kind from policies")}
    assert (status, budget, steps) == ("finished", 1000, 1000)
    assert ends == [200, 400, 600, 800, 1000]  # one run, its episodes in order
    assert evals == [200, 400, 600, 800, 1000]  # the first budget's final one stays
    assert kinds == {"final", "best"}
    # Trained on in one go, the same run gives the same episodes.
    again = _train_cli(*args, "--steps", "1000", "--db", str(tmp_path / "again.db"))
    assert again.returncode == 0, again.stderr
    with connected(db) as a, connected(tmp_path / "again.db") as b:
        query = "select episode_return from episodes order by idx"
        assert a.execute(query).fetchall() == b.execute(query).fetchall()


def test_trained_on_from_an_episode_end_it_is_as_if_trained_in_one_go(tmp_path: Path) -> None:
    args = ["--algo", "ddpg", "--env", "Pendulum-v1", *TINY_CLI, "--eval-every", "400"]
    split, whole = tmp_path / "split.db", tmp_path / "whole.db"
    first = _train_cli(*args, "--steps", "800", "--keep-checkpoint", "--db", str(split))
    assert first.returncode == 0, first.stderr
    on = _train_cli("--resume", "1", "--steps", "1600", "--db", str(split))
    assert on.returncode == 0, on.stderr
    assert _train_cli(*args, "--steps", "1600", "--db", str(whole)).returncode == 0
    queries = [
        "select idx, env_steps, episode_return, sigma from episodes order by idx",
        "select idx, env_steps, mean_return from evaluations order by idx",  # none extra
        "select evaluation, episode, episode_return, length from eval_episodes order by 1, 2",
        "select kind, env_steps, eval_return, params from policies order by kind",
    ]
    with connected(split) as a, connected(whole) as b:
        for query in queries:
            assert a.execute(query).fetchall() == b.execute(query).fetchall(), query
        assert [e for (_, e, _) in a.execute(queries[1])] == [400, 800, 1200, 1600]
        assert len(a.execute(queries[2]).fetchall()) == 4  # one episode per evaluation


def test_training_on_a_run_whose_budget_cut_an_episode_is_refused(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    args = ["--algo", "ddpg", "--env", "Pendulum-v1", *TINY_CLI, "--eval-every", "0"]
    first = _train_cli(*args, "--steps", "700", "--keep-checkpoint", "--db", str(db))
    assert first.returncode == 0, first.stderr
    on = _train_cli("--resume", "1", "--steps", "1000", "--db", str(db))
    assert on.returncode == 1 and len(on.stderr.strip().splitlines()) == 1, on.stderr
    assert "cut its last episode short" in on.stderr and "--steps 1000" in on.stderr
    with connected(db) as con:
        assert con.execute("select status, env_steps from runs").fetchall() == [("finished", 700)]


GRID = [
    sys.executable,
    "-m",
    "mddpg_cli.cli",
    "compare",
    "--envs",
    "Pendulum-v1",
    "--algos",
    "ddpg,multi",
    "--seeds",
    "2",
    "--steps",
    "1800",
    "--jobs",
    "1",
    "--group",
    "g",
    "--set",
    "hidden=32",
    "--set",
    "batch_size=32",
    "--set",
    "learning_starts=64",
    "--set",
    "eval_every=600",
    "--set",
    "eval_episodes=1",
    "--set",
    "checkpoint_every=600",
]


def _group_returns(db: Path) -> list[tuple[str, int, int, int, float]]:
    with connected(db) as con:
        return con.execute(
            "select r.algo, r.seed, a.episode, a.agent, a.episode_return from agent_episodes a "
            "join runs r on r.id = a.run_id order by r.algo, r.seed, a.episode, a.agent"
        ).fetchall()


def test_an_interrupted_compare_group_resumes_to_the_same_results(tmp_path: Path) -> None:
    # --jobs 1: the grid is one pack of its 4 runs. multi's 3 agents spend the budget in a
    # third of ddpg's agent steps, so the multi runs finish while the ddpg runs train on.
    reference = tmp_path / "reference.db"
    subprocess.run(
        [*GRID, "--db", str(reference), "--out", str(tmp_path / "r.png")],
        check=True,
        capture_output=True,
    )
    db = tmp_path / "runs.db"
    proc = subprocess.Popen(
        [*GRID, "--db", str(db), "--out", str(tmp_path / "a.png")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        preexec_fn=_default_sigint,
    )
    while proc.poll() is None:  # until some runs of the pack are done, the others under way
        time.sleep(0.1)
        try:
            with connected(db) as con:
                statuses = {s for (s,) in con.execute("select status from runs")}
        except sqlite3.OperationalError:
            continue
        if statuses == {"finished", "running"}:
            break
    os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C reaches the parent and its workers
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    with connected(db) as con:
        ended = con.execute("select algo, status, pack from runs order by id").fetchall()
    assert [(algo, status) for algo, status, _ in ended] == [
        ("ddpg", "interrupted"),
        ("ddpg", "interrupted"),
        ("multi", "finished"),
        ("multi", "finished"),
    ], err
    assert len({pack for _, _, pack in ended}) == 1 and ended[0][2] is not None
    again = subprocess.run(
        [*GRID, "--resume", "--db", str(db), "--out", str(tmp_path / "b.png")],
        capture_output=True,
        text=True,
    )
    assert again.returncode == 0, again.stderr
    said = " ".join(again.stderr.split())  # rich wraps the line
    assert "2 kept, 2 resumed) in 1 pack(s)" in said  # the interrupted runs resume together
    for run_id in (1, 2):  # each says from where
        assert re.search(rf"resuming run {run_id} \(Pendulum-v1 ddpg seed \d\) from its "
                         r"checkpoint at [\d,]+ of 1,800 env steps", said), said  # fmt: skip
    with connected(db) as con:
        assert [s for (s,) in con.execute("select status from runs")] == ["finished"] * 4
    assert _group_returns(db) == _group_returns(reference)


def test_concurrent_writers_and_readers_never_see_a_locked_database(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from mddpg_cli.cli import app
    from mddpg_cli.store import Store

    db = tmp_path / "runs.db"
    Store(str(db))
    writers = [_start(db, "--steps", "2400", "--seed", str(seed)) for seed in range(2)]
    runner, reads = CliRunner(), 0
    try:
        while any(w.poll() is None for w in writers):
            for command in (["runs"], ["show", "1"], ["show", "2"]):
                result = runner.invoke(app, [*command, "--db", str(db)])
                if result.exit_code == 1 and "no run with id" in result.stderr:
                    continue  # the second writer has not created its run yet
                assert result.exit_code == 0, result.output
                assert "locked" not in result.output
                reads += 1
            for run in Store(str(db)).runs():  # a run's totals never run ahead of its rows
                with connected(db) as con:
                    (count,) = con.execute(
                        "select count(*) from episodes where run_id = ?", (run.id,)
                    ).fetchone()
                assert count >= run.episodes
    finally:
        outputs = [w.communicate(timeout=120) for w in writers]
    assert [w.returncode for w in writers] == [0, 0], outputs
    assert reads > 10
    assert [_status(db, i) for i in (1, 2)] == ["finished", "finished"] and _integrity(db) == "ok"
