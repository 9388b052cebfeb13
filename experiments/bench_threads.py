"""Threads under contention (run by `make bench-grid`): `mddpg train`'s env steps/s with its
default threads, with 1 and with 2 threads, each alone and beside a second CPU-heavy
process (another `mddpg train`), all in this one run.

Each measurement is a fresh process training what `mddpg train --algo multi --env
HalfCheetah-v5 --no-env-settings` trains (the package's own runner, spawned), timed
over env steps `learning_starts + warmup` to the end (from the database's episode
clocks); the competitor, when there is one, trains the same run with 1 thread for the
whole measurement. Prints the rates and each one's ratio to the 1-thread rate in the
same conditions; writes JSON (`--out`).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import tempfile
import time
from pathlib import Path
from typing import Any

# `mddpg train --algo multi --env HalfCheetah-v5 --no-env-settings` with these settings.
SETTINGS = {
    "algo": "multi",
    "env": "HalfCheetah-v5",
    "eval_every": 0,
    "eval_episodes": 1,
    "learning_starts": 1000,
}


def train(settings: dict[str, Any], db: str) -> None:
    """One run, as `mddpg train` trains it, in the process that calls it."""
    from mddpg_cli.config import build_config
    from mddpg_cli.runner import execute

    execute(build_config({**SETTINGS, **settings}), db)


def start(settings: dict[str, Any], db: str) -> Any:
    """`train` in a fresh process of its own (spawned: nothing carries over)."""
    process = mp.get_context("spawn").Process(target=train, args=(settings, db))
    process.start()
    return process


def rate(threads: int | None, steps: int, warmup: int, competitor: bool) -> float:
    """Env steps/s of one training process after `warmup` env steps (threads None:
    torch's default)."""
    from mddpg_cli.store import Store, read_frame

    with tempfile.TemporaryDirectory() as folder:
        other = None
        if competitor:
            other = start({"steps": 10 * steps, "threads": 1}, str(Path(folder) / "other.db"))
            time.sleep(5)  # the competitor is past its start-up
        db = str(Path(folder) / "bench.db")
        try:
            measured = start({"steps": steps, "threads": 0 if threads is None else threads}, db)
            measured.join()
            if measured.exitcode != 0:
                raise RuntimeError(f"the measured run failed (exit code {measured.exitcode})")
        finally:
            if other is not None:
                other.kill()
                other.join()
        store = Store(db, create=False)
        (run,) = store.runs()
        episodes = read_frame(store, "episodes", [run.id]).sort_values("env_steps")
    rows = list(zip(episodes["env_steps"], episodes["wall_s"], strict=True))
    begin = next(r for r in rows if r[0] >= 1000 + warmup)
    end = rows[-1]
    return float((end[0] - begin[0]) / (end[1] - begin[1]))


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
        for label, threads in (("default", None), ("1 thread", 1), ("2 threads", 2)):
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
