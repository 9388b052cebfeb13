"""Grid throughput benchmark (run by `make bench-grid`): a comparison grid trained as packs
against the same grid one process per run, and against Stable-Baselines3 DDPG.

The grid: {ddpg, ddpg-param, multi} x 5 seeds = 15 runs of one env (one update per
collected transition per agent after 1,000 learning-start steps, batch 256, no
evaluations, CPU, fp32). Each variant trains the whole grid twice, with a short and a
long budget per run, timed from the first process start to the last run's end; its
rate is the difference in env steps over the difference in seconds, so process
start-up, env creation and the warm-up before learning starts cancel out and what is
left is the steady rate of training (`--timed` env steps per run). All in one run on
one machine:

- `compare`: today's grid without packs, `mddpg compare --pack none --jobs 2` (one
  process per run, 2 at a time, 1 torch thread each);
- `packed`: the 15 runs dealt out into 2 packs (one process each, 1 thread each), as
  `mddpg compare --jobs 2` does with `--pack auto` for networks up to 128 wide;
- `one-pack`: one pack of all 15 runs in one process on 2 threads;
- `sb3`: Stable-Baselines3 DDPG at the same settings, the 15 runs as 2 parallel 1-thread
  processes (ddpg-param and multi have no SB3 counterpart, so all 15 are SB3 DDPG).

The mddpg variants run the compiled update (`--compile on`, which `compile auto` picks at
real budgets; the timed grids are too short for auto to pick it); `-eager` after a
variant's name runs it with `--compile off`, the update before compiling. A compiled
variant trains its long grid once untimed first: each size of population a pack compiles
(a gathered size at its 101st meeting with it) compiles from a cold cache the first time
(about 20 s) and in each later process from the warm one (a few seconds), so the timed
grids pay warm compiles only, which mostly cancel out with the rest of the start-up.
The ratios are against `compare` (compiled, as compare runs it at real budgets) and
`compare-eager`.

Prints total env steps/s of each grid, the ratios, and the share of the machine's
2-thread fp32 matmul rate the packed grid's updates reach; writes JSON (`--out`).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_throughput import full_pack_probe, matmul_peak, sb3_ddpg, update_flops
from machine import cpu

ENVS = {  # env -> (hidden, obs, act)
    "Pendulum-v1": (64, 3, 1),
    "InvertedDoublePendulum-v5": (64, 9, 1),
    "HalfCheetah-v5": (256, 17, 6),
}
ALGOS = ("ddpg", "ddpg-param", "multi")
SEEDS = 5
BATCH, LEARNING_STARTS = 256, 1000


def settings(env: str, hidden: int, steps: int, compiled: bool) -> dict[str, Any]:
    return {
        "compile": "on" if compiled else "off",
        "hidden": hidden,
        "batch_size": BATCH,
        "learning_starts": LEARNING_STARTS,
        "eval_every": 0,
        "eval_episodes": 1,
        "checkpoint_every": 0,
        "device": "cpu",
        "steps": steps,
    }


def grid_jobs(env: str, hidden: int, steps: int, threads: int, compiled: bool) -> list[Any]:
    from mddpg_cli.config import build_config
    from mddpg_cli.grid import Job

    return [
        Job(
            build_config(
                {
                    **settings(env, hidden, steps, compiled),
                    "algo": algo,
                    "env": env,
                    "seed": seed,
                    "threads": threads,
                }
            )
        )
        for algo in ALGOS
        for seed in range(SEEDS)
    ]


def time_compare(
    env: str, hidden: int, steps: int, pack: int | None, jobs: int, threads: int, compiled: bool
) -> float:
    """Wall seconds of the grid through compare's own local backend."""
    from mddpg_cli import grid

    cells = grid_jobs(env, hidden, steps, threads, compiled)
    # pack None: the runs dealt out to the workers as compare's --pack auto deals out
    # narrow networks (each pack a mix of all three methods), at any width.
    packs = (
        [cells[k::jobs] for k in range(jobs)]
        if pack is None
        else grid.into_packs(cells, pack, jobs)
    )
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
    import torch

    import mddpg_cli.envs  # noqa: F401  (quiets MuJoCo's deprecation notice)

    env_id, hidden, steps, seed = job
    torch.set_num_threads(1)
    env = gym.make(env_id)
    sb3_ddpg(env, hidden, steps, seed).learn(total_timesteps=steps)
    env.close()


def time_sb3(env: str, hidden: int, steps: int, jobs: int) -> float:
    runs = [(env, hidden, steps, k) for k in range(len(ALGOS) * SEEDS)]
    start = time.perf_counter()
    with mp.get_context("spawn").Pool(jobs, maxtasksperchild=1) as pool:
        pool.map(sb3_run, runs, chunksize=1)
    return time.perf_counter() - start


def grid_seconds(variant: str, env: str, hidden: int, budget: int) -> float:
    """Wall seconds of the whole grid of one variant at `budget` env steps per run."""
    name, compiled = variant.removesuffix("-eager"), not variant.endswith("-eager")
    if name == "compare":
        return time_compare(env, hidden, budget, 1, jobs=2, threads=1, compiled=compiled)
    if name == "packed":
        return time_compare(env, hidden, budget, None, jobs=2, threads=1, compiled=compiled)
    if name == "one-pack":
        runs = len(ALGOS) * SEEDS
        return time_compare(env, hidden, budget, runs, jobs=1, threads=2, compiled=compiled)
    return time_sb3(env, hidden, budget, jobs=2)


GRID_PACK = """
from mddpg_cli.config import build_config
from mddpg_cli.trainer import Pack
configs = [build_config({"algo": a, "env": "HalfCheetah-v5", "seed": s, "steps": 210_000,
                    "eval_every": 0, "eval_episodes": 10, "threads": 1})
           for a in ("ddpg", "ddpg-param", "multi") for s in range(5)]
pack = Pack(configs)
pack.buffers.size[:] = pack.buffers.capacity  # every ring full, as at the end of the runs
"""


def pack_memory() -> float:
    """Peak resident MB of a 15-run HalfCheetah-v5 pack (256-256) with every ring full."""
    return full_pack_probe(GRID_PACK, 600)[-1] / 1e6


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--envs", default=",".join(ENVS))
    parser.add_argument("--timed", type=int, default=2000, help="timed env steps per run")
    parser.add_argument("--warmup", type=int, default=500, help="env steps after learning starts")
    parser.add_argument(
        "--variants", default="compare,compare-eager,packed,packed-eager,one-pack,sb3"
    )
    parser.add_argument("--out", default="experiments/bench_grid_results.json")
    parser.add_argument("--memory-only", action="store_true", help="only the pack's memory")
    args = parser.parse_args()
    if args.memory_only:
        print(f"15-run HalfCheetah-v5 pack, 210,000 steps each: {pack_memory():.0f} MB peak")
        return 0
    short = LEARNING_STARTS + args.warmup
    steps = short + args.timed
    runs = len(ALGOS) * SEEDS
    peak = matmul_peak(2, "fp32")
    results: dict[str, Any] = {
        "cpu": cpu(),
        "cores": mp.cpu_count(),
        "steps_per_run": [short, steps],
        "runs": runs,
        "fp32_matmul_peak_2_threads_gflops": peak,
        "envs": {},
    }
    print(f"{cpu()}, {mp.cpu_count()} cores; 2-thread fp32 matmul peak {peak:.0f} GFLOP/s")
    for env in args.envs.split(","):
        hidden, obs, act = ENVS[env]
        row: dict[str, Any] = {"hidden": hidden}
        for variant in args.variants.split(","):
            if not variant.endswith("-eager") and variant != "sb3":
                grid_seconds(variant, env, hidden, steps)  # fills the compile cache
            short_s = grid_seconds(variant, env, hidden, short)
            long_s = grid_seconds(variant, env, hidden, steps)
            seconds = long_s - short_s
            rate = runs * args.timed / seconds
            # Agent updates: every env step after learning starts is one agent update.
            gflops = runs * args.timed * update_flops(obs, act, hidden, BATCH)
            row[variant] = {
                "short_grid_s": short_s,
                "long_grid_s": long_s,
                "env_steps_per_s": rate,
                "gflop_per_s": gflops / seconds / 1e9,
            }
            print(
                f"{env} {hidden}-{hidden} {variant}: grids of {short} and {steps} steps per "
                f"run in {short_s:.0f} and {long_s:.0f} s: {rate:.0f} env steps/s"
            )
            sys.stdout.flush()
        base = row.get("compare", {}).get("env_steps_per_s")
        eager = row.get("compare-eager", {}).get("env_steps_per_s")
        sb3 = row.get("sb3", {}).get("env_steps_per_s")
        for value in list(row.values()):
            if not isinstance(value, dict):
                continue
            if base:
                value["vs_compare"] = value["env_steps_per_s"] / base
            if eager:
                value["vs_compare_eager"] = value["env_steps_per_s"] / eager
            if sb3:
                value["vs_sb3"] = value["env_steps_per_s"] / sb3
            value["fraction_of_peak"] = value["gflop_per_s"] / peak
        results["envs"][env] = row
    results["pack_15_halfcheetah_210k_peak_rss_mb"] = memory = pack_memory()
    print(f"15-run HalfCheetah-v5 pack (256-256), 210,000 steps each: {memory:.0f} MB peak")
    print()
    print(
        "| env | nets | variant | env steps/s | vs compare | vs compare-eager | vs SB3 | "
        "GFLOP/s | of peak |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for env, row in results["envs"].items():
        for variant, v in row.items():
            if not isinstance(v, dict):
                continue
            print(
                f"| {env} | {row['hidden']}-{row['hidden']} | {variant} | "
                f"{v['env_steps_per_s']:.0f} | {v.get('vs_compare', 0):.2f}x | "
                f"{v.get('vs_compare_eager', 0):.2f}x | "
                f"{v.get('vs_sb3', 0):.2f}x | {v['gflop_per_s']:.0f} | "
                f"{v['fraction_of_peak']:.0%} |"
            )
    Path(args.out).write_text(json.dumps(results, indent=2))
    print(f"\nwritten to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
