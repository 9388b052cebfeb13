"""How a pack's speed changes with its number of runs (run by `make bench-scale`).

One pack in one process, one torch thread, the compiled update: K ddpg runs of 64-64
networks (batch 256, every run updating from its first steps) for K = 3, 6, 12, 24, 48,
96, at Pendulum-v1's and HalfCheetah-v5's shapes. Each pack is built (its compile on a
warm cache is outside the timing), stepped 20 loop steps to warm up, then timed over a
fixed number of loop steps; so a figure is env steps per second of training, with no
start-up in it. Printed per K: the pack's env steps/s and per run, where a loop step's
time goes (the pack's own stopwatch: act, env, buffer, sample, update, log, other) and
the fraction of the fp32 matrix-product peak it reaches, both measured in this run:

- the peak: the best of a few 1024 x 1024 x 1024 `torch.mm` on one thread;
- the work: one agent update's matrix-product FLOPs, counted by torch's FlopCounterMode
  on the eager update (the compiled one computes the same products); a ddpg run does one
  update per env step, so FLOP/s = pack env steps/s x that count.

"With evaluations" adds the paper study's evaluations (10 deterministic episodes every
2,000 env steps on Pendulum-v1, every 7,000 on HalfCheetah-v5), priced by timing one
evaluation of one run of the pack: a run evaluates alone, so its cost per run does not
depend on K.

A bigger pack cannot be faster per run: every env step of every run is one agent
update, whatever the pack, so per-run speed is at best the pack's speed over K. What a
pack can do is keep its own speed (env steps/s of all its runs) from falling as K grows,
and run its updates near the matrix peak. Writes experiments/bench_scale.json with the CPU.

    .venv/bin/python experiments/bench_scale.py [--ks 3,6,12,24,48,96] [--loops 120]
        [--hidden 64] [--envs Pendulum-v1,HalfCheetah-v5] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import torch
from machine import cpu

ENVS = {"Pendulum-v1": 2_000, "HalfCheetah-v5": 7_000}  # env -> the study's eval_every
EVAL_EPISODES = 10
LAPS = ("act", "env", "buffer", "sample", "update", "log", "other")


def matmul_peak() -> float:
    """fp32 GFLOP/s of one thread on a large square product, the best of 5."""
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    best = float("inf")
    for _ in range(5):
        started = time.perf_counter()
        for _ in range(5):
            torch.mm(a, b)
        best = min(best, (time.perf_counter() - started) / 5)
    return 2 * 1024**3 / best / 1e9


def update_flops(obs: int, act: int, hidden: int) -> float:
    """Matrix-product FLOPs of one agent's update (batch 256)."""
    from torch.utils.flop_counter import FlopCounterMode

    from mddpg_cli.buffer import Batch
    from mddpg_cli.population import Hyper, Population

    agents, batch = 2, 256
    pop = Population(
        obs, act, agents, hidden=hidden, critic_layer_norm=False, final_init=3e-3,
        hyper=Hyper(0.99, 0.005, 1e-3, 1e-3), generator=torch.Generator().manual_seed(0),
        device=torch.device("cpu"),
    )  # fmt: skip
    b = Batch(*(torch.randn(agents, batch, n) for n in (obs, act, 1, obs, 1)))
    with FlopCounterMode(display=False) as counter:
        pop.update(b)
    return counter.get_total_flops() / agents


def configs(env: str, runs: int, hidden: int) -> list[Any]:
    from mddpg_cli.config import build_config

    return [
        build_config(dict(
            algo="ddpg", env=env, seed=seed, hidden=hidden, steps=10**9, buffer_size=20_000,
            learning_starts=1, eval_every=0, eval_episodes=EVAL_EPISODES, compile="on",
            threads=1, checkpoint_every=0,
        ))
        for seed in range(runs)
    ]  # fmt: skip


def measure(env: str, runs: int, hidden: int, loops: int, evaluate: bool) -> dict[str, Any]:
    """One pack of `runs` ddpg runs: env steps/s over `loops` loop steps, the laps, and
    with `evaluate` the seconds of one evaluation of one of its runs."""
    from mddpg_cli.records import NullSink
    from mddpg_cli.trainer import Pack

    pack = Pack(configs(env, runs, hidden))
    try:
        pack.begin([NullSink() for _ in pack.runs])
        for _ in range(20):
            pack.step()
        before = dict(pack.clock.totals)
        steps_before = sum(r.env_steps for r in pack.runs)
        started = time.perf_counter()
        for _ in range(loops):
            pack.step()
        seconds = time.perf_counter() - started
        steps = sum(r.env_steps for r in pack.runs) - steps_before
        laps = {n: pack.clock.totals.get(n, 0.0) - before.get(n, 0.0) for n in LAPS}
        evaluation = None
        if evaluate:
            started = time.perf_counter()
            pack.runs[0].evaluate()
            evaluation = time.perf_counter() - started
    finally:
        pack.close()
    total = sum(laps.values())
    return {
        "runs": runs,
        "env_steps_per_s": steps / seconds,
        "per_run": steps / seconds / runs,
        "loop_ms": seconds / loops * 1e3,
        "laps": {n: laps[n] / total for n in LAPS},
        "evaluation_s": evaluation,
    }


def main(args: argparse.Namespace) -> None:
    peak = matmul_peak()
    print(f"{cpu()}; fp32 matmul peak {peak:.1f} GFLOP/s on 1 thread", flush=True)
    out: dict[str, Any] = {"cpu": cpu(), "peak_gflops": peak, "hidden": args.hidden, "envs": {}}
    for env in args.envs:
        eval_every = ENVS[env]
        from mddpg_cli.envs import make_env

        _, info = make_env(env)
        flops = update_flops(info.obs_dim, info.act_dim, args.hidden)
        rows = [measure(env, k, args.hidden, args.loops, k == args.ks[0]) for k in args.ks]
        evaluation = next(r["evaluation_s"] for r in rows if r["evaluation_s"] is not None)
        print(
            f"\n{env} ({args.hidden}-{args.hidden}, {flops / 1e6:.1f} MFLOP of products per "
            f"agent update; one evaluation of {EVAL_EPISODES} episodes {evaluation:.2f} s)"
        )
        print(
            f"{'runs':>5} {'pack/s':>8} {'per run':>8} {'w/ evals':>9} {'% peak':>7}  "
            + " ".join(f"{n:>6}" for n in LAPS)
        )
        for r in rows:
            r["fraction_of_peak"] = r["env_steps_per_s"] * flops / 1e9 / peak
            # Per env step of a run: its training time, plus its evaluations' share.
            per_step = 1 / r["env_steps_per_s"] + evaluation / eval_every
            r["with_evaluations_per_s"] = 1 / per_step
            print(
                f"{r['runs']:>5} {r['env_steps_per_s']:>8.0f} {r['per_run']:>8.1f} "
                f"{r['with_evaluations_per_s']:>9.0f} {100 * r['fraction_of_peak']:>6.1f}%  "
                + " ".join(f"{100 * r['laps'][n]:>5.1f}%" for n in LAPS),
                flush=True,
            )
        out["envs"][env] = {
            "update_mflop": flops / 1e6,
            "eval_every": eval_every,
            "evaluation_s": evaluation,
            "rows": rows,
        }
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"\nwrote {args.out}")


def ints(text: str) -> list[int]:
    return [int(k) for k in text.split(",")]


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--ks", type=ints, default=[3, 6, 12, 24, 48, 96], help="runs per pack")
    parser.add_argument("--loops", type=int, default=120, help="timed loop steps per pack")
    parser.add_argument("--hidden", type=int, default=64, help="units per hidden layer")
    parser.add_argument("--envs", type=lambda s: s.split(","), default=list(ENVS))
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "bench_scale.json")
    torch.set_num_threads(1)
    main(parser.parse_args())
