"""Learning check (issue 2): every method, 2 seeds, Pendulum-v1 20k and InvertedPendulum-v5 30k.

Each run takes its env's settings file (`mddpg_cli/settings/*.toml`, the ones `compare`
uses too) and runs through the same code path as `mddpg train` (two worker processes,
one torch thread each, one SQLite file); it prints the final deterministic eval
returns against the targets. Usage: `python experiments/check_learning.py [--db FILE]`.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from pathlib import Path

from learning_run import train_to_final

TARGETS = {"Pendulum-v1": (20_000, -200.0), "InvertedPendulum-v5": (30_000, 900.0)}
ALGOS = ("ddpg", "ddpg-param", "multi")
SEEDS = (0, 1)


def _one(job: tuple[str, str, int, str]) -> tuple[str, str, int, int, float]:
    algo, env, seed, db = job
    run_id, final, seconds = train_to_final(env, algo, seed, db, steps=TARGETS[env][0])
    print(
        f"  {env:22s} {algo:11s} seed {seed}: {final:8.1f} ({seconds:.0f} s, run {run_id})",
        flush=True,
    )
    return env, algo, seed, run_id, final


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--db", default="check_learning.db")
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    Path(args.db).unlink(missing_ok=True)
    from mddpg_cli.store import Store

    Store(args.db)  # create the schema once, before the workers race for it
    jobs = [(algo, env, seed, args.db) for env in TARGETS for algo in ALGOS for seed in SEEDS]
    started = time.perf_counter()
    with mp.get_context("spawn").Pool(args.jobs) as pool:
        results = pool.map(_one, jobs, chunksize=1)
    finals = {(env, algo, seed): ret for env, algo, seed, _, ret in results}
    print(
        f"\nfinal deterministic eval return (mean of the final evaluation's episodes), "
        f"{time.perf_counter() - started:.0f} s in all\n"
    )
    print("| env | steps | target | " + " | ".join(ALGOS) + " |")
    print("|---|---|---|" + "---|" * len(ALGOS))
    failures = 0
    for env, (steps, target) in TARGETS.items():
        cells = []
        for algo in ALGOS:
            values = [finals[(env, algo, s)] for s in SEEDS]
            failures += sum(v < target for v in values)
            cells.append(" / ".join(f"{v:.0f}" for v in values))
        print(f"| {env} | {steps} | >= {target:.0f} | " + " | ".join(cells) + " |")
    print(f"\n{'all targets met' if not failures else f'{failures} run(s) missed the target'}")
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
