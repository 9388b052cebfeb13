"""Throughput benchmark (issue 4, run by `make bench`): mddpg against Stable-Baselines3 DDPG
and against the machine's own matmul rate, all measured in this one run.

Identical settings everywhere: actor and critic 256-256, batch 256, one gradient update
per collected transition per agent, learning starts after 1,000 steps, CPU. mddpg runs
in float32 (eager, and as `fp32+compile` with the compiled update, `--compile on`) and,
reported separately, with `--precision bf16`; SB3 runs in float32.
Every measurement runs in a fresh process and times a window of env steps after a
warm-up; the configurations are interleaved over the repeats so machine noise hits them
alike. `sb3` is SB3 as users run it, the yardstick of the ratios; `sb3-mallopt` is SB3
with the malloc settings mddpg makes for itself (`mddpg_cli/memory.py`), to show what
that part of mddpg's speed would give SB3. mddpg runs through
`runner.execute`, the code path of `mddpg train`, database logging included.

Prints one table (env steps/s, median and spread, ratio to SB3, fraction of the matmul
peak in the row's precision) and writes it as JSON (`--out`).
"""

from __future__ import annotations

import argparse
import itertools
import json
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from machine import cpu

HIDDEN, BATCH, LEARNING_STARTS = 256, 256, 1000
ENVS = {"Pendulum-v1": (3, 1), "HalfCheetah-v5": (17, 6)}  # obs, act dims


# --------------------------------------------------------------------- the limit
def linear_flops(sizes: list[int], batch: int) -> int:
    """Forward FLOPs of an MLP: 2 * in * out * batch per linear layer."""
    return sum(2 * a * b * batch for a, b in itertools.pairwise(sizes))


def update_flops(obs: int, act: int, hidden: int = HIDDEN, batch: int = BATCH) -> int:
    """FLOPs of one standard DDPG agent update, counted from the layer shapes.

    Target actor and target critic forwards, critic forward + backward, actor forward +
    backward, critic forward + backward for the actor loss; backward = 2 x forward.
    """
    actor = linear_flops([obs, hidden, hidden, act], batch)
    critic = linear_flops([obs + act, hidden, hidden, 1], batch)
    return (actor + critic) + 3 * critic + 3 * actor + 3 * critic


def matmul_peak(threads: int, precision: str, seconds: float = 1.5) -> float:
    """Best GFLOP/s of matmuls at this benchmark's sizes, in fp32 or bf16 (bf16 as the
    update computes it: in fp32 on a CPU without bf16 kernels)."""
    from mddpg_cli.networks import linear_input_grad

    torch.set_num_threads(threads)
    dtype = {"fp32": torch.float32, "bf16": torch.bfloat16}[precision]
    best = 0.0
    for shape in ((1, 256, 256, 256), (3, 256, 256, 256), (6, 256, 256, 256)):
        e, m, k, n = shape
        a, b = torch.randn(e, m, k, dtype=dtype), torch.randn(e, n, k, dtype=dtype)
        linear_input_grad(a, b)  # a @ b^T
        count, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds / 3:
            linear_input_grad(a, b)
            count += 1
        best = max(best, 2 * e * m * k * n * count / (time.perf_counter() - start) / 1e9)
    return best


# --------------------------------------------------------------------- mddpg
def measure_mddpg(
    algo: str, env: str, threads: int, precision: str, warmup: int, timed: int
) -> dict[str, Any]:
    """Env steps/s of `mddpg train`'s code path over the timed window."""
    from mddpg_cli.config import build_config
    from mddpg_cli.runner import execute

    settings: dict[str, Any] = {
        "algo": algo,
        "env": env,
        "threads": threads,
        "precision": precision.removesuffix("+compile"),
        "compile": "on" if precision.endswith("+compile") else "off",
        "hidden": HIDDEN,
        "batch_size": BATCH,
        "learning_starts": LEARNING_STARTS,
        "steps": LEARNING_STARTS + warmup + timed,
        "eval_every": 0,
        "eval_episodes": 1,
        "device": "cpu",
    }
    config = build_config(settings)
    marks: list[tuple[float, int, dict[str, float]]] = []
    holder: dict[str, Any] = {}

    def on_start(_run_id: int, run: Any) -> None:
        holder["run"] = run

    def progress(p: Any) -> None:
        clock = holder["run"].pack.clock.totals
        marks.append((time.perf_counter(), p.env_steps, dict(clock)))

    with tempfile.TemporaryDirectory() as folder:
        execute(config, str(Path(folder) / "bench.db"), progress=progress, on_start=on_start)
    start = next(m for m in marks if m[1] >= LEARNING_STARTS + warmup)
    end = marks[-1]
    seconds = end[0] - start[0]
    shares = {
        k: (end[2].get(k, 0.0) - start[2].get(k, 0.0)) / seconds
        for k in set(end[2]) | set(start[2])
    }
    return {"steps_per_s": (end[1] - start[1]) / seconds, "shares": shares}


# --------------------------------------------------------------------- SB3
def measure_sb3(env_id: str, threads: int, warmup: int, timed: int) -> dict[str, Any]:
    import gymnasium as gym
    from stable_baselines3.common.callbacks import BaseCallback

    import mddpg_cli.envs  # noqa: F401  (quiets MuJoCo's deprecation notice)

    torch.set_num_threads(threads)
    env = gym.make(env_id)
    total = LEARNING_STARTS + warmup + timed

    class Clock(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.marks: list[tuple[float, int]] = []

        def _on_step(self) -> bool:
            if self.num_timesteps == LEARNING_STARTS + warmup or self.num_timesteps == total:
                self.marks.append((time.perf_counter(), self.num_timesteps))
            return True

    model = sb3_ddpg(env, HIDDEN, total, seed=0)
    clock = Clock()
    model.learn(total_timesteps=total, callback=clock)
    (t0, s0), (t1, s1) = clock.marks[0], clock.marks[-1]
    env.close()
    return {"steps_per_s": (s1 - s0) / (t1 - t0)}


def sb3_ddpg(env: Any, hidden: int, buffer_size: int, seed: int) -> Any:
    """SB3 DDPG at this benchmark's settings (OU noise 0.2, one update per env step)."""
    from stable_baselines3 import DDPG
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise

    act = env.action_space.shape[0]
    return DDPG(
        "MlpPolicy",
        env,
        learning_rate=1e-3,
        buffer_size=buffer_size,
        learning_starts=LEARNING_STARTS,
        batch_size=BATCH,
        tau=0.005,
        gamma=0.99,
        train_freq=1,
        gradient_steps=1,
        action_noise=OrnsteinUhlenbeckActionNoise(np.zeros(act), 0.2 * np.ones(act)),
        policy_kwargs={"net_arch": [hidden, hidden]},
        device="cpu",
        seed=seed,
        verbose=0,
    )


# --------------------------------------------------------------------- one measurement
def measure(env: str, threads: int, name: str, precision: str, warmup: int, timed: int) -> Any:
    if name == "sb3-mallopt":
        from mddpg_cli.memory import keep_freed_memory

        keep_freed_memory()
    if name.startswith("sb3"):
        return measure_sb3(env, threads, warmup, timed)
    return measure_mddpg(name, env, threads, precision, warmup, timed)


def measure_in_child(job: list[Any]) -> dict[str, Any]:
    """`measure` in a fresh process: nothing (threads, allocator state) carries over."""
    out = subprocess.run(
        [sys.executable, __file__, "--one", json.dumps(job)],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    result: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    return result


# --------------------------------------------------------------------- memory
FULL_PACK_PROBE = """
import resource
from mddpg_cli.records import NullSink
{build}
b = pack.buffers
for t in (b.obs, b.act, b.rew, b.next_obs, b.terminated):
    t.fill_(0.5)  # touch every page: every ring full
class Stop(Exception):
    pass
def stop(_k, p):
    if p.env_steps >= {steps}:
        raise Stop
try:
    pack.run([NullSink() for _ in pack.configs], progress=stop)
except Stop:
    pass
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)
"""


def full_pack_probe(build: str, steps: int) -> list[int]:
    """In a fresh process: run `build` (code that makes `pack`, and may print numbers of
    its own first), fill every ring of the pack's buffers, train it for `steps` env steps
    storing nothing, and print its peak resident bytes. Returns the numbers printed."""
    out = subprocess.run(
        [sys.executable, "-c", FULL_PACK_PROBE.format(build=build, steps=steps)],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    return [int(word) for word in out]


ONE_FULL_BUFFER = """
import torch
from mddpg_cli.buffer import ReplayBuffers
from mddpg_cli.config import build_config
from mddpg_cli.trainer import Pack
buffer = ReplayBuffers([1_000_000], 17, 6, torch.device("cpu"))
print(sum(t.numel() * t.element_size() for t in (buffer.obs, buffer.act, buffer.rew,
          buffer.next_obs, buffer.terminated)))
del buffer
config = build_config({"algo": "multi", "env": "HalfCheetah-v5", "steps": 1_000_000,
                  "buffer_size": 1_000_000, "threads": 1, "eval_every": 0})
pack = Pack([config])  # its buffer full, as after 1M steps
"""


def measure_memory() -> dict[str, float]:
    out = full_pack_probe(ONE_FULL_BUFFER, 3000)
    return {"buffer_mb": out[-2] / 1e6, "peak_rss_mb": out[-1] / 1e6}


# --------------------------------------------------------------------- main
def spread(values: list[float]) -> str:
    return f"{min(values):.0f}-{max(values):.0f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--envs", default=",".join(ENVS))
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--timed", type=int, default=1500)
    parser.add_argument("--repeats", type=int, default=3)
    # sb3: SB3 as users run it; sb3-mallopt: with mddpg's malloc settings. SB3 comes right
    # after the two methods with targets, so their paired ratios are close in time.
    parser.add_argument("--methods", default="ddpg,multi,sb3,ddpg-param,sb3-mallopt")
    parser.add_argument("--one", help=argparse.SUPPRESS)  # a child: one measurement
    parser.add_argument("--precisions", default="fp32,fp32+compile,bf16")
    parser.add_argument("--skip-memory", action="store_true")
    parser.add_argument("--out", default="bench_throughput.json")
    args = parser.parse_args()
    if args.one:
        print(json.dumps(measure(*json.loads(args.one))))
        return 0
    envs = args.envs.split(",")
    threads = [int(t) for t in args.threads.split(",")]
    precisions = args.precisions.split(",")

    configs = [
        (env, t, name, p)
        for env in envs
        for t in threads
        for name in args.methods.split(",")
        for p in (precisions if not name.startswith("sb3") else ["fp32"])
    ]
    results: dict[tuple[str, int, str, str], list[dict[str, Any]]] = {c: [] for c in configs}
    # The matmul peak of each precision (a `+compile` path has its precision's peak).
    bases = sorted({p.removesuffix("+compile") for p in precisions} | {"fp32"})
    peaks: dict[tuple[int, str], list[float]] = {(t, p): [] for t in threads for p in bases}
    started = time.perf_counter()
    for repeat in range(args.repeats):
        for t, p in peaks:
            peaks[(t, p)].append(matmul_peak(t, p))
        for env, t, name, p in configs:
            r = measure_in_child([env, t, name, p, args.warmup, args.timed])
            results[(env, t, name, p)].append(r)
            print(
                f"  repeat {repeat}: {env:15s} {t} thread(s) {name:10s} {p}: "
                f"{r['steps_per_s']:.0f} env steps/s",
                file=sys.stderr,
                flush=True,
            )
    memory = {} if args.skip_memory else measure_memory()

    rows = []
    for env, t, name, p in configs:
        rates = [r["steps_per_s"] for r in results[(env, t, name, p)]]
        # Each repeat's rate over SB3's in the same repeat, measured minutes apart at most.
        yardstick = [r["steps_per_s"] for r in results.get((env, t, "sb3", "fp32"), [])]
        ratios = [a / b for a, b in zip(rates, yardstick, strict=True)] if yardstick else [0.0]
        peak = statistics.median(peaks[(t, p.removesuffix("+compile"))])
        obs, act = ENVS[env]
        achieved = statistics.median(rates) * update_flops(obs, act) / 1e9
        row = {
            "env": env,
            "threads": t,
            "method": name,
            "precision": p,
            "steps_per_s": statistics.median(rates),
            "min": min(rates),
            "max": max(rates),
            "rates": rates,
            "vs_sb3": statistics.median(ratios),
            "vs_sb3_min": min(ratios),
            "vs_sb3_max": max(ratios),
            "gflops": achieved,
            "peak_gflops": peak,
            "fraction_of_peak": achieved / peak,
        }
        if name == "multi":
            shares = [r["shares"] for r in results[(env, t, name, p)]]
            row["time_shares"] = {
                k: statistics.median(s.get(k, 0.0) for s in shares) for k in shares[0]
            }
        rows.append(row)

    print(
        f"\nmachine: {cpu()}, "
        f"{torch.get_num_threads()} torch threads max, torch {torch.__version__}; "
        f"{args.repeats} repeats of {args.timed} timed env steps; "
        f"{time.perf_counter() - started:.0f} s in all"
    )
    print(
        f"one agent update = {update_flops(17, 6) / 1e9:.3f} GFLOP (HalfCheetah), "
        f"{update_flops(3, 1) / 1e9:.3f} GFLOP (Pendulum)\n"
    )
    print(
        "| env | threads | method | precision | env steps/s (median, min-max) | "
        "vs SB3 (median of paired ratios, min-max) | "
        "GFLOP/s | matmul peak | fraction of peak |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        rates = [
            x["steps_per_s"] for x in results[(r["env"], r["threads"], r["method"], r["precision"])]
        ]
        print(
            f"| {r['env']} | {r['threads']} | {r['method']} | {r['precision']} | "
            f"{r['steps_per_s']:.0f} ({spread(rates)}) | {r['vs_sb3']:.2f}x "
            f"({r['vs_sb3_min']:.2f}-{r['vs_sb3_max']:.2f}) | "
            f"{r['gflops']:.0f} | {r['peak_gflops']:.0f} | {r['fraction_of_peak']:.0%} |"
        )
    print("\nwhere multi's time goes (share of the timed window):")
    for r in rows:
        if "time_shares" in r:
            parts = ", ".join(
                f"{k} {v:.0%}" for k, v in sorted(r["time_shares"].items(), key=lambda kv: -kv[1])
            )
            print(f"  {r['env']} {r['threads']} thread(s) {r['precision']}: {parts}")
    if memory:
        print(
            f"\nmemory: a 1,000,000-transition HalfCheetah buffer takes "
            f"{memory['buffer_mb']:.0f} MB; a multi run with it full peaks at "
            f"{memory['peak_rss_mb']:.0f} MB resident"
        )
    Path(args.out).write_text(
        json.dumps(
            {
                "rows": rows,
                "memory": memory,
                "cpu": cpu(),
                "machine": platform.platform(),
                "torch": torch.__version__,
            },
            indent=2,
        )
    )
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
