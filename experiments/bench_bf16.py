"""bf16 products computed in fp32 against torch's own bf16 kernels (`make bench-bf16`).

On a CPU without oneDNN's bf16 kernels (AVX2 only), a `--precision bf16` product is
computed as the fp32 product of the same bf16 operands, rounded to bf16
(`networks.emulated`). This times one eager `Population.update` (as
`bench_update.py`: batch 256, one torch thread, at its two shapes) in fp32, in bf16
through that path, and in bf16 through torch's own bf16 kernels, each against the eager
fp32 update, interleaved over several rounds in one process (the best round counts);
then the compiled update in fp32 and in bf16 on this CPU's own path. On a CPU with the
kernels the two eager bf16 paths are the same comparison seen from the other side.
Writes experiments/bench_bf16.json with the CPU.

    .venv/bin/python experiments/bench_bf16.py
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import torch
from bench_update import SHAPES, batch, per_update, population
from machine import cpu

from mddpg_cli import networks
from mddpg_cli.buffer import Batch
from mddpg_cli.population import Population

# name -> (compiled, precision, bf16 products in fp32)
PATHS = {
    "eager fp32": (False, "fp32", None),
    "eager bf16 in fp32": (False, "bf16", True),
    "eager bf16 torch kernels": (False, "bf16", False),
    "compiled fp32": (True, "fp32", None),
    "compiled bf16": (True, "bf16", None),
}


def timed(pop: Population, b: Batch, updates: int, in_fp32: bool | None) -> float:
    """Seconds per update of `pop`, its bf16 products in fp32 (True), on torch's kernels
    (False) or on this CPU's own path (None)."""
    native = networks.CPU_BF16_KERNELS
    if in_fp32 is not None:
        networks.CPU_BF16_KERNELS = not in_fp32
    try:
        return per_update(pop, b, updates)
    finally:
        networks.CPU_BF16_KERNELS = native


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--updates", type=int, default=10)
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = {}
    for name, (hidden, agents, obs, act, _) in SHAPES.items():
        b = batch(agents, obs, act)
        pops = {
            path: population(hidden, agents, obs, act, compiled, precision)
            for path, (compiled, precision, _) in PATHS.items()
        }
        for path, pop in pops.items():
            timed(pop, b, 2, PATHS[path][2])  # warm up (and compile)
        times: dict[str, list[float]] = {path: [] for path in pops}
        for _ in range(args.rounds):
            for path, pop in pops.items():
                times[path].append(timed(pop, b, args.updates, PATHS[path][2]))
        best = {k: min(v) for k, v in times.items()}
        base = best["eager fp32"]
        gain = best["eager bf16 torch kernels"] / best["eager bf16 in fp32"]
        results[name] = {
            "hidden": hidden,
            "agents": agents,
            "paths_ms": {k: round(v * 1e3, 3) for k, v in best.items()},
            "paths_speedup": {k: round(base / v, 3) for k, v in best.items()},
            "in_fp32_over_torch_kernels": round(gain, 2),
        }
        print(
            f"{hidden}-{hidden}, {agents} agents, against eager fp32 ({base * 1e3:.2f} ms): "
            + ", ".join(f"{k} {base / v:.2f}x" for k, v in best.items() if k != "eager fp32")
            + f"; bf16 in fp32 is {gain:.1f}x torch's bf16 kernels",
            flush=True,
        )
    load = os.getloadavg()[0]
    out = {
        "cpu": cpu(),
        "cpu_bf16_kernels": networks.CPU_BF16_KERNELS,
        "threads": 1,
        "load_after": round(load, 2),
        **results,
    }
    path = Path(__file__).with_suffix(".json")
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"CPU {out['cpu']}, load {load:.1f}; wrote {path}")


if __name__ == "__main__":
    main()
