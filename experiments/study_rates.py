"""The paper study's training rates on the compiled update against the eager one.

Each env's group of the paper study (experiments/paper) trained its seeds 0-4 as two
packs on two cores, on the eager update (it ran before `--compile` existed). Here those
two packs, with each run's stored settings, train again side by side through compare's
local backend: once on the eager update (`--compile off`) and once compiled (`--compile
on`, which `compile auto` now picks for these budgets). Each path trains the packs
twice, with a short and a long budget per run, and its rate is the difference in env
steps over the difference in seconds, so process start-up, env creation, the compile
and the steps before learning starts cancel out (evaluations and checkpoints off: both
paths evaluate alike), the two paths interleaved (eager short, compiled short, eager
long, compiled long). The compiled path trains its long budget once untimed first, so
that each population size its packs compile is in inductor's cache (a pack compiles a
gathered size at its 101st meeting with it, which the long budget may reach and the
short one not) and the timed grids pay warm compiles only. The group's stored wall
time, scaled by the ratio of the two rates, is what the group would take on the
compiled update. Writes experiments/study_rates.json with the CPU.

    .venv/bin/python experiments/study_rates.py [--timed 2000]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from machine import cpu

from mddpg_cli import grid
from mddpg_cli.config import build_config
from mddpg_cli.store import Store

PAPER = Path(__file__).parent / "paper"
GROUPS = {
    "pendulum": "Pendulum-v1",
    "inverted_pendulum": "InvertedPendulum-v5",
    "inverted_double_pendulum": "InvertedDoublePendulum-v5",
    "half_cheetah": "HalfCheetah-v5",
}
WARM = 500  # env steps per run after learning starts, before the timed window


def sitting(name: str) -> tuple[list[list[dict[str, Any]]], float, int]:
    """Seeds 0-4 of the stored group: each pack's run settings, its wall time (the
    longest run's clock) and its env steps in all."""
    packs: dict[str, list[Any]] = {}
    for run in Store(str(PAPER / f"{name}.db"), create=False).runs():
        if run.seed <= 4:
            packs.setdefault(run.pack or f"run-{run.id}", []).append(run)
    runs = [r for p in packs.values() for r in p]
    wall = max(r.wall_s for r in runs)
    return (
        [[dict(r.config) for r in p] for p in packs.values()],
        wall,
        sum(r.env_steps for r in runs),
    )


def grid_seconds(packs: list[list[dict[str, Any]]], extra: int, compiled: bool) -> float:
    """Wall seconds of the packs trained side by side, each run `extra` env steps past
    its learning start."""

    def job(c: dict[str, Any]) -> grid.Job:
        steps = c["learning_starts"] + extra
        switch = "on" if compiled else "off"
        off = {"eval_every": 0, "checkpoint_every": 0}
        return grid.Job(build_config({**c, "steps": steps, **off, "compile": switch}))

    jobs = [[job(c) for c in pack] for pack in packs]
    with tempfile.TemporaryDirectory() as folder:
        db = f"sqlite:///{Path(folder) / 'rates.db'}"
        Store(db)  # the schema once, before the workers
        started = time.perf_counter()
        errors = grid.run_local(jobs, db, "rates", len(jobs), lambda: None)
        seconds = time.perf_counter() - started
    if errors:
        raise RuntimeError("; ".join(errors))
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--timed", type=int, default=2000, help="timed env steps per run")
    parser.add_argument("--groups", default=",".join(GROUPS))
    args = parser.parse_args()
    rows = []
    for name in args.groups.split(","):
        packs, wall, env_steps = sitting(name)
        runs = sum(len(p) for p in packs)
        paths = {"eager": False, "compiled": True}
        # Each population size compiles cold once; the timed grids then compile warm.
        grid_seconds(packs, WARM + args.timed, compiled=True)
        # Interleaved, so that the machine's drift between grids hits both paths alike.
        seconds = {
            (path, budget): grid_seconds(packs, budget, compiled)
            for budget in (WARM, WARM + args.timed)
            for path, compiled in paths.items()
        }
        rates = {
            path: runs * args.timed / (seconds[path, WARM + args.timed] - seconds[path, WARM])
            for path in paths
        }
        speedup = rates["compiled"] / rates["eager"]
        row = {
            "group": name,
            "env": GROUPS[name],
            "runs": runs,
            "packs": len(packs),
            "stored_wall_s": round(wall),
            "stored_env_steps_per_s": round(env_steps / wall),
            "eager_env_steps_per_s": round(rates["eager"]),
            "compiled_env_steps_per_s": round(rates["compiled"]),
            "speedup": round(speedup, 2),
            "compiled_wall_s": round(wall / speedup),
        }
        rows.append(row)
        print(
            f"{GROUPS[name]:26s} {runs} runs in {len(packs)} packs: training "
            f"{rates['eager']:.0f} env steps/s eager, {rates['compiled']:.0f} compiled "
            f"({speedup:.2f}x); stored group {wall:.0f} s -> about {wall / speedup:.0f} s",
            flush=True,
        )
    load = os.getloadavg()[0]
    out = {"cpu": cpu(), "cores": os.cpu_count(), "timed_steps_per_run": args.timed,
           "load_after": round(load, 2), "rows": rows}  # fmt: skip
    path = Path(__file__).with_suffix(".json")
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"CPU {out['cpu']}, load {load:.1f} after; wrote {path}")


if __name__ == "__main__":
    main()
