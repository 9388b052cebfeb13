"""Evaluation episodes for runs trained before the database kept them (revision 3).

A finished run's last evaluation is re-simulated from its stored final policy: the
same number of episodes from the same reset seeds as the run's own evaluations, on the
env's own time limit. The rows are marked with the CPU that simulated them: a policy's
float rounding differs between CPUs (and between one episode at a time and several side
by side), so a re-simulated episode can differ from the one the run evaluated.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mddpg_cli import playback
from mddpg_cli.envs import make_env, upside_down_probe
from mddpg_cli.models import RunRow
from mddpg_cli.records import EvalEpisodes
from mddpg_cli.run import eval_seed_of
from mddpg_cli.store import Store


@dataclass(frozen=True)
class Backfilled:
    runs: int
    episodes: int
    cpu: str


def missing(store: Store) -> list[RunRow]:
    """Finished runs with evaluations and a final policy but no evaluation episodes."""
    have = store.runs_with_eval_episodes()
    return [
        run
        for run in store.runs()
        if run.status == "finished" and run.id not in have and store.has_policy(run.id, "final")
    ]


def final_episodes(store: Store, run: RunRow) -> EvalEpisodes:
    """The run's final policy on its evaluation episodes, re-simulated here."""
    env, _ = make_env(run.env_id)
    probe = upside_down_probe(env)
    env.close()
    flipped: list[bool] = []
    watch = (lambda unwrapped: flipped.append(probe(unwrapped))) if probe else None
    result = playback.replay(
        store.policy(run.id, "final"), run.env_id, episodes=int(run.config["eval_episodes"]),
        seed=eval_seed_of(run.seed), watch=watch,
    )  # fmt: skip
    shares = None
    if probe is not None:
        ends = np.cumsum(result.lengths)[:-1]
        shares = [float(np.mean(part)) for part in np.split(np.array(flipped), ends)]
    return EvalEpisodes(result.returns, result.lengths, shares)


def backfill(store: Store, cpu: str, say: Callable[[str], None]) -> Backfilled:
    """Fill the last evaluation of every run that `missing` finds; each run is one
    transaction, so a stopped backfill resumes where it stopped."""
    runs = missing(store)
    episodes = 0
    for k, run in enumerate(runs, 1):
        last = store.evaluations(run.id)[-1].index
        found = final_episodes(store, run)
        store.add_eval_episodes(run.id, last, found, cpu)
        episodes += len(found.returns)
        say(f"run {run.id} ({run.env_id} {run.algo} seed {run.seed}): {k}/{len(runs)}")
    return Backfilled(len(runs), episodes, cpu)
