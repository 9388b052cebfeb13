"""Grid throughput benchmark (run by `make bench-grid`): a comparison grid trained as packs
against the same grid one process per run, and against Stable-Baselines3 DDPG.

The grid: {ddpg, ddpg-param, multi} x 5 seeds = 15 runs of one env, each with a budget of
`learning_starts + timed` env steps (one update per collected transition per agent after
learning starts, batch 256, no evaluations, CPU, fp32). Measured on one machine in one
run, each variant as a whole grid from the first process start to the last run's end
(start-up and warm-up included, for every variant alike):

- `compare`: today's grid without packs, `mddpg compare --pack none --jobs 2` (one
  process per run, 2 at a time, 1 torch thread each);
- `packed`: `mddpg compare --jobs 2` (the default: each env's runs split into 2 packs,
  one process each, 1 thread each);
- `one-pack`: one pack of all 15 runs in one process on 2 threads;
- `sb3`: Stable-Baselines3 DDPG at the same settings, the 15 runs as 2 parallel 1-thread
  processes (ddpg-param and multi have no SB3 counterpart, so all 15 are SB3 DDPG).

Prints total env steps/s of each grid, the ratios, and the share of the machine's
2-thread fp32 matmul rate the packed grid's updates reach; writes JSON (`--out`).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_throughput import matmul_peak, update_flops

ENVS = {  # env -> (hidden, obs, act)
    "Pendulum-v1": (64, 3, 1),
    "InvertedDoublePendulum-v5": (64, 9, 1),
    "HalfCheetah-v5": (256, 17, 6),
}
ALGOS = ("ddpg", "ddpg-param", "multi")
SEEDS = 5
BATCH, LEARNING_STARTS = 256, 1000


def settings(env: str, hidden: int, steps: int) -> dict[str, Any]:
    return {
        "hidden": hidden,
        "batch_size": BATCH,
        "learning_starts": LEARNING_STARTS,
        "eval_every": 0,
        "eval_episodes": 1,
        "checkpoint_every": 0,
        "device": "cpu",
        "steps": steps,
    }


def grid_jobs(env: str, hidden: int, steps: int, threads: int) -> list[Any]:
    from mddpg_cli.compare import Job

    return [
        Job(
            env,
            algo,
            seed,
            {
                **settings(env, hidden, steps),
                "algo": algo,
                "env": env,
                "seed": seed,
                "threads": threads,
            },
        )
        for algo in ALGOS
        for seed in range(SEEDS)
    ]


def time_compare(
    env: str, hidden: int, steps: int, pack: int | None, jobs: int, threads: int
) -> float:
    """Wall seconds of the grid through compare's own local backend."""
    from mddpg_cli import compare as grid

    cells = grid_jobs(env, hidden, steps, threads)
    packs = grid.into_packs(cells, pack, jobs)
    with tempfile.TemporaryDirectory() as folder:
        db = f"sqlite:///{Path(folder) / 'bench.db'}"
        from mddpg_cli.store import Store

        Store(db)  # created once, before the workers
        start = time.perf_counter()
        errors = grid.run_local(packs, db, "bench", jobs, lambda: None)
        seconds = time.perf_counter() - start
    if errors:
        raise RuntimeError("; ".join(errors))
    return seconds


def sb3_run(job: tuple[str, int, int, int]) -> None:
    import gymnasium as gym
    import numpy as np
    import torch
    from stable_baselines3 import DDPG
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise

    import mddpg_cli.envs  # noqa: F401  (quiets MuJoCo's deprecation notice)

    env_id, hidden, steps, seed = job
    torch.set_num_threads(1)
    env = gym.make(env_id)
    act = env.action_space.shape[0]
    model = DDPG(
        "MlpPolicy",
        env,
        learning_rate=1e-3,
        buffer_size=steps,
        learning_starts=LEARNING_STARTS,
        batch_size=BATCH,
        tau=0.005,
        gamma=0.99,
        train_freq=1,
        gradient_steps=1,
        action_noise=OrnsteinUhlenbeckActionNoise(np.zeros(act), 0.2 * np.ones(act)),
        policy_kwargs={"net_arch": [hidden, hidden]},
        device="cpu",
        seed=seed,
        verbose=0,
    )
    model.learn(total_timesteps=steps)
    env.close()


def time_sb3(env: str, hidden: int, steps: int, jobs: int) -> float:
    runs = [(env, hidden, steps, k) for k in range(len(ALGOS) * SEEDS)]
    start = time.perf_counter()
    with mp.get_context("spawn").Pool(jobs, maxtasksperchild=1) as pool:
        pool.map(sb3_run, runs, chunksize=1)
    return time.perf_counter() - start


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--envs", default=",".join(ENVS))
    parser.add_argument("--timed", type=int, default=1500, help="env steps after warm-up")
    parser.add_argument("--variants", default="compare,packed,one-pack,sb3")
    parser.add_argument("--out", default="experiments/bench_grid_results.json")
    args = parser.parse_args()
    steps = LEARNING_STARTS + args.timed
    runs = len(ALGOS) * SEEDS
    peak = matmul_peak(2, "fp32")
    results: dict[str, Any] = {
        "cpu": cpu_name(),
        "cores": mp.cpu_count(),
        "steps_per_run": steps,
        "runs": runs,
        "fp32_matmul_peak_2_threads_gflops": peak,
        "envs": {},
    }
    print(f"{cpu_name()}, {mp.cpu_count()} cores; 2-thread fp32 matmul peak {peak:.0f} GFLOP/s")
    for env in args.envs.split(","):
        hidden, obs, act = ENVS[env]
        row: dict[str, Any] = {"hidden": hidden}
        for variant in args.variants.split(","):
            if variant == "compare":
                seconds = time_compare(env, hidden, steps, pack=1, jobs=2, threads=1)
            elif variant == "packed":
                seconds = time_compare(env, hidden, steps, pack=None, jobs=2, threads=1)
            elif variant == "one-pack":
                seconds = time_compare(env, hidden, steps, pack=runs, jobs=1, threads=2)
            else:
                seconds = time_sb3(env, hidden, steps, jobs=2)
            rate = runs * steps / seconds
            # Agent updates: every env step after learning starts is one agent update.
            gflops = runs * (steps - LEARNING_STARTS) * update_flops(obs, act, hidden, BATCH)
            row[variant] = {
                "seconds": seconds,
                "env_steps_per_s": rate,
                "gflop_per_s": gflops / seconds / 1e9,
            }
            print(f"{env} {hidden}-{hidden} {variant}: {seconds:.0f} s, {rate:.0f} env steps/s")
            sys.stdout.flush()
        base = row.get("compare", {}).get("env_steps_per_s")
        sb3 = row.get("sb3", {}).get("env_steps_per_s")
        for value in list(row.values()):
            if not isinstance(value, dict):
                continue
            if base:
                value["vs_compare"] = value["env_steps_per_s"] / base
            if sb3:
                value["vs_sb3"] = value["env_steps_per_s"] / sb3
            value["fraction_of_peak"] = value["gflop_per_s"] / peak
        results["envs"][env] = row
    print()
    print("| env | nets | variant | env steps/s | vs compare | vs SB3 | GFLOP/s | of peak |")
    print("|---|---|---|---|---|---|---|---|")
    for env, row in results["envs"].items():
        for variant, v in row.items():
            if not isinstance(v, dict):
                continue
            print(
                f"| {env} | {row['hidden']}-{row['hidden']} | {variant} | "
                f"{v['env_steps_per_s']:.0f} | {v.get('vs_compare', 0):.2f}x | "
                f"{v.get('vs_sb3', 0):.2f}x | {v['gflop_per_s']:.0f} | "
                f"{v['fraction_of_peak']:.0%} |"
            )
    Path(args.out).write_text(json.dumps(results, indent=2))
    print(f"\nwritten to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
