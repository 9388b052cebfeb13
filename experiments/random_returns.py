"""The mean return of a uniformly random policy on each paper env (100 episodes).

The compare report's aggregate over envs normalizes each env's scores between this
return and a stated best one (`[compare] random_return` and `best_return` in the
env's settings file); this script measured the random side:
`python experiments/random_returns.py`.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

from mddpg_cli.config import PAPER_ENVS


def random_return(env_id: str, episodes: int) -> tuple[float, float]:
    env = gym.make(env_id)
    env.action_space.seed(0)
    returns = []
    for episode in range(episodes):
        env.reset(seed=episode)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns)), float(np.std(returns))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=100)
    args = parser.parse_args()
    for env_id in PAPER_ENVS:
        mean, std = random_return(env_id, args.episodes)
        print(f"{env_id:28s} {mean:10.1f} (std {std:.1f}, {args.episodes} episodes)")


if __name__ == "__main__":
    main()
