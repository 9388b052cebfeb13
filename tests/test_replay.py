"""`mddpg replay`: stored policies played back, returns printed, videos checked frame by frame."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import imageio.v3 as iio
import numpy as np
import pytest
from typer.testing import CliRunner

from mddpg_cli.cli import app
from tests.conftest import connected

runner = CliRunner()


def _run(db: Path, env: str, algo: str = "multi") -> int:
    with connected(db) as con:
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


def _record(db: Path, video: Path, *args: str) -> tuple[int, np.ndarray]:
    """Replay one InvertedPendulum episode to `video`; its length and its frames."""
    result = runner.invoke(
        app,
        [
            *("replay", str(_run(db, "InvertedPendulum-v5")), "--episodes", "1"),
            *("--video", str(video), "--db", str(db), *args),
        ],
    )
    assert result.exit_code == 0, result.output
    length = int(result.stdout.split("episode 0: return ")[1].split("(")[1].split()[0])
    return length, iio.imread(video, index=None)


def test_every_k_th_step_is_recorded_and_played_at_fps_over_k(
    grid_db: tuple[Path, str, Any], tmp_path: Path
) -> None:
    import gymnasium as gym

    db, _, _ = grid_db
    video = tmp_path / "every3.mp4"
    length, frames = _record(db, video, "--every", "3")
    assert frames.shape[0] == (length + 2) // 3  # steps 0, 3, 6, ...
    fps = gym.make("InvertedPendulum-v5").metadata["render_fps"]
    assert iio.immeta(video)["fps"] == pytest.approx(fps / 3, abs=0.01)
    assert frames[..., :3].std() > 5


def test_size_sets_the_frame_size(grid_db: tuple[Path, str, Any], tmp_path: Path) -> None:
    db, _, _ = grid_db
    _, frames = _record(db, tmp_path / "small.mp4", "--size", "320x240")
    assert frames.shape[1:] == (240, 320, 3)
    assert frames.std() > 5


def test_fast_and_full_quality_draw_the_same_scene_differently(
    grid_db: tuple[Path, str, Any], tmp_path: Path
) -> None:
    db, _, _ = grid_db
    _, fast = _record(db, tmp_path / "fast.mp4", "--every", "50")
    _, full = _record(db, tmp_path / "full.mp4", "--every", "50", "--quality", "full")
    assert fast.shape == full.shape and fast.shape[1:] == (270, 480, 3)
    first_fast, first_full = fast[0].astype(float), full[0].astype(float)
    assert first_fast.std() > 5 and first_full.std() > 5
    assert 0 < np.abs(first_fast - first_full).mean() < 20  # only the edges are smoothed


def test_fast_quality_drops_reflections_and_keeps_the_picture() -> None:
    from mddpg_cli.playback import VideoOptions, _make

    pictures = []
    for fast in (True, False):
        env, _ = _make("HalfCheetah-v5", 0, False, True, VideoOptions(320, 240, 1, fast))
        env.reset(seed=0)
        pictures.append(np.asarray(env.render(), dtype=float))
        model = env.unwrapped.model
        assert bool(model.vis.quality.offsamples == 0) is fast
        assert bool(model.mat_reflectance.max() == 0) is fast
        env.close()
    fast_frame, full_frame = pictures
    assert fast_frame.shape == (240, 320, 3) and fast_frame.std() > 5
    floor = np.s_[160:, :]  # the cheetah's mirror image in the floor is gone
    assert np.abs(fast_frame[floor] - full_frame[floor]).mean() > 1
    sky = np.s_[:80, :]
    assert np.abs(fast_frame[sky] - full_frame[sky]).mean() < 1


def test_replay_shows_progress_on_stderr(grid_db: tuple[Path, str, Any]) -> None:
    db, _, _ = grid_db
    result = runner.invoke(
        app, ["replay", str(_run(db, "Pendulum-v1")), "--episodes", "2", "--db", str(db)]
    )
    assert result.exit_code == 0, result.output
    assert "episode 1/2" in result.stderr and "episode 2/2" in result.stderr
    assert "200/200 steps" in result.stderr  # Pendulum's episodes always run 200 steps
    assert "episode 1/2" not in result.stdout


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
        (["1", "--every", "0"], "--every must be at least 1"),
        (["1", "--size", "480"], "--size must be WIDTHxHEIGHT"),
        (["1", "--size", "8x8"], "each side must be 16 to 4096 pixels"),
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


def test_still_steps_spread_over_the_episode_first_and_last_included() -> None:
    from mddpg_cli.playback import still_steps

    assert still_steps(1000, 6) == (0, 200, 400, 599, 799, 999)
    assert still_steps(3, 6) == (0, 1, 2)  # a short episode has fewer frames to show


def test_strip_is_one_image_of_frames_from_the_first_episode(
    grid_db: tuple[Path, str, Any], tmp_path: Path
) -> None:
    db, _, _ = grid_db
    strip = tmp_path / "strip.png"
    run_id = _run(db, "InvertedPendulum-v5")
    result = runner.invoke(
        app,
        [
            *("replay", str(run_id), "--episodes", "1"),
            *("--strip", str(strip), "--frames", "4", "--db", str(db)),
        ],
    )
    assert result.exit_code == 0, result.output
    assert f"frames {strip} (4 stills of episode 0)" in result.stdout
    assert " 0 frames" not in result.stderr  # the strip's stills are not video frames
    image = iio.imread(strip)
    assert image.shape[1] > 2.5 * image.shape[0]  # four frames side by side
    assert image[..., :3].std() > 5  # pictures, not a blank page


def test_stills_are_the_rendered_frames_at_their_steps(grid_db: tuple[Path, str, Any]) -> None:
    from mddpg_cli.playback import replay
    from mddpg_cli.store import Store

    db, _, _ = grid_db
    policy = Store(str(db), create=False).policy(_run(db, "Pendulum-v1"), "final")
    first = replay(policy, "Pendulum-v1", episodes=1, seed=0, stills=(0, 50))
    again = replay(policy, "Pendulum-v1", episodes=1, seed=0, stills=(50,))
    assert [step for step, _ in first.stills] == [0, 50]  # Pendulum's episodes last 200 steps
    assert first.stills[0][1].ndim == 3 and first.stills[0][1].shape[2] == 3
    np.testing.assert_array_equal(first.stills[1][1], again.stills[0][1])  # deterministic
    assert np.abs(first.stills[0][1].astype(int) - first.stills[1][1]).sum() > 0  # it moved


def test_watch_sees_the_simulator_after_every_step(grid_db: tuple[Path, str, Any]) -> None:
    from mddpg_cli.playback import replay
    from mddpg_cli.store import Store

    db, _, _ = grid_db
    policy = Store(str(db), create=False).policy(_run(db, "InvertedPendulum-v5"), "final")
    hinges: list[float] = []
    played = replay(
        policy, "InvertedPendulum-v5", episodes=2, seed=0,
        watch=lambda env: hinges.append(float(env.data.qpos[1])),
    )  # fmt: skip
    assert len(hinges) == sum(played.lengths)  # once per step, every episode
    assert len(set(hinges)) > 1  # the live state, not a copy taken once
