"""Play a stored policy back: deterministic episodes, optionally rendered to a video.

Everything needed comes from the database: the actor's raw float32 weights and
their layout (obs/action sizes, hidden width, action bounds).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mddpg_cli.envs import make_env
from mddpg_cli.errors import MddpgError
from mddpg_cli.networks import StackedMLP
from mddpg_cli.outputs import check_output_file
from mddpg_cli.records import POLICY_FORMAT
from mddpg_cli.store import Policy

VIDEO_SUFFIXES = (".mp4", ".gif")


@dataclass(frozen=True)
class ReplayResult:
    returns: list[float]
    lengths: list[int]
    frames: int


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
    size: int = 480,
) -> ReplayResult:
    net, params = actor_from_policy(policy)
    mode = "human" if render else ("rgb_array" if video is not None else None)
    env, info = make_env(env_id, max_episode_steps=max_episode_steps, render_mode=mode)
    if mode == "rgb_array" and hasattr(env.unwrapped, "mujoco_renderer"):
        # MuJoCo envs: our frame size, and the model's tracking camera where it has one
        # (HalfCheetah runs out of the default view).
        options: dict[str, Any] = {"width": size, "height": size}
        if _has_camera(getattr(env.unwrapped, "model"), "track"):  # noqa: B009
            options["camera_name"] = "track"
        env.close()
        env, info = make_env(
            env_id, max_episode_steps=max_episode_steps, render_mode=mode, **options
        )
    if info.obs_dim != policy.layout["obs_dim"] or info.act_dim != policy.layout["act_dim"]:
        raise MddpgError(f"env {env_id} does not match the stored policy's sizes.")
    writer = open_video(video, fps=int(env.metadata.get("render_fps", 30))) if video else None
    gif = video is not None and video.suffix.lower() == ".gif"
    frames = 0  # written
    returns, lengths = [], []
    try:
        for k in range(episodes):
            obs, _ = env.reset(seed=seed + k)
            total, steps, done = 0.0, 0, False
            while not done:
                if writer is not None and (not gif or steps % 2 == 0):  # gif: every 2nd frame
                    writer.append_data(_render(env))
                    frames += 1
                with torch.no_grad():
                    x = torch.as_tensor(np.asarray(obs, dtype=np.float32)).view(1, 1, -1)
                    action = net(params, x)[0, 0].numpy()
                obs, reward, terminated, truncated, _ = env.step(info.to_env(action))
                total += float(reward)
                steps += 1
                done = terminated or truncated
            returns.append(total)
            lengths.append(steps)
    finally:
        env.close()
        if writer is not None:
            writer.close()
    return ReplayResult(returns, lengths, frames)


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


def open_video(path: Path, fps: int) -> Any:
    """A frame writer: frames stream to the file, never all in memory."""
    import imageio.v2 as imageio

    if path.suffix.lower() == ".gif":
        return imageio.get_writer(path, mode="I", duration=2000 / fps, loop=0)
    return imageio.get_writer(path, fps=fps, macro_block_size=1)
