"""Which network loses the learning in bf16? (issue 19, lever 4)

`--precision bf16` learned much worse than fp32 on HalfCheetah-v5 (`check_bf16.py`:
417 against 1,234 at 50k env steps, 3 seeds of multi). Here bf16 goes into one network
at a time: the actor's hidden layers alone (`bf16-actor`) or the critic's alone
(`bf16-critic`); in both, the output layers, the TD target, the weights and Adam stay
fp32. Each arm trains multi on HalfCheetah-v5 with its experiment file, at 100k env
steps, 5 seeds (0-4), every arm on the eager update (`--compile off`) so that precision
is the only difference. Two worker processes, one torch thread each, one SQLite file.

Prints per arm the final deterministic eval return (mean of the last evaluation's
episodes) and the mean over all evaluations (the area under the learning curve), each
with its bootstrap 95% interval and the exact permutation p-value against fp32; writes
experiments/bf16_parts.json.

    .venv/bin/python experiments/check_bf16_parts.py [--arms fp32,bf16-actor,bf16-critic]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np
from learning_run import train_to_final
from machine import cpu

ENV, ALGO, STEPS = "HalfCheetah-v5", "multi", 100_000
SEEDS = (0, 1, 2, 3, 4)
OUT = Path(__file__).with_name("bf16_parts.json")


def _one(job: tuple[str, int, str, int]) -> tuple[str, int, int, float, float]:
    arm, seed, db, steps = job
    run_id, final, seconds = train_to_final(
        ENV, ALGO, seed, db, steps=steps, precision=arm, compile="off"
    )
    print(f"  {arm:12s} seed {seed}: {final:8.1f} ({seconds:.0f} s, run {run_id})", flush=True)
    return arm, seed, run_id, final, seconds


def _curve_means(db: str, run_ids: list[int]) -> list[float]:
    """Each run's mean eval return over all its evaluations (the curve's area / length)."""
    from mddpg_cli.store import Store

    store = Store(db)
    means = []
    for run_id in run_ids:
        returns = [e.mean_return for e in store.evaluations(run_id)]
        means.append(float(np.mean(returns)))
    return means


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--db", default=str(OUT.with_suffix(".db")))
    parser.add_argument("--arms", default="fp32,bf16-actor,bf16-critic")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--steps", type=int, default=STEPS, help="env steps per run")
    parser.add_argument("--out", default=str(OUT))
    args = parser.parse_args()
    from mddpg_cli.stats import mean_ci, permutation_p_value
    from mddpg_cli.store import Store

    arms = args.arms.split(",")
    for suffix in ("", "-wal", "-shm"):  # a fresh file, with no journal of an earlier one
        Path(args.db + suffix).unlink(missing_ok=True)
    Store(args.db)  # the schema once, before the workers race for it
    jobs = [(arm, seed, args.db, args.steps) for seed in SEEDS for arm in arms]  # arms side by side
    started = time.perf_counter()
    with mp.get_context("spawn").Pool(args.jobs) as pool:
        results = pool.map(_one, jobs, chunksize=1)
    wall = time.perf_counter() - started
    table: dict[str, dict[str, object]] = {}
    for arm in arms:
        rows = sorted((r for r in results if r[0] == arm), key=lambda r: r[1])
        finals = np.array([r[3] for r in rows])
        curves = np.array(_curve_means(args.db, [r[2] for r in rows]))
        table[arm] = {"final": finals.tolist(), "curve_mean": curves.tolist()}
    base = table.get("fp32")
    seeds = f"seeds {SEEDS[0]}-{SEEDS[-1]}"
    print(f"\n{ALGO} on {ENV}, {args.steps:,} env steps, {seeds}; {wall:.0f} s\n")
    print("| arm | final, per seed | mean | 95% CI | p vs fp32 | curve mean | 95% CI | p vs fp32 |")
    print("|---|---|---|---|---|---|---|---|")
    for arm, t in table.items():
        cells = []
        for key in ("final", "curve_mean"):
            values = np.array(t[key])
            low, high = mean_ci(values)
            p = permutation_p_value(values, np.array(base[key])) if base and arm != "fp32" else None
            t[f"{key}_ci"], t[f"{key}_p_vs_fp32"] = [low, high], p
            shown = "-" if p is None else f"{p:.3f}"
            cells.append(f"{values.mean():.0f} | [{low:.0f}, {high:.0f}] | {shown}")
        finals = " / ".join(f"{v:.0f}" for v in t["final"])  # type: ignore[attr-defined]
        print(f"| {arm} | {finals} | {cells[0]} | {cells[1]} |")
    Path(args.out).write_text(
        json.dumps(
            {"cpu": cpu(), "env": ENV, "algo": ALGO, "steps": args.steps, "seeds": list(SEEDS),
             "compile": "off", "wall_s": round(wall), "arms": table},
            indent=1,
        )
        + "\n"
    )  # fmt: skip
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
