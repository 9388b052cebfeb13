"""The speed targets, met or missed, from the benchmark files `make bench` just wrote.

Every figure is a ratio against a yardstick measured in the same run on the same
machine (the CPU is named with each):

- the update (bench_update.json): compiled against eager, per agent, 2x at 64-64 with 15
  agents and 1.3x at 256-256 with 3; the compile at most 10 s on a warm cache;
- the grid (bench_grid_results_64.json): 15 runs of 64-64 packed, at least 3x
  `compare --pack none` and 5x Stable-Baselines3 DDPG, on Pendulum-v1 and
  InvertedDoublePendulum-v5;
- one run (bench_results.json from `make bench`, bench_results_halfcheetah.json from a
  HalfCheetah-only run): HalfCheetah-v5 256-256 on 2 threads, `multi` at least 2.0x SB3
  and `ddpg` at least 1.5x, on the compiled update (`fp32+compile`);
- how a pack scales (bench_scale.json): a pack's env steps/s never falls as its runs
  grow (within 5%, the sitting's noise), a 64-64 pack at 40% of the fp32 matmul peak
  measured in the same run, and per-run speed at 48 runs 2x that at 3 (which no pack
  can reach: every env step of every run is one agent update), read also as a run's
  cost at 48 runs half its cost at 3 (twice the pack's speed);
- start-up (bench_startup.json): a small grid's first step within 5 s of the command.

    .venv/bin/python experiments/bench_targets.py
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

HERE = Path(__file__).parent


def read(name: str) -> dict[str, Any] | None:
    path = HERE / name
    return json.loads(path.read_text()) if path.exists() else None


def line(what: str, value: float, target: float, unit: str = "x", lower: bool = False) -> str:
    met = value <= target if lower else value >= target
    sign = "<=" if lower else ">="
    return (
        f"  {what}: {value:.2f}{unit} (target {sign} {target:g}{unit}: "
        f"{'met' if met else 'missed'})"
    )


def main() -> None:
    update = read("bench_update.json")
    if update:
        print(f"the update, {update['cpu']}, 1 thread:")
        for shape in ("64x15", "256x3"):
            u = update[shape]
            print(
                line(
                    f"{u['hidden']}-{u['hidden']}, {u['agents']} agents", u["speedup"], u["target"]
                )
            )
            print(line("  compile, warm cache", u["compile_warm_s"], 10, " s", lower=True))
    grid = read("bench_grid_results_64.json")
    if grid:
        print(f"the grid of 15 runs, {grid['cpu']}:")
        for env, row in grid["envs"].items():
            packed = row.get("packed")
            if not packed:
                continue
            if "vs_compare" in packed:
                print(line(f"{env} packed vs compare --pack none", packed["vs_compare"], 3))
            if "vs_compare_eager" in packed:
                eager = packed["vs_compare_eager"]
                print(line(f"{env} packed vs compare --pack none, eager", eager, 3))
            if "vs_sb3" in packed:
                print(line(f"{env} packed vs SB3", packed["vs_sb3"], 5))
    for name in ("bench_results.json", "bench_results_halfcheetah.json"):
        one = read(name)
        if not one:
            continue
        print(f"one run ({name}), {one.get('cpu', one['machine'])}:")
        targets = {"multi": 2.0, "ddpg": 1.5}
        for r in one["rows"]:
            if r["env"] == "HalfCheetah-v5" and r["threads"] == 2 and r["method"] in targets:
                what = f"HalfCheetah-v5 {r['method']} {r['precision']} vs SB3, 2 threads"
                print(line(what, r["vs_sb3"], targets[r["method"]]))
    scale = read("bench_scale.json")
    if scale:
        print(f"a pack of K runs, {scale['cpu']}, 1 thread, compiled:")
        for env, found in scale["envs"].items():
            rows = {r["runs"]: r for r in found["rows"]}
            rates = [r["env_steps_per_s"] for r in found["rows"]]
            worst = min(later / max(rates[:k]) for k, later in enumerate(rates) if k)
            print(line(f"{env} pack speed, worst against any smaller pack", worst, 0.95))
            best = max(r["fraction_of_peak"] for r in found["rows"])
            print(line(f"{env} fraction of the fp32 peak, best K", 100 * best, 40, "%"))
            if 3 in rows and 48 in rows:
                per_run = rows[48]["per_run"] / rows[3]["per_run"]
                print(line(f"{env} per-run speed at 48 runs vs 3", per_run, 2))
                # A run's cost at a fixed budget is budget / pack speed: half the cost
                # per run at 48 runs is twice the pack's speed.
                cheaper = rows[48]["env_steps_per_s"] / rows[3]["env_steps_per_s"]
                print(line(f"{env} cost per run at 3 runs over at 48", cheaper, 2))
    startup = read("bench_startup.json")
    if startup:
        print(f"start-up, {startup['cpu']}:")
        for path in ("eager", "compiled"):
            first = startup[path]["first_step_s"]
            print(line(f"a small grid's first step, {path}", first, 5, " s", lower=True))


if __name__ == "__main__":
    main()
