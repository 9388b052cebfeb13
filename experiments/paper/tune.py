"""Tune the study's settings on tuning seeds only (`make tune`; see tune.toml).

For each env: every method x each candidate of its own exploration setting (x each
candidate of the env's shared settings) trains `seeds` seeds from `first_seed` on, through
`mddpg compare` (one group per trial, in `experiments/paper/tuning.db`). A trial's score
is the mean over its seeds of the mean evaluation return over the last quarter of the
run (less noisy than the final evaluation alone). The shared value is the one with the
best mean over methods of each method's best trial at it; then each method takes its
best own candidate at that value. Prints the table, and writes the choice to
`experiments/paper/tuned.toml`, which `run.py` applies to the study.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import sqlite3
import subprocess
import tempfile
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from run import HERE, compare_command, short  # experiments/paper/run.py

DB = HERE / "tuning.db"


def trials(tune: dict[str, Any], env_id: str) -> list[tuple[str, dict[str, Any], str]]:
    """(algo, settings, group) of every trial of one env."""
    shared = tune.get("shared", {}).get(env_id, {})
    shared_combos = [dict(zip(shared, v, strict=True)) for v in itertools.product(*shared.values())]
    out = []
    for algo, own in tune["explore"].items():
        own_combos = [dict(zip(own, v, strict=True)) for v in itertools.product(*own.values())]
        for s, o in itertools.product(shared_combos or [{}], own_combos):
            settings = {**s, **o}
            tag = "-".join(f"{k}{v}" for k, v in settings.items())
            out.append((algo, settings, f"tune-{short(env_id)}-{algo}-{tag}"))
    return out


def score(group: str) -> float:
    """Mean over the group's runs of their mean eval return over the last quarter."""
    with sqlite3.connect(DB) as con:
        runs = [r for (r,) in con.execute("select id from runs where group_name = ?", (group,))]
        values = []
        for run_id in runs:
            evals = [
                m
                for (m,) in con.execute(
                    "select mean_return from evaluations where run_id = ? order by idx", (run_id,)
                )
            ]
            tail = evals[-max(1, len(evals) // 4) :]
            values.append(sum(tail) / len(tail))
    return sum(values) / len(values)


def run_trial(
    tune: dict[str, Any],
    env_id: str,
    steps: int,
    base: dict[str, Any],
    trial: tuple[str, dict[str, Any], str],
) -> tuple[str, dict[str, Any], float]:
    """Train (or resume) one trial's group; its algo, settings and score."""
    algo, settings, group = trial
    cmd = compare_command(
        env_id,
        [algo],
        seeds=tune["seeds"],
        first_seed=tune["first_seed"],
        steps=steps,
        group=group,
        db=DB,
        out=Path(tempfile.gettempdir()) / f"{group}.png",  # each trial its own figure
        settings={**base, **settings},
    )
    # One pack per trial (its seeds batched together), `--parallel` trials at once.
    cmd += ["--jobs", "1"]
    print(" ".join(cmd), flush=True)
    done = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"trial {group} failed:\n{done.stderr[-2000:]}")
    return algo, settings, score(group)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--tune", default=str(HERE / "tune.toml"))
    parser.add_argument("--study", default=str(HERE / "paper.toml"))
    parser.add_argument("--envs", help="comma-separated env ids (default: every env of the study)")
    parser.add_argument("--parallel", type=int, default=2, help="trials at once (one core each)")
    args = parser.parse_args()
    if args.parallel < 1:
        parser.error("--parallel must be at least 1")
    tune = tomllib.loads(Path(args.tune).read_text())
    study = tomllib.loads(Path(args.study).read_text())
    envs = args.envs.split(",") if args.envs else list(study["env"])
    tuned_path = HERE / "tuned.toml"
    tuned: dict[str, Any] = tomllib.loads(tuned_path.read_text()) if tuned_path.exists() else {}
    for env_id in envs:
        table = study["env"][env_id]
        base = {**study.get("settings", {}), **{k: v for k, v in table.items() if k != "steps"}}
        steps = tune["steps"][env_id]
        base["eval_every"] = max(1, steps // 30)

        with ThreadPoolExecutor(max_workers=args.parallel) as pool:
            trial = functools.partial(run_trial, tune, env_id, steps, base)
            results = list(pool.map(trial, trials(tune, env_id)))
        shared_keys = list(tune.get("shared", {}).get(env_id, {}))

        def shared_of(settings: dict[str, Any], keys: list[str] = shared_keys) -> tuple[Any, ...]:
            return tuple(settings[k] for k in keys)

        best_shared = max(
            {shared_of(s) for _, s, _ in results},
            key=lambda v: sum(
                max(x for a, s, x in results if a == algo and shared_of(s) == v)
                for algo in tune["explore"]
            ),
        )
        chosen: dict[str, Any] = {"shared": dict(zip(shared_keys, best_shared, strict=True))}
        print(f"\n{env_id} ({tune['seeds']} seeds from {tune['first_seed']}, {steps} steps):")
        for algo in tune["explore"]:
            mine = [(s, x) for a, s, x in results if a == algo and shared_of(s) == best_shared]
            for s, x in [(s, x) for a, s, x in results if a == algo]:
                print(f"  {algo:10s} {s}: {x:.1f}")
            best = max(mine, key=lambda sx: sx[1])[0]
            chosen[algo] = {k: v for k, v in best.items() if k not in shared_keys}
        print(f"  chosen: {chosen}")
        tuned[env_id] = chosen
    lines = ["# Written by experiments/paper/tune.py: the tuned settings the study uses.", ""]
    for env_id, chosen in tuned.items():
        for part, values in chosen.items():
            if values:
                lines.append(f'["{env_id}"."{part}"]')
                lines += [f"{k} = {json.dumps(v)}" for k, v in values.items()]
                lines.append("")
    tuned_path.write_text("\n".join(lines))
    print(f"written to {tuned_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
