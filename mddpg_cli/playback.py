"""Play a stored policy back: deterministic episodes, optionally rendered to a video.

Everything needed comes from the database: the actor's raw float32 weights and
their layout (obs/action sizes, hidden width, action bounds).

Videos are rendered off-screen, on a machine without a GPU by Mesa's software
renderer (llvmpipe, which uses every core unless LP_NUM_THREADS says otherwise).
There the cost of a frame is almost all shadow mapping and multisampling, hardly
the resolution: MuJoCo's defaults (a 4096-pixel shadow map, 4x multisampling,
reflections) take about 90 ms a frame for HalfCheetah, the fast quality (a
1024-pixel shadow map, none of the rest) about 15 ms. Rendering every K-th step
divides the cost by K again; the video then plays at fps / K, still in real time.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mddpg_cli.envs import make_env
from mddpg_cli.errors import MddpgError
from mddpg_cli.models import Policy
from mddpg_cli.networks import StackedMLP
from mddpg_cli.outputs import check_output_file
from mddpg_cli.records import POLICY_FORMAT

VIDEO_SUFFIXES = (".mp4", ".gif")
FAST_SHADOW_SIZE = 1024  # pixels; MuJoCo's default 4096 costs 4x the time for a softer edge


@dataclass(frozen=True)
class ReplayResult:
    returns: list[float]
    lengths: list[int]
    frames: int  # written to the video
    stills: list[tuple[int, np.ndarray]]  # (step, frame) of the first episode, as asked


@dataclass(frozen=True)
class ReplayProgress:
    episode: int  # 0-based
    steps: int  # taken in this episode so far
    max_steps: int | None  # the env's time limit
    frames: int  # written to the video so far, all episodes
    done: bool  # the episode has ended


@dataclass(frozen=True)
class VideoOptions:
    width: int = 480
    height: int = 270
    every: int = 1  # render every K-th step
    fast: bool = True  # no multisampling, no reflections, a small shadow map


def actor_from_policy(policy: Policy) -> tuple[StackedMLP, torch.Tensor]:
    layout = policy.layout
    if layout.get("format") != POLICY_FORMAT:
        raise MddpgError(
            f"the stored policy has format {layout.get('format')!r}; this mddpg "
            f"reads {POLICY_FORMAT}."
        )
    net = StackedMLP(
        [layout["obs_dim"], layout["hidden"], layout["hidden"], layout["act_dim"]],
        layer_norm=True,
        tanh_output=True,
        final_init=3e-3,
    )
    params = torch.from_numpy(policy.array())  # one member's buffer
    if params.numel() != net.size:
        raise MddpgError("the stored policy's weights do not match its layout; the row is damaged.")
    return net, params


def check_video_path(video: Path) -> None:
    check_output_file(video, "--video", VIDEO_SUFFIXES)


def check_display() -> None:
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        raise MddpgError(
            "--render needs a display and none is set (DISPLAY is empty); "
            "use --video FILE.mp4 to record off-screen instead."
        )


def replay(
    policy: Policy,
    env_id: str,
    *,
    episodes: int,
    seed: int,
    video: Path | None = None,
    render: bool = False,
    max_episode_steps: int = 0,
    options: VideoOptions | None = None,
    progress: Callable[[ReplayProgress], None] | None = None,
    stills: tuple[int, ...] = (),
    watch: Callable[[Any], None] | None = None,
) -> ReplayResult:
    """Play `episodes` deterministic episodes (reset seeds seed, seed + 1, ...); `stills`
    keeps the first episode's frames at those steps (0: the state after reset); `watch`
    is called after every step with the unwrapped env (a MuJoCo env's state is `.data`)."""
    net, params = actor_from_policy(policy)
    look = options or VideoOptions()
    record = video is not None or bool(stills)
    env, info = _make(env_id, max_episode_steps, render, record, look)
    if info.obs_dim != policy.layout["obs_dim"] or info.act_dim != policy.layout["act_dim"]:
        env.close()
        raise MddpgError(f"env {env_id} does not match the stored policy's sizes.")
    fps = float(env.metadata.get("render_fps", 30)) / look.every
    writer = open_video(video, fps=fps) if video is not None else None
    frames = 0  # written
    returns, lengths = [], []
    kept: list[tuple[int, np.ndarray]] = []
    try:
        for k in range(episodes):
            obs, _ = env.reset(seed=seed + k)
            total, steps, done = 0.0, 0, False
            while not done:
                if writer is not None and steps % look.every == 0:
                    writer.append_data(_render(env))
                    frames += 1
                if k == 0 and steps in stills:
                    kept.append((steps, _render(env)))
                with torch.no_grad():
                    x = torch.as_tensor(np.asarray(obs, dtype=np.float32)).view(1, 1, -1)
                    action = net(params, x)[0, 0].numpy()
                obs, reward, terminated, truncated, _ = env.step(info.to_env(action))
                total += float(reward)
                steps += 1
                if watch is not None:
                    watch(env.unwrapped)
                done = terminated or truncated
                if progress is not None:
                    progress(ReplayProgress(k, steps, info.max_episode_steps, frames, done))
            returns.append(total)
            lengths.append(steps)
    finally:
        env.close()
        if writer is not None:
            writer.close()
    return ReplayResult(returns, lengths, frames, kept)


def still_steps(length: int, count: int) -> tuple[int, ...]:
    """`count` steps spread evenly over an episode of `length` steps, first and last included."""
    return tuple(sorted({round(v) for v in np.linspace(0, max(length - 1, 0), count)}))


def strip_figure(rows: list[tuple[str, list[tuple[int, np.ndarray]]]], title: str) -> Any:
    """One image of frames: a row per label (a method, a run), its frames left to right,
    each titled with its step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = max(len(frames) for _, frames in rows)
    height, width = rows[0][1][0][1].shape[:2]
    fig, axes = plt.subplots(
        len(rows),
        cols,
        figsize=(2.2 * cols, 2.2 * height / width * len(rows) + 0.6),
        squeeze=False,
        layout="constrained",
    )
    for r, (label, frames) in enumerate(rows):
        for c in range(cols):
            ax = axes[r, c]
            ax.set_xticks([])
            ax.set_yticks([])
            if c >= len(frames):
                ax.set_visible(False)
                continue
            step, frame = frames[c]
            ax.imshow(frame)
            ax.set_title(f"step {step}", fontsize=8)
            if c == 0:
                ax.set_ylabel(label, fontsize=8)
    fig.suptitle(title, fontsize=10)
    return fig


def _make(
    env_id: str, max_episode_steps: int, render: bool, record: bool, look: VideoOptions
) -> tuple[Any, Any]:
    """The env in the render mode needed; a recorded MuJoCo env at our frame size, with its
    tracking camera where it has one (HalfCheetah runs out of the default view)."""
    mode = "human" if render else ("rgb_array" if record else None)
    env, info = make_env(env_id, max_episode_steps=max_episode_steps, render_mode=mode)
    if mode != "rgb_array" or not hasattr(env.unwrapped, "mujoco_renderer"):
        return env, info
    kwargs: dict[str, Any] = {"width": look.width, "height": look.height}
    if _has_camera(getattr(env.unwrapped, "model"), "track"):  # noqa: B009
        kwargs["camera_name"] = "track"
    env.close()
    env, info = make_env(env_id, max_episode_steps=max_episode_steps, render_mode=mode, **kwargs)
    if look.fast:
        _fast_rendering(getattr(env.unwrapped, "model"))  # noqa: B009
    return env, info


def _fast_rendering(model: Any) -> None:
    """Cheaper looks, set before the first frame creates the GL context. Each of these
    fields only changes the picture, never the physics."""
    model.vis.quality.offsamples = 0  # no multisampling
    model.vis.quality.shadowsize = FAST_SHADOW_SIZE
    model.mat_reflectance[:] = 0.0  # no mirrored floor (a second pass over the scene)


def _has_camera(model: Any, name: str) -> bool:
    import mujoco

    return int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)) >= 0


def _render(env: Any) -> np.ndarray:
    """One frame (or a window update), with a clear message when the GL backend is missing."""
    try:
        return np.asarray(env.render())
    except Exception as exc:
        raise MddpgError(
            f"rendering failed ({type(exc).__name__}: {exc}); headless rendering needs EGL: "
            "apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri (make install does this as "
            "root)."
        ) from None


def open_video(path: Path, fps: float) -> Any:
    """A frame writer: frames stream to the file, never all in memory."""
    import imageio.v2 as imageio

    if path.suffix.lower() == ".gif":
        return imageio.get_writer(path, mode="I", duration=1000 / fps, loop=0)
    return imageio.get_writer(path, fps=fps, macro_block_size=1)
