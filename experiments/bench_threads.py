"""Threads under contention (run by `make bench-grid`): `mddpg train`'s env steps/s with its
default threads, with 1 and with 2 threads, each alone and beside a second CPU-heavy
process (another `mddpg train`), all in this one run.

Each measurement is a fresh `mddpg train --algo multi --env HalfCheetah-v5` process timed
over env steps `learning_starts + warmup` to the end (from the database's episode
clocks); the competitor, when there is one, trains the same run with 1 thread for the
whole measurement. Prints the rates and each one's ratio to the 1-thread rate in the
same conditions; writes JSON (`--out`).
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

TRAIN = [
    sys.executable,
    "-m",
    "mddpg_cli.cli",
    "train",
    "--algo",
    "multi",
    "--env",
    "HalfCheetah-v5",
    "--eval-every",
    "0",
    "--eval-episodes",
    "1",
    "--no-env-settings",
    "--learning-starts",
    "1000",
]


def rate(threads: str | None, steps: int, warmup: int, competitor: bool) -> float:
    """Env steps/s of one `mddpg train` after `warmup` env steps (threads None: default)."""
    with tempfile.TemporaryDirectory() as folder:
        other = None
        if competitor:
            other = subprocess.Popen(
                [
                    *TRAIN,
                    "--steps",
                    str(10 * steps),
                    "--threads",
                    "1",
                    "--db",
                    str(Path(folder) / "other.db"),
                ],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            time.sleep(5)  # the competitor is past its start-up
        db = Path(folder) / "bench.db"
        args = [*TRAIN, "--steps", str(steps), "--db", str(db)]
        if threads is not None:
            args += ["--threads", threads]
        try:
            subprocess.run(args, check=True, capture_output=True)
        finally:
            if other is not None:
                other.kill()
                other.wait()
        with sqlite3.connect(db) as con:
            rows = con.execute("select env_steps, wall_s from episodes order by idx").fetchall()
    start = next(r for r in rows if r[0] >= 1000 + warmup)
    end = rows[-1]
    return (end[0] - start[0]) / (end[1] - start[1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=6000, help="budget of each measured run")
    parser.add_argument("--warmup", type=int, default=2000)
    parser.add_argument("--out", default="experiments/bench_threads_results.json")
    args = parser.parse_args()
    results: dict[str, Any] = {}
    for competitor in (False, True):
        where = "beside a second process" if competitor else "alone"
        row = {}
        for label, threads in (("default", None), ("1 thread", "1"), ("2 threads", "2")):
            row[label] = rate(threads, args.steps, args.warmup, competitor)
            print(f"{where}, {label}: {row[label]:.0f} env steps/s", flush=True)
        results[where] = {
            k: {"env_steps_per_s": v, "vs_1_thread": v / row["1 thread"]} for k, v in row.items()
        }
    print("\n| conditions | threads | env steps/s | vs 1 thread |\n|---|---|---|---|")
    for where, row in results.items():
        for label, v in row.items():
            print(f"| {where} | {label} | {v['env_steps_per_s']:.0f} | {v['vs_1_thread']:.2f}x |")
    Path(args.out).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
