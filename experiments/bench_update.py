"""The update alone, eager against compiled (run by `make bench-update` and `make bench`).

One `Population.update` (actor with LayerNorm, critic without, batch 256, fp32, one
torch thread) at the issue's two shapes, eager and compiled in the same process,
interleaved over several rounds (the best round of each counts, so a noisy neighbour
costs both alike), and beside them the compiled update in the opt-in precisions
(bf16-actor, bf16-critic, bf16), each against the same eager fp32 update:

- 64-64 with 15 agents at Pendulum's shapes (obs 3, act 1): target 2x per agent;
- 256-256 with 3 agents at HalfCheetah's shapes (obs 17, act 6): target 1.3x.

Also the compile time of each shape: cold (an empty inductor cache, in a child process)
and warm (a second child process on the cache the first one filled). Writes
experiments/bench_update.json with the CPU.

    .venv/bin/python experiments/bench_update.py
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from machine import cpu

SHAPES = {
    "64x15": (64, 15, 3, 1, 2.0),
    "256x3": (256, 3, 17, 6, 1.3),
}  # hidden, E, obs, act, target
BATCH = 256


# Each path against the eager fp32 update; the targets are the compiled fp32 update's.
PATHS = {  # name -> (compiled, precision)
    "eager": (False, "fp32"),
    "compiled": (True, "fp32"),
    "compiled bf16-actor": (True, "bf16-actor"),
    "compiled bf16-critic": (True, "bf16-critic"),
    "compiled bf16": (True, "bf16"),
}


def population(
    hidden: int, agents: int, obs: int, act: int, compiled: bool, precision: str = "fp32"
):
    from mddpg_cli.population import PRECISIONS, Hyper, Population

    return Population(
        obs, act, agents, hidden=hidden, critic_layer_norm=False, final_init=3e-3,
        hyper=Hyper(0.99, 0.005, 1e-3, 1e-3), generator=torch.Generator().manual_seed(0),
        device=torch.device("cpu"), compiled=compiled, precision=PRECISIONS[precision],
    )  # fmt: skip


def batch(agents: int, obs: int, act: int):
    from mddpg_cli.buffer import Batch

    g = torch.Generator().manual_seed(1)
    return Batch(
        torch.randn(agents, BATCH, obs, generator=g),
        torch.rand(agents, BATCH, act, generator=g) * 2 - 1,
        torch.randn(agents, BATCH, 1, generator=g),
        torch.randn(agents, BATCH, obs, generator=g),
        torch.zeros(agents, BATCH, 1),
    )


def first_call(name: str) -> None:
    """Child process: the first compiled update of shape `name`; prints its seconds."""
    hidden, agents, obs, act, _ = SHAPES[name]
    pop, b = population(hidden, agents, obs, act, True), batch(agents, obs, act)
    started = time.perf_counter()
    pop.update(b)
    print(f"{time.perf_counter() - started:.2f}")


def compile_seconds(name: str, cache: str) -> float:
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": cache}
    out = subprocess.run(
        [sys.executable, __file__, "--first-call", name],
        env=env, capture_output=True, text=True, check=True,
    )  # fmt: skip
    return float(out.stdout.strip().splitlines()[-1])


def per_update(pop, b, updates: int) -> float:
    started = time.perf_counter()
    for _ in range(updates):
        pop.update(b)
    return (time.perf_counter() - started) / updates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--updates", type=int, default=30)
    parser.add_argument("--first-call", help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.first_call:
        first_call(args.first_call)
        return
    results = {}
    for name, (hidden, agents, obs, act, target) in SHAPES.items():
        with tempfile.TemporaryDirectory() as cache:
            cold = compile_seconds(name, cache)
            warm = compile_seconds(name, cache)
        b = batch(agents, obs, act)
        pops = {path: population(hidden, agents, obs, act, *how) for path, how in PATHS.items()}
        for pop in pops.values():
            per_update(pop, b, 3)  # warm up (and compile)
        times: dict[str, list[float]] = {path: [] for path in pops}
        for _ in range(args.rounds):
            for path, pop in pops.items():
                times[path].append(per_update(pop, b, args.updates))
        best = {k: min(v) for k, v in times.items()}
        ratio = best["eager"] / best["compiled"]
        results[name] = {
            "hidden": hidden,
            "agents": agents,
            "eager_ms": round(best["eager"] * 1e3, 3),
            "compiled_ms": round(best["compiled"] * 1e3, 3),
            "eager_ms_per_agent": round(best["eager"] * 1e3 / agents, 3),
            "compiled_ms_per_agent": round(best["compiled"] * 1e3 / agents, 3),
            "speedup": round(ratio, 2),
            "target": target,
            "compile_cold_s": round(cold, 1),
            "compile_warm_s": round(warm, 1),
            "paths_ms": {k: round(v * 1e3, 3) for k, v in best.items()},
            "paths_speedup": {k: round(best["eager"] / v, 2) for k, v in best.items()},
        }
        print(
            f"{hidden}-{hidden}, {agents} agents: eager {best['eager'] * 1e3:.2f} ms, compiled "
            f"{best['compiled'] * 1e3:.2f} ms per update: {ratio:.2f}x (target {target}x, "
            f"{'met' if ratio >= target else 'missed'}); compile {cold:.1f} s cold, "
            f"{warm:.1f} s warm; opt-in precisions compiled: "
            + ", ".join(
                f"{k.removeprefix('compiled ')} {best['eager'] / v:.2f}x"
                for k, v in best.items()
                if k.startswith("compiled ")
            ),
            flush=True,
        )
    load = os.getloadavg()[0]
    out = {"cpu": cpu(), "threads": 1, "batch": BATCH, "load_after": round(load, 2), **results}
    path = Path(__file__).with_suffix(".json")
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"CPU {out['cpu']}, load {load:.1f}; wrote {path}")


if __name__ == "__main__":
    main()
