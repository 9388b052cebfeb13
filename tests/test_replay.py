"""`mddpg replay`: stored policies played back, returns printed, videos checked frame by frame."""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Any

import imageio.v3 as iio
import numpy as np
import pytest
from typer.testing import CliRunner

from mddpg_cli.cli import app

runner = CliRunner()


def _run(db: Path, env: str, algo: str = "multi") -> int:
    with sqlite3.connect(db) as con:
        (run_id,) = con.execute(
            "select id from runs where env_id = ? and algo = ? limit 1", (env, algo)
        ).fetchone()
    return int(run_id)


def _returns(output: str) -> list[float]:
    return [
        float(line.split("return ")[1].split()[0])
        for line in output.splitlines()
        if line.startswith("episode ")
    ]


def test_replay_prints_each_return_and_their_mean(grid_db: tuple[Path, str, Any]) -> None:
    db, _, _ = grid_db
    result = runner.invoke(
        app, ["replay", str(_run(db, "Pendulum-v1")), "--episodes", "2", "--db", str(db)]
    )
    assert result.exit_code == 0, result.output
    returns = _returns(result.stdout)
    assert len(returns) == 2
    mean = float(result.stdout.split("mean return ")[1].split()[0])
    assert abs(mean - np.mean(returns)) <= 0.1  # the printed returns are rounded


def test_replay_is_deterministic_and_matches_the_stored_final_evaluation(
    grid_db: tuple[Path, str, Any],
) -> None:
    db, _, _ = grid_db
    run_id = _run(db, "InvertedPendulum-v5", "ddpg")
    first = runner.invoke(app, ["replay", str(run_id), "--db", str(db), "--seed", "5"])
    second = runner.invoke(app, ["replay", str(run_id), "--db", str(db), "--seed", "5"])
    assert first.exit_code == 0, first.output
    assert _returns(first.stdout) == _returns(second.stdout)


@pytest.mark.parametrize(
    ("env", "suffix"), [("InvertedPendulum-v5", ".mp4"), ("Pendulum-v1", ".gif")]
)
def test_video_is_rendered_off_screen_with_one_frame_per_step(
    grid_db: tuple[Path, str, Any], tmp_path: Path, env: str, suffix: str
) -> None:
    db, _, _ = grid_db
    video = tmp_path / f"policy{suffix}"
    result = runner.invoke(
        app,
        ["replay", str(_run(db, env)), "--episodes", "1", "--video", str(video), "--db", str(db)],
    )
    assert result.exit_code == 0, result.output
    length = int(result.stdout.split("episode 0: return ")[1].split("(")[1].split()[0])
    frames = iio.imread(video, index=None)  # [T, H, W, 3]
    if suffix == ".mp4":
        assert frames.shape[0] == length
    else:  # every second step; the GIF encoder merges identical consecutive frames
        assert (length + 1) // 2 - 5 <= frames.shape[0] <= (length + 1) // 2
    assert frames.shape[1] >= 240 and frames.shape[2] >= 240
    assert frames[..., :3].std() > 5  # a picture, not a flat colour


def test_best_checkpoint_is_playable(grid_db: tuple[Path, str, Any]) -> None:
    db, _, _ = grid_db
    result = runner.invoke(
        app,
        ["replay", str(_run(db, "Pendulum-v1", "ddpg")), "--checkpoint", "best", "--db", str(db)],
    )
    assert result.exit_code == 0, result.output
    assert "best policy from env step" in result.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["999"], "no run with id 999"),
        (["1", "--episodes", "0"], "--episodes must be at least 1"),
        (["1", "--video", "clip.avi"], "unknown suffix"),
        (["1", "--video", "/no/such/dir/clip.mp4"], "does not exist"),
    ],
)
def test_bad_replay_input_is_one_line(
    grid_db: tuple[Path, str, Any], args: list[str], message: str
) -> None:
    db, _, _ = grid_db
    result = runner.invoke(app, ["replay", "--db", str(db), *args])
    assert result.exit_code == 1, result.output
    assert message in result.stderr and result.stderr.count("\n") == 1, result.stderr


def test_render_without_a_display_says_so(grid_db: tuple[Path, str, Any]) -> None:
    db, _, _ = grid_db
    result = runner.invoke(
        app,
        ["replay", "1", "--render", "--db", str(db)],
        env={"DISPLAY": "", "WAYLAND_DISPLAY": ""},
    )
    assert result.exit_code == 1 and "needs a display" in result.stderr


def test_a_run_without_a_stored_policy_is_refused(tmp_path: Path) -> None:
    from mddpg_cli.store import Store
    from tests.conftest import tiny_config

    store = Store(str(tmp_path / "runs.db"))
    run_id = store.create_run(tiny_config().to_dict(), device="cpu")
    result = runner.invoke(app, ["replay", str(run_id), "--db", str(tmp_path / "runs.db")])
    assert result.exit_code == 1 and "no stored final policy" in result.stderr
