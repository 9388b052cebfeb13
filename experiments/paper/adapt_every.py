"""Does adapting sigma more often help `multi` on HalfCheetah-v5? (`make paper-adapt`)

In the study sigma adapts once per episode (the paper's rule) by alpha = 1.01, and in
HalfCheetah's 70 episodes per `multi` agent its distance d never comes down to delta.
This runs `multi` at the study's HalfCheetah settings on tuning seeds 100-104 (never the
study's seeds) twice: with that rule (`adapt_every = 0`) and adapting every 100 env
steps on a replay batch (`adapt_every = 100`), both groups at once, into
`experiments/paper/adapt_every.db` (groups `adapt-every-0` and `adapt-every-100`; a
group that exists is resumed). Then it prints each run's final evaluation and its mean
d over the last 30,000 env steps, each group's mean, and P(every 100 > once per episode)
with its 95% bootstrap interval; and it draws the evaluation return and d over training
(`adapt_every.png`, `adapt_every_distance.png`: a line per `adapt_every`).
"""

from __future__ import annotations

import shlex
import sqlite3
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from run import compare_command, study_settings

from mddpg_cli import stats

HERE = Path(__file__).resolve().parent
DB = HERE / "adapt_every.db"
ENV = "HalfCheetah-v5"
EVERY = (0, 100)
SEEDS = 5
FIRST_SEED = 100


def main() -> int:
    study = tomllib.loads((HERE / "paper.toml").read_text())
    steps = study["env"][ENV]["steps"]
    jobs = []
    figures = tempfile.mkdtemp()  # compare's own figure of each group: not kept
    for every in EVERY:
        settings = {**study_settings(study, ENV), "adapt_every": every}
        group = f"adapt-every-{every}"
        cmd = compare_command(
            ENV, ["multi"], seeds=SEEDS, first_seed=FIRST_SEED, steps=steps, group=group,
            db=DB, out=Path(figures) / f"{group}.png", settings=settings,
        )  # fmt: skip
        cmd += ["--jobs", "2"]
        print(shlex.join(cmd), flush=True)
        jobs.append(subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    if any(job.wait() for job in jobs):
        print("error: a group stopped; run `make paper-adapt` again to resume it.", file=sys.stderr)
        return 1
    with sqlite3.connect(DB) as con:
        rows = con.execute(
            "select r.group_name, r.seed, e.mean_return,"
            " (select avg(distance) from episodes where run_id = r.id and env_steps > ?)"
            " from runs r join evaluations e on e.run_id = r.id"
            " where e.idx = (select max(idx) from evaluations where run_id = r.id)"
            " order by r.group_name, r.seed",
            (steps - 30_000,),
        ).fetchall()
    print(f"\n| group | seed | final eval at {steps:,} | mean d, last 30,000 steps |")
    print("|---|---:|---:|---:|")
    for group, seed, final, d in rows:
        print(f"| {group} | {seed} | {final:,.0f} | {d:.2f} |")
    finals = {every: [r[2] for r in rows if r[0] == f"adapt-every-{every}"] for every in EVERY}
    for every, values in finals.items():
        print(f"\nadapt_every = {every}: mean final eval {sum(values) / len(values):,.0f}", end="")
    often, paper = finals[EVERY[1]], finals[EVERY[0]]
    p = stats.probability_of_improvement(often, paper)
    low, high = stats.probability_of_improvement_ci(often, paper)
    print(f"\nP(adapt_every {EVERY[1]} > {EVERY[0]}) = {p:.2f} [{low:.2f}, {high:.2f}]\n")
    for y, name in (("eval", "adapt_every.png"), ("distance", "adapt_every_distance.png")):
        plot = [sys.executable, "-m", "mddpg_cli.cli", "plot", "--env", ENV, "--db", str(DB)]
        subprocess.run([*plot, "--y", y, "--out", str(HERE / name)], check=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
