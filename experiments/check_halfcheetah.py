"""`ddpg` at 256-256 on HalfCheetah-v5 for 200,000 env steps, beside Stable-Baselines3
DDPG at the same settings (`make check-halfcheetah`).

1. Tuning, on seed 100 only (never a reported seed), at half the budget for every
   candidate: ddpg's exploration settings, `ou_dt` 0.01 or 1, each with and without
   10,000 env steps of uniform random actions before the first update
   (`random_warmup = learning_starts = 10000`). The best final evaluation wins.
2. The check: seeds 0-2 at 200,000 env steps with the chosen settings, through
   `mddpg compare` (one process per run, all at once beside step 3: on 2 cores the four
   processes share the cores and end together, where 2 at a time would leave the third
   run alone on one core at the end), 20 evaluations of 10 deterministic episodes.
3. SB3 DDPG, seed 0, at the same settings and budget: 256-256, batch 256, Adam 1e-3 for
   both networks, tau 0.005, gamma 0.99, OU theta 0.15 / sigma 0.2 at the chosen dt,
   the chosen learning starts, one update per env step, then 10 deterministic episodes.
   Until its learning starts SB3 acts uniformly at random plus its OU noise, clipped to
   the action bounds (mddpg's `random_warmup` acts uniformly at random, no noise).

Everything goes to `experiments/halfcheetah_256.db` (groups `check256-tune-<settings>`
and `check256-<settings>`) and `experiments/halfcheetah_256.json`; a phase already done
is skipped, an interrupted compare group resumes; the SB3 result is kept only while its
settings are the chosen ones. The first round of this check tuned `ou_dt` alone: its runs
are group `check256`, its numbers the JSON's "first check".

The last line says whether the three seeds' mean final evaluation reaches 6,000; the
script exits 1 when it does not (as when the check stopped).
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from machine import cpu

HERE = Path(__file__).resolve().parent
DB = HERE / "halfcheetah_256.db"
RESULTS = HERE / "halfcheetah_256.json"
ENV = "HalfCheetah-v5"
STEPS = 200_000
TARGET = 6_000  # the mean final evaluation of the three seeds
WARMUP = {"random_warmup": 10_000, "learning_starts": 10_000}
CANDIDATES = [{"ou_dt": dt, **warmup} for warmup in ({}, WARMUP) for dt in (0.01, 1.0)]
SETTINGS = {"hidden": 256, "eval_episodes": 10, "eval_every": 10_000, "checkpoint_every": 20_000}


def compare(group: str, seeds: int, first_seed: int, steps: int, extra: dict[str, Any]) -> None:
    args = [
        sys.executable, "-m", "mddpg_cli.cli", "compare", "--envs", ENV, "--algos", "ddpg",
        "--seeds", str(seeds), "--first-seed", str(first_seed), "--steps", str(steps),
        "--group", group, "--db", str(DB), "--out", str(HERE / f"{group}.png"),
        "--pack", "none", "--jobs", str(seeds),
    ]  # fmt: skip
    args += [a for k, v in {**SETTINGS, **extra}.items() for a in ("--set", f"{k}={v}")]
    if DB.exists():
        with sqlite3.connect(DB) as con:
            if con.execute("select 1 from runs where group_name = ?", (group,)).fetchone():
                args.append("--resume")
    print(" ".join(args), flush=True)
    subprocess.run(args, check=True, stdout=subprocess.DEVNULL)


def finals(group: str) -> list[float]:
    with sqlite3.connect(DB) as con:
        rows = con.execute(
            "select r.seed, e.mean_return from runs r join evaluations e on e.run_id = r.id"
            " where r.group_name = ? and r.status = 'finished' and e.idx ="
            " (select max(idx) from evaluations where run_id = r.id) order by r.seed",
            (group,),
        ).fetchall()
    return [float(v) for _, v in rows]


def name(settings: dict[str, Any]) -> str:
    """A group name's suffix for a candidate: `ou_dt0.01-random_warmup10000-...`."""
    return "-".join(f"{k}{v}" for k, v in settings.items())


def sb3(chosen: dict[str, Any], seed: int) -> dict[str, Any]:
    import gymnasium as gym
    import torch
    from stable_baselines3 import DDPG
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise

    torch.set_num_threads(1)
    env = gym.make(ENV)
    act = env.action_space.shape[0]
    noise = OrnsteinUhlenbeckActionNoise(
        np.zeros(act), 0.2 * np.ones(act), theta=0.15, dt=chosen["ou_dt"]
    )
    model = DDPG(
        "MlpPolicy", env, learning_rate=1e-3, buffer_size=STEPS,
        learning_starts=chosen.get("learning_starts", 1000),
        batch_size=256, tau=0.005, gamma=0.99, train_freq=1, gradient_steps=1,
        action_noise=noise, policy_kwargs={"net_arch": [256, 256]}, device="cpu", seed=seed,
    )  # fmt: skip
    started = time.perf_counter()
    model.learn(total_timesteps=STEPS)
    seconds = time.perf_counter() - started
    returns, _ = evaluate_policy(
        model, gym.make(ENV), n_eval_episodes=10, deterministic=True, return_episode_rewards=True
    )
    return {"seed": seed, "final": float(np.mean(returns)), "seconds": seconds}


def main() -> int:
    try:
        return check()
    except (subprocess.CalledProcessError, KeyboardInterrupt) as exc:
        code = exc.returncode if isinstance(exc, subprocess.CalledProcessError) else 130
        print(
            f"error: the check stopped (exit code {code}); run `make check-halfcheetah` "
            "again to resume it where it stopped.",
            file=sys.stderr,
        )
        return 1


def check() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.parse_args()
    results: dict[str, Any] = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    results.setdefault("cpu", cpu())

    if "chosen" not in results:
        with ThreadPoolExecutor(max_workers=2) as pool:
            jobs = [
                pool.submit(compare, f"check256-tune-{name(c)}", 1, 100, STEPS // 2, c)
                for c in CANDIDATES
            ]
            for job in jobs:
                job.result()
        tuning = {name(c): finals(f"check256-tune-{name(c)}")[0] for c in CANDIDATES}
        results["tuning (seed 100, 100k steps)"] = tuning
        results["chosen"] = max(CANDIDATES, key=lambda c: tuning[name(c)])
        RESULTS.write_text(json.dumps(results, indent=1) + "\n")
    chosen = results["chosen"]

    group = f"check256-{name(chosen)}"
    with ThreadPoolExecutor(max_workers=2) as pool:
        check = pool.submit(compare, group, 3, 0, STEPS, chosen)
        done = results.get("sb3", {}).get("settings") == chosen
        baseline = None if done else pool.submit(sb3, chosen, 0)
        check.result()
        if baseline is not None:
            results["sb3"] = {**baseline.result(), "settings": chosen}
    values = finals(group)
    results["mddpg ddpg"] = {"seeds": [0, 1, 2], "finals": values, "mean": float(np.mean(values))}
    RESULTS.write_text(json.dumps(results, indent=1) + "\n")
    print(json.dumps(results, indent=1))
    mean = results["mddpg ddpg"]["mean"]
    met = mean >= TARGET
    verdict = "met" if met else "missed"
    print(f"\nmean {mean:.0f} over seeds 0-2: the target of {TARGET:,} is {verdict}")
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())
