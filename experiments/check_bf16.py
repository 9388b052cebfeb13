"""bf16 learning check (issue 4): does `--precision bf16` learn like fp32?

`multi`, 3 seeds each, in fp32 and in bf16: Pendulum-v1 at 20k total env steps and
HalfCheetah-v5 at 50k, with each env's experiment file otherwise. Each run goes through
`mddpg train`'s code path (two worker processes, one torch thread each, one SQLite
file). It prints each precision's final deterministic eval returns with the bootstrap
95% interval of their mean, and passes when each precision's mean lies inside the other
precision's interval. Usage: `python experiments/check_bf16.py [--db FILE]`.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np
from learning_run import train_to_final

BUDGETS = {"Pendulum-v1": 20_000, "HalfCheetah-v5": 50_000}
PRECISIONS = ("fp32", "bf16")
SEEDS = (0, 1, 2)
ALGO = "multi"


def _one(job: tuple[str, str, int, str]) -> tuple[str, str, int, float, float]:
    env, precision, seed, db = job
    steps = BUDGETS[env]
    run_id, final, seconds = train_to_final(
        env, ALGO, seed, db, steps=steps, eval_every=steps // 5, precision=precision
    )
    print(
        f"  {env:15s} {precision} seed {seed}: {final:8.1f} "
        f"({seconds:.0f} s, {steps / seconds:.0f} env steps/s, run {run_id})",
        flush=True,
    )
    return env, precision, seed, final, seconds


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--db", default="check_bf16.db")
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    Path(args.db).unlink(missing_ok=True)
    from mddpg_cli.stats import mean_ci
    from mddpg_cli.store import Store

    Store(args.db)  # create the schema once, before the workers race for it
    # Longest runs first, so the two workers finish together.
    jobs = [
        (env, p, seed, args.db)
        for env in sorted(BUDGETS, key=lambda e: -BUDGETS[e])
        for p in PRECISIONS
        for seed in SEEDS
    ]
    started = time.perf_counter()
    with mp.get_context("spawn").Pool(args.jobs) as pool:
        results = pool.map(_one, jobs, chunksize=1)
    print(
        f"\nmulti, final deterministic eval return (mean of the final evaluation's "
        f"episodes), {time.perf_counter() - started:.0f} s in all\n"
    )
    print("| env | steps | precision | seeds 0 / 1 / 2 | mean | 95% CI | run time (s) |")
    print("|---|---|---|---|---|---|---|")
    failures = 0
    for env, steps in BUDGETS.items():
        stats = {}
        for p in PRECISIONS:
            rows = sorted((r for r in results if r[0] == env and r[1] == p), key=lambda r: r[2])
            values = np.array([r[3] for r in rows])
            stats[p] = (float(values.mean()), mean_ci(values))
            print(
                f"| {env} | {steps} | {p} | {' / '.join(f'{v:.0f}' for v in values)} | "
                f"{values.mean():.1f} | [{stats[p][1][0]:.1f}, {stats[p][1][1]:.1f}] | "
                f"{sum(r[4] for r in rows):.0f} |"
            )
        inside = all(
            stats[b][1][0] <= stats[a][0] <= stats[b][1][1]
            for a, b in (PRECISIONS, PRECISIONS[::-1])
        )
        failures += not inside
        print(f"|  |  | each mean inside the other's CI | {'yes' if inside else 'NO'} |  |  |  |")
    print(f"\n{'bf16 learns like fp32' if not failures else 'bf16 differs from fp32'}")
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
