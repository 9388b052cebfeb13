"""The sparse-reward tasks of mddpg_cli/sparse.py: each reward on hand-made states, the
starts and time limits, a random policy's return, the shipped settings files, and
`mddpg train` on a `mddpg/` id."""

from __future__ import annotations

import math
import tomllib
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from typer.testing import CliRunner

from mddpg_cli import sparse
from mddpg_cli.cli import app
from mddpg_cli.config import Algo, build_config, load_experiment
from mddpg_cli.envs import EnvError, make_env, versioned_id
from mddpg_cli.settings import SETTINGS_DIR
from tests.conftest import connected

runner = CliRunner()

SPARSE_CAR = "mddpg/SparseMountainCar-v0"
SPARSE_PENDULUM = "mddpg/SparsePendulum-v1"
SPARSE_CHEETAH = "mddpg/SparseHalfCheetah-v5"


def made(env_id: str, **kwargs: Any) -> gym.Env:
    """A reset env (seed 0)."""
    env, _ = make_env(env_id, **kwargs)
    env.reset(seed=0)
    return env


def one_step(env: gym.Env, action: float) -> tuple[float, bool, bool]:
    """(reward, terminated, truncated) of one step with `action` on every actuator."""
    _, reward, terminated, truncated, _ = env.step(np.full(env.action_space.shape or (), action))
    return float(reward), bool(terminated), bool(truncated)


def episode_return(env: gym.Env, seed: int, policy: Callable[[gym.Env], np.ndarray]) -> float:
    """One whole episode's return under `policy` (given the env, returns an action)."""
    env.reset(seed=seed)
    total, done = 0.0, False
    while not done:
        _, reward, terminated, truncated, _ = env.step(policy(env))
        total += float(reward)
        done = terminated or truncated
    return total


def random_policy(env: gym.Env) -> np.ndarray:
    return np.asarray(env.action_space.sample())


def pump_energy(env: gym.Env) -> np.ndarray:
    """Mountain car: full throttle in the direction of the velocity (reaches the goal)."""
    velocity = float(env.unwrapped.state[1])  # type: ignore[attr-defined]
    return np.array([1.0 if velocity >= 0 else -1.0], dtype=np.float32)


# ------------------------------------------------------------------ registration
def test_register_twice_is_harmless_and_keeps_one_spec_per_id() -> None:
    before = {env_id: gym.spec(env_id) for env_id in sparse.TASKS}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # Gymnasium warns when an id is registered again
        sparse.register()
        sparse.register()
    assert all(gym.spec(env_id) is spec for env_id, spec in before.items())


@pytest.mark.parametrize(
    ("env_id", "limit"), [(SPARSE_CAR, 999), (SPARSE_PENDULUM, 200), (SPARSE_CHEETAH, 1000)]
)
def test_each_task_has_its_time_limit_and_max_episode_steps_overrides_it(
    env_id: str, limit: int
) -> None:
    env, info = make_env(env_id)
    assert info.env_id == env_id and info.max_episode_steps == limit
    env.close()
    env, info = make_env(env_id, max_episode_steps=3)
    env.reset(seed=0)
    assert info.max_episode_steps == 3
    assert [one_step(env, 0.0)[2] for _ in range(3)] == [False, False, True]


def test_an_unknown_id_is_answered_with_a_sparse_example() -> None:
    with pytest.raises(EnvError, match="mddpg/SparseHalfCheetah-v5"):
        make_env("mddpg/NoSuchTask-v0")


# ------------------------------------------------------------------ MountainCarContinuous-v0
def test_mountain_car_continuous_return_is_positive_exactly_when_the_goal_is_reached() -> None:
    # +100 at the goal against at most 0.1 * 999 = 99.9 of action cost within [-1, 1].
    assert 100 - 0.1 * 999 * 1.0**2 > 0
    env = gym.make("MountainCarContinuous-v0")
    env.action_space.seed(0)
    full_throttle = lambda env: np.ones(1, dtype=np.float32)  # noqa: E731 (never gets there)
    for policy, reaches in ((pump_energy, True), (full_throttle, False), (random_policy, False)):
        env.reset(seed=1)
        total, terminated, truncated = 0.0, False, False
        while not (terminated or truncated):
            _, reward, terminated, truncated, _ = env.step(policy(env))
            total += float(reward)
        assert terminated == reaches and (total > 0) == reaches, policy


# ------------------------------------------------------------------ SparseMountainCar
def test_sparse_mountain_car_pays_one_and_terminates_on_the_step_that_reaches_the_goal() -> None:
    env = made(SPARSE_CAR)
    env.unwrapped.state = np.array([0.44, 0.02])  # type: ignore[attr-defined]
    assert one_step(env, 0.0) == (1.0, True, False)
    assert env.unwrapped.state[0] >= 0.45  # type: ignore[attr-defined]


def test_sparse_mountain_car_pays_nothing_away_from_the_goal_even_at_full_throttle() -> None:
    env = made(SPARSE_CAR)
    env.unwrapped.state = np.array([-0.5, 0.0])  # type: ignore[attr-defined]
    assert one_step(env, 1.0) == (0.0, False, False)
    assert one_step(env, -1.0) == (0.0, False, False)


def test_sparse_mountain_car_starts_as_mountain_car_continuous() -> None:
    sparse_env, dense_env = made(SPARSE_CAR), gym.make("MountainCarContinuous-v0")
    for seed in range(5):
        np.testing.assert_array_equal(sparse_env.reset(seed=seed)[0], dense_env.reset(seed=seed)[0])


# ------------------------------------------------------------------ SparsePendulum
def set_pendulum(env: gym.Env, theta: float, theta_dot: float = 0.0) -> None:
    env.unwrapped.state = np.array([theta, theta_dot])  # type: ignore[attr-defined]


def test_sparse_pendulum_pays_one_upright() -> None:
    env = made(SPARSE_PENDULUM)
    set_pendulum(env, 0.0)
    assert one_step(env, 0.0) == (1.0, False, False)


def test_sparse_pendulum_pays_nothing_hanging_down() -> None:
    env = made(SPARSE_PENDULUM)
    set_pendulum(env, math.pi)
    assert one_step(env, 0.0) == (0.0, False, False)


def test_sparse_pendulum_pays_only_while_cos_theta_is_above_0_95() -> None:
    # arccos(0.95) = 0.318 rad; at rest, one step of gravity moves theta by about 0.01.
    env = made(SPARSE_PENDULUM)
    set_pendulum(env, 0.30)
    assert one_step(env, 0.0)[0] == 1.0 and math.cos(env.unwrapped.state[0]) > 0.95  # type: ignore[attr-defined]
    set_pendulum(env, -0.33)
    assert one_step(env, 0.0)[0] == 0.0 and math.cos(env.unwrapped.state[0]) < 0.95  # type: ignore[attr-defined]


def test_sparse_pendulum_starts_hanging_down_with_pendulum_observations() -> None:
    env, _ = make_env(SPARSE_PENDULUM)
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        theta, theta_dot = env.unwrapped.state  # type: ignore[attr-defined]
        assert math.pi - 0.1 <= theta <= math.pi + 0.1 and -0.1 <= theta_dot <= 0.1
        np.testing.assert_allclose(obs, [math.cos(theta), math.sin(theta), theta_dot], rtol=1e-6)
    first = env.reset(seed=3)[0]
    np.testing.assert_array_equal(env.reset(seed=3)[0], first)  # the env's own np_random


# ------------------------------------------------------------------ SparseHalfCheetah
def set_cheetah_x(env: gym.Env, x: float) -> None:
    base = env.unwrapped
    qpos = base.init_qpos.copy()  # type: ignore[attr-defined]
    qpos[0] = x
    base.set_state(qpos, np.zeros_like(base.init_qvel))  # type: ignore[attr-defined]


def test_sparse_half_cheetah_pays_one_past_x_5() -> None:
    env = made(SPARSE_CHEETAH)
    set_cheetah_x(env, 6.0)
    assert one_step(env, 0.0) == (1.0, False, False)


def test_sparse_half_cheetah_pays_nothing_at_the_start_even_at_full_throttle() -> None:
    env = made(SPARSE_CHEETAH)
    set_cheetah_x(env, 0.0)
    assert one_step(env, 0.0) == (0.0, False, False)
    assert one_step(env, 1.0) == (0.0, False, False)  # no control cost


def test_sparse_half_cheetah_observation_leaves_out_the_torso_x() -> None:
    env = made(SPARSE_CHEETAH)
    set_cheetah_x(env, 0.0)
    near = env.unwrapped._get_obs()  # type: ignore[attr-defined]
    set_cheetah_x(env, 6.0)
    far = env.unwrapped._get_obs()  # type: ignore[attr-defined]
    assert env.observation_space.shape == (17,)
    np.testing.assert_array_equal(near, far)


def test_sparse_half_cheetah_renders_rgb_array_frames() -> None:
    env = made(SPARSE_CHEETAH, render_mode="rgb_array")
    frame = env.render()
    env.close()
    assert isinstance(frame, np.ndarray) and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.std() > 0  # a picture, not a blank buffer


# ------------------------------------------------------------------ random policies
# Measured over 100 episodes (reset seeds 0-99, action_space.sample() seeded 0):
# SparseMountainCar 0 on all 100, SparsePendulum 0 on all 100, SparseHalfCheetah 0 on
# 99 (seed 68 got past x = 5 and scored 146; mean 1.46). Seeds 0-2 here score 0 on each.
@pytest.mark.parametrize("env_id", [SPARSE_CAR, SPARSE_PENDULUM, SPARSE_CHEETAH])
def test_a_random_policy_scores_nothing(env_id: str) -> None:
    env, _ = make_env(env_id)
    env.action_space.seed(0)
    returns = [episode_return(env, seed, random_policy) for seed in range(3)]
    assert returns == [0.0, 0.0, 0.0]


# ------------------------------------------------------------------ settings files
SETTINGS = {
    "MountainCarContinuous-v0": "mountain_car_continuous.toml",
    SPARSE_CAR: "sparse_mountain_car.toml",
    SPARSE_PENDULUM: "sparse_pendulum.toml",
    SPARSE_CHEETAH: "sparse_half_cheetah.toml",
}


@pytest.mark.parametrize(("env_id", "name"), SETTINGS.items())
def test_settings_file_loads_for_every_method_and_names_its_registered_env(
    env_id: str, name: str
) -> None:
    path = SETTINGS_DIR / name
    for algo in Algo:
        config = build_config(load_experiment(path, algo.value))
        assert config.env == env_id and config.hidden == 64
    assert versioned_id(env_id) == env_id
    compare = tomllib.loads(path.read_text())["compare"]
    assert set(compare) == {
        "threshold",
        "success_above",
        "solved_at",
        "random_return",
        "best_return",
    }
    assert compare["success_above"] < compare["solved_at"] <= compare["best_return"]
    assert compare["random_return"] < compare["threshold"] <= compare["best_return"]
    assert compare["success_above"] == 0.0


# ------------------------------------------------------------------ the CLI
def test_train_runs_on_a_sparse_task_and_stores_its_mddpg_id(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    args = ["--env", SPARSE_PENDULUM, "--steps", "600", "--db", str(db), "--algo", "ddpg"]
    args += ["--no-env-settings", "--eval-every", "0", "--learning-starts", "200"]
    result = runner.invoke(app, ["train", *args, "--hidden", "16"])
    assert result.exit_code == 0, result.output
    with connected(db) as con:
        rows = con.execute("select env_id, status, env_steps from runs").fetchall()
    assert rows == [(SPARSE_PENDULUM, "finished", 600)]
