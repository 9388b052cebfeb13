"""Gymnasium environments at the algorithm's boundary.

Inside the algorithm actions live in [-1, 1]; `to_env` rescales them to the
env's Box bounds. Any Gymnasium id with a Box action space works, `module:EnvId`
included. N agents get N env copies in a plain list, each with its own seed
stream (a vector env buys nothing here and brings autoreset). An id without a
version (`HalfCheetah`) makes the latest registered one, and `EnvInfo.env_id` is
that versioned id, the one stored with a run.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable

# Headless MuJoCo rendering: without a display, use EGL (Mesa's software renderer from
# the Debian packages libegl1 libegl-mesa0 libgl1-mesa-dri). Must precede `import mujoco`.
if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # classic-control envs draw with pygame
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from mddpg_cli import sparse
from mddpg_cli.errors import MddpgError

sparse.register()  # the mddpg/ ids: mddpg/SparseHalfCheetah-v5 and the rest

_QUIET_MUJOCO_WARNINGS = ("settotalmass",)


def _install_mujoco_warning_filter() -> None:
    """Keep MuJoCo's per-env `settotalmass` deprecation notice out of the terminal."""
    try:
        import mujoco
    except ImportError:  # pragma: no cover - mujoco is a dependency
        return

    def on_warning(message: str) -> None:
        if not any(word in message for word in _QUIET_MUJOCO_WARNINGS):
            warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)

    mujoco.set_mju_user_warning(on_warning)


_install_mujoco_warning_filter()


class EnvError(MddpgError):
    """An env id that mddpg cannot drive; the message says why and what to do."""


@dataclass(frozen=True)
class EnvInfo:
    env_id: str
    obs_dim: int
    act_dim: int
    low: np.ndarray
    high: np.ndarray
    max_episode_steps: int | None

    def to_env(self, action: np.ndarray) -> np.ndarray:
        """Rescale actions from [-1, 1] to the env's Box bounds."""
        return self.low + (action + 1.0) * 0.5 * (self.high - self.low)


def make_env(
    env_id: str, *, max_episode_steps: int = 0, render_mode: str | None = None, **env_kwargs: Any
) -> tuple[gym.Env, EnvInfo]:
    """Create one env and check that mddpg can drive it (`env_kwargs` go to `gym.make`)."""
    kwargs: dict[str, Any] = dict(env_kwargs)
    if max_episode_steps > 0:
        kwargs["max_episode_steps"] = max_episode_steps
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = gym.make(env_id, **kwargs)
    except gym.error.Error as exc:
        raise EnvError(
            f"unknown env id {env_id!r} ({exc}); use a registered Gymnasium id such as "
            "Pendulum-v1, InvertedPendulum-v5, InvertedDoublePendulum-v5, HalfCheetah-v5, "
            "mddpg/SparseHalfCheetah-v5, or module:EnvId"
        ) from None
    except (ImportError, ModuleNotFoundError) as exc:
        raise EnvError(f"cannot import the module of env {env_id!r}: {exc}") from None
    act_space, obs_space = env.action_space, env.observation_space
    if not isinstance(act_space, gym.spaces.Box):
        env.close()
        raise EnvError(
            f"env {env_id!r} has a {type(act_space).__name__} action space; DDPG needs a "
            "continuous Box action space (pick a continuous-control env)"
        )
    if not (np.all(np.isfinite(act_space.low)) and np.all(np.isfinite(act_space.high))):
        env.close()
        raise EnvError(f"env {env_id!r} has unbounded actions; wrap it to give finite bounds")
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        env.close()
        raise EnvError(
            f"env {env_id!r} needs a flat Box observation space, got {obs_space}; "
            "wrap it with gymnasium.wrappers.FlattenObservation"
        )
    info = EnvInfo(
        env_id=_made_id(env_id, env),
        obs_dim=int(obs_space.shape[0]),
        act_dim=int(np.prod(act_space.shape)),
        low=act_space.low.astype(np.float64).reshape(-1),
        high=act_space.high.astype(np.float64).reshape(-1),
        max_episode_steps=env.spec.max_episode_steps if env.spec else None,
    )
    return env, info


def _made_id(asked: str, env: gym.Env) -> str:
    """The registered id `gym.make(asked)` made: the latest version where `asked` has
    none; a `module:` prefix is kept, so the id still imports its module elsewhere."""
    if env.spec is None:
        return asked
    module, sep, _ = asked.rpartition(":")
    return f"{module}:{env.spec.id}" if sep else env.spec.id


def versioned_id(env_id: str) -> str:
    """The versioned id of `env_id` (`HalfCheetah` -> `HalfCheetah-v5`), checked drivable."""
    env, info = make_env(env_id)
    env.close()
    return info.env_id


def upside_down_probe(env: gym.Env) -> Callable[[Any], bool] | None:
    """For a HalfCheetah body (Gymnasium's HalfCheetahEnv or a subclass, such as
    mddpg/SparseHalfCheetah-v5): a test of the unwrapped env's state, true while the torso
    is pitched past 90 degrees (qpos[2], the torso's angle, has a negative cosine), the
    cheetah on its back. None for any other env."""
    if not any(c.__name__ == "HalfCheetahEnv" for c in type(env.unwrapped).__mro__):
        return None
    return lambda unwrapped: math.cos(float(unwrapped.data.qpos[2])) < 0
