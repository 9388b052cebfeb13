"""Sparse-reward tasks, registered with Gymnasium under the namespace `mddpg`.

Plappert et al. 2018, "Parameter Space Noise for Exploration" (sec. 4.3), compare the
exploration of DDPG's action noise and parameter noise on tasks that each "only yields a
reward after a significant milestone is reached"; their sparse HalfCheetah follows
Houthooft et al. 2016, "VIME: Variational Information Maximizing Exploration", where the
cheetah is rewarded only once it has moved forward past a distance threshold. The tasks
below are that idea built on Gymnasium's own envs: each subclasses the Gymnasium class,
keeps its dynamics and observation, and replaces the reward (and, for the pendulum, the
start state). `register()` registers them (`mddpg_cli.envs` calls it on import), so
`gym.make("mddpg/SparseHalfCheetah-v5")` and `mddpg train --env ...` take the ids.
A step's reward is decided on the state *after* the step (the one the returned
observation shows). Exactly:

`MountainCarContinuous-v0` (Gymnasium's own; no class here, only a settings file):
    reward 100 on the step that reaches the goal (position >= 0.45 and velocity >= 0),
    minus 0.1 * action**2 on every step; terminates at the goal; start position uniform
    in [-0.6, -0.4], velocity 0; time limit 999 steps. With actions in the Box bounds
    [-1, 1] (mddpg rescales to them) the action cost of an episode is at most
    0.1 * 999 = 99.9 < 100, so its return is positive (> 0) if and only if the car
    reached the goal: `[compare] success_above = 0`. Solved (`[compare] solved_at = 90`):
    a return of 90 or more, Gymnasium's own reward_threshold for the env.

`mddpg/SparseMountainCar-v0` (`SparseMountainCarEnv`):
    MountainCarContinuous-v0's dynamics, observation (position, velocity) and start
    (position uniform in [-0.6, -0.4], velocity 0). Reward 1.0 on the step that reaches
    the goal, by the env's own goal test (position >= 0.45 and velocity >= 0; from a
    start left of the goal the crossing step always has velocity > 0, so this is
    position >= 0.45), and 0.0 on every other step: no action cost. Terminates at the
    goal; time limit 999 steps, as the original. An episode's return is 1 (goal) or 0.
    Solved (`solved_at = 1`): the goal reached.

`mddpg/SparsePendulum-v1` (`SparsePendulumEnv`):
    Pendulum-v1's dynamics (max torque 2, g = 10, m = l = 1, dt = 0.05, max speed 8)
    and observation (cos theta, sin theta, theta_dot), theta = 0 upright. The swing-up
    starts hanging down: theta uniform in [pi - 0.1, pi + 0.1], theta_dot uniform in
    [-0.1, 0.1], drawn with the env's own `np_random` (reset options are ignored).
    Reward 1.0 on each step after which cos(theta) > 0.95 (within about 18.2 degrees of
    upright), else 0.0: no torque or velocity cost. Never terminates; time limit 200
    steps. An episode's return counts its upright steps (0 to 200). Solved
    (`solved_at = 100`): upright on half the episode's steps or more, which takes a
    swing-up held upright, not a swing through the top (one upright step pays too).

`mddpg/SparseHalfCheetah-v5` (`SparseHalfCheetahEnv`):
    HalfCheetah-v5's dynamics, observation (17 numbers: the torso's x is excluded, the
    default `exclude_current_positions_from_observation=True`) and start (qpos = init
    + uniform(-0.1, 0.1), qvel = init + 0.1 * standard normal; so x starts within 0.1
    of 0). Reward 1.0 on each step after which the torso's forward position
    (`data.qpos[0]`) is at least 5.0, else 0.0: no control cost, no forward-velocity
    reward (5.0 is mddpg's choice of VIME's kind of distance threshold). Never
    terminates; time limit 1000 steps. An episode's return counts its steps at or past
    x = 5 (0 to 1000). Solved (`solved_at = 500`): past the line on half the episode's
    steps or more, so there within 500 steps (25 s) and not back behind it (one step
    past it pays too). The info dict keeps HalfCheetah-v5's entries (x_position,
    x_velocity and the dense reward's terms, not part of this reward).

Each keeps its parent's rendering (`render_mode="rgb_array"`), and the time limits are
the registered `max_episode_steps`, so `gym.make(id, max_episode_steps=...)` overrides
them as for any Gymnasium id. The MuJoCo module is imported here; `mddpg_cli.envs`
imports this module after setting MUJOCO_GL, and Gymnasium's MuJoCo renderer reads
MUJOCO_GL only when it first renders.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.continuous_mountain_car import Continuous_MountainCarEnv
from gymnasium.envs.classic_control.pendulum import PendulumEnv
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
from gymnasium.envs.registration import registry
from numpy.typing import NDArray

StepResult = tuple[np.ndarray, float, bool, bool, dict[str, Any]]

NAMESPACE = "mddpg"


class SparseMountainCarEnv(Continuous_MountainCarEnv):
    """MountainCarContinuous-v0 paying 1.0 on the step that reaches the goal, else 0."""

    def step(self, action: np.ndarray) -> StepResult:
        obs, _, terminated, truncated, info = super().step(action)
        # The parent's `terminated` is its own goal test: position >= 0.45, velocity >= 0.
        return obs, 1.0 if terminated else 0.0, bool(terminated), bool(truncated), info


class SparsePendulumEnv(PendulumEnv):
    """Pendulum-v1 swung up from hanging down, paying 1.0 per step near upright."""

    UPRIGHT_COS = 0.95  # cos(theta) above this pays: within about 18.2 degrees of upright
    START_THETA = (math.pi - 0.1, math.pi + 0.1)
    START_THETA_DOT = (-0.1, 0.1)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        gym.Env.reset(self, seed=seed)  # seeds np_random; the start is drawn below
        low = np.array([self.START_THETA[0], self.START_THETA_DOT[0]])
        high = np.array([self.START_THETA[1], self.START_THETA_DOT[1]])
        self.state = self.np_random.uniform(low=low, high=high)
        self.last_u = None
        if self.render_mode == "human":
            self.render()
        return self._get_obs(), {}

    def step(self, action: np.ndarray) -> StepResult:
        obs, _, terminated, truncated, info = super().step(action)
        upright = math.cos(float(self.state[0])) > self.UPRIGHT_COS
        return obs, 1.0 if upright else 0.0, bool(terminated), bool(truncated), info


class SparseHalfCheetahEnv(HalfCheetahEnv):
    """HalfCheetah-v5 paying 1.0 per step with the torso at or past x = 5.0, else 0."""

    GOAL_X = 5.0

    def step(
        self, action: NDArray[np.float32]
    ) -> tuple[NDArray[np.float64], np.float64, bool, bool, dict[str, np.float64]]:
        obs, _, terminated, truncated, info = super().step(action)
        reached = float(self.data.qpos[0]) >= self.GOAL_X
        return obs, np.float64(1.0 if reached else 0.0), terminated, truncated, info


# id -> (entry point, time limit in steps)
TASKS: dict[str, tuple[str, int]] = {
    f"{NAMESPACE}/SparseMountainCar-v0": (f"{__name__}:SparseMountainCarEnv", 999),
    f"{NAMESPACE}/SparsePendulum-v1": (f"{__name__}:SparsePendulumEnv", 200),
    f"{NAMESPACE}/SparseHalfCheetah-v5": (f"{__name__}:SparseHalfCheetahEnv", 1000),
}


def register() -> None:
    """Register every task with Gymnasium; ids already registered are left alone."""
    for env_id, (entry_point, max_episode_steps) in TASKS.items():
        if env_id not in registry:
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=max_episode_steps)
