"""The study's report (`make paper-report`, and the end of `make paper`).

Reads every env's group that `make paper` ran (`experiments/paper/<env>.db`) and
writes beside them:

- report.md and report.json: per env x method, at the end of each of two views of the
  same runs, the final eval mean with its 95% bootstrap CI, IQM, AUC, env steps to the
  env's threshold and P(multi > method) with its CI; and the aggregate over envs
  (normalized IQM and P(multi > method), stratified bootstrap CIs). The views:
  - equal env steps: every method at the same total env steps, up to the budget;
  - equal agent steps (the paper's x-axis): multi's steps per agent against the
    baselines' env steps (one agent), up to where multi's runs end (a third of the
    budget, a little more where episodes end early and agents wait).
- figure4_env_steps.png and figure4_agent_steps.png: the paper's Figure 4 at each
  clock, mean and 95% band over seeds, with the paper's own points.
- sigma.png: sigma and the distance d against delta over training, for the two
  parameter-noise methods.
- half_cheetah_frames.png: frames of the seed-0 HalfCheetah policies of each method.
  report.md also says, for every HalfCheetah run, how much of its final policy's episode
  it spends on its back (the paper says the OU agent flips while the others run).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tomllib
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from mddpg_cli import plots, replay
from mddpg_cli.report import (
    CHALLENGER,
    CLOCKS,
    Aggregate,
    Report,
    aggregate,
    aggregate_records,
    group_report,
)
from mddpg_cli.store import Policy, RunFilter, Store

sys.path.insert(0, str(Path(__file__).resolve().parent))
from run import short

HERE = Path(__file__).resolve().parent
# The paper's Figure 4: Multi-DDPG with parameter noise (one run, best of its 3 agents)
# at the end of each panel, read off the figure; x counts one agent's steps.
PAPER_POINTS = {
    "Pendulum-v1": (22_000, -150.0),
    "InvertedPendulum-v5": (26_000, 505.0),
    "InvertedDoublePendulum-v5": (80_000, 8800.0),
    "HalfCheetah-v5": (70_000, 1470.0),
}
PAPER_AGENTS = 3
VIEWS = {
    "env_steps": "equal total env steps: every method at the same env steps, up to the budget",
    "agent_steps": (
        "equal agent steps (the paper's x-axis): multi's steps per agent against the "
        "baselines' env steps"
    ),
}
METHODS = ("ddpg", "ddpg-param", "multi")
FRAME_ENV = "HalfCheetah-v5"
FRAMES = 6


def groups(study: dict[str, Any]) -> dict[str, tuple[Store, str]]:
    """Each env of the study whose database exists: its store and group."""
    found = {}
    for env_id in study["env"]:
        db = HERE / f"{short(env_id)}.db"
        if db.exists():
            found[env_id] = (Store(str(db), create=False), f"paper-{short(env_id)}")
    return found


def verdict(p: float | None, low: float | None, high: float | None) -> str:
    """What P(multi > method) and its interval say, in words."""
    if p is None or low is None or high is None:
        return "-"
    if low > 0.5:
        return "multi better"
    if high < 0.5:
        return "multi worse"
    return "no clear difference"


def _num(value: float | None, digits: int = 1) -> str:
    if value is None or math.isnan(value):
        return "-"
    return f"{value:,.{digits}f}"


def _p_text(p: float | None, low: float | None, high: float | None) -> str:
    """P(multi > method) with its interval, e.g. `0.52 [0.16, 0.88]`."""
    return "-" if p is None else f"{p:.2f} [{_num(low, 2)}, {_num(high, 2)}]"


def env_table(report: Report, env: str) -> list[str]:
    records = [r for r in report.records if r["env_id"] == env]
    limit = records[0]["threshold"]
    clock = CLOCKS[report.x]
    to = f"{clock} to {limit:g}" if limit is not None else f"{clock} to threshold"
    lines = [
        f"| method | seeds | final mean [95% CI] | IQM | AUC | {to} "
        f"| P({CHALLENGER} > method) [95% CI] | verdict |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in records:
        ci = f"[{_num(r['ci_low'])}, {_num(r['ci_high'])}]" if r["ci_low"] is not None else "no CI"
        if r["threshold"] is None:
            reach = "-"
        elif r["reached"]:
            reach = f"{r['steps_to_threshold']:,.0f} ({r['reached']}/{r['seeds']})"
        else:
            reach = "not reached"
        p = _p_text(r["p_improvement"], r["p_ci_low"], r["p_ci_high"])
        word = verdict(r["p_improvement"], r["p_ci_low"], r["p_ci_high"])
        lines.append(
            f"| {r['algo']} | {r['seeds']} | {_num(r['final_mean'])} {ci} | {_num(r['iqm'])} "
            f"| {_num(r['auc'])} | {reach} | {p} | {word} |"
        )
    return lines


def aggregate_lines(result: list[Aggregate]) -> list[str]:
    if not result:
        return [
            "(no aggregate: it needs at least 2 envs with a score range in their settings "
            "file and 3 or more seeds)"
        ]
    lines = [
        "| method | envs | runs | IQM [95% CI] | P(multi > method) [95% CI] | verdict |",
        "|---|---:|---:|---:|---:|---|",
    ]
    for a in result:
        p = _p_text(a.p_improvement, a.p_low, a.p_high)
        lines.append(
            f"| {a.algo} | {a.envs} | {a.runs} | {a.iqm:.2f} [{a.iqm_low:.2f}, {a.iqm_high:.2f}] "
            f"| {p} | {verdict(a.p_improvement, a.p_low, a.p_high)} |"
        )
    return lines


def summary(
    reports: dict[str, dict[str, Report]], aggregates: dict[str, list[Aggregate]]
) -> list[str]:
    """One line per env and view: each method's final mean, and P(multi > each baseline)."""
    lines = [
        "| env | view, at | ddpg | ddpg-param | multi | P(multi > ddpg) | P(multi > ddpg-param) |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for env, by_view in reports.items():
        for view, report in by_view.items():
            mine = {r["algo"]: r for r in report.records if r["env_id"] == env}
            cells = [_num(mine[a]["final_mean"]) if a in mine else "-" for a in METHODS]
            probabilities = [
                _p_text(r["p_improvement"], r["p_ci_low"], r["p_ci_high"]) if r else "-"
                for r in (mine.get(a) for a in ("ddpg", "ddpg-param"))
            ]
            at = f"{CLOCKS[view]}, {report.records[0]['at']:,.0f}"
            lines.append(f"| {env} | {at} | {' | '.join(cells)} | {' | '.join(probabilities)} |")
    for view, every in aggregates.items():
        if not every:
            continue
        found = {a.algo: a for a in every}
        cells = [f"{found[a].iqm:.2f}" if a in found else "-" for a in METHODS]
        probabilities = [
            _p_text(b.p_improvement, b.p_low, b.p_high) if b else "-"
            for b in (found.get(a) for a in ("ddpg", "ddpg-param"))
        ]
        envs = max(a.envs for a in every)
        lines.append(
            f"| all {envs} envs (IQM of normalized scores) | {CLOCKS[view]} | "
            f"{' | '.join(cells)} | {' | '.join(probabilities)} |"
        )
    return lines


def on_its_back(store: Store, group: str) -> dict[str, list[tuple[int, float]]]:
    """Per method, each HalfCheetah run's (seed, share of steps upside down) in its final
    policy's episode from reset seed 0: the torso pitched more than 90 degrees from
    upright (the root's rotation, qpos[2], has a negative cosine)."""
    shares: dict[str, list[tuple[int, float]]] = {}
    for run in sorted(
        store.runs(RunFilter(group=group)), key=lambda r: (METHODS.index(r.algo), r.seed)
    ):
        share = _share_upside_down(store.policy(run.id, "final"), run.env_id)
        shares.setdefault(run.algo, []).append((run.seed, share))
    return shares


def _share_upside_down(policy: Policy, env_id: str) -> float:
    flipped: list[bool] = []
    replay.replay(
        policy, env_id, episodes=1, seed=0,
        watch=lambda env: flipped.append(math.cos(float(env.data.qpos[2])) < 0),
    )  # fmt: skip
    return sum(flipped) / len(flipped)


def posture_lines(shares: dict[str, list[tuple[int, float]]]) -> list[str]:
    seeds = sorted({seed for runs in shares.values() for seed, _ in runs})
    lines = [
        f"## {FRAME_ENV}: on its back",
        "",
        "The paper says the OU agent flips on its back while the parameter-noise agents run. "
        "Share of the steps each run's final policy spends upside down (torso pitched past "
        "90 degrees) in one episode from reset seed 0:",
        "",
        f"| method | {' | '.join(f'seed {s}' for s in seeds)} | runs mostly on its back |",
        f"|---|{'---:|' * len(seeds)}---:|",
    ]
    for algo, runs in shares.items():
        by_seed = dict(runs)
        cells = [f"{by_seed[s]:.0%}" if s in by_seed else "-" for s in seeds]
        mostly = sum(share > 0.5 for _, share in runs)
        lines.append(f"| {algo} | {' | '.join(cells)} | {mostly}/{len(runs)} |")
    return lines


def write_tables(
    reports: dict[str, dict[str, Report]], out: Path, extra: list[str] | None = None
) -> None:
    md = [
        "# The study's report",
        "",
        "Written by `experiments/paper/report.py` from the databases beside it. "
        "Deterministic evaluation returns (10 episodes each) over seeds 0-4; a verdict "
        'is "multi better" or "multi worse" only where the 95% interval of '
        "P(multi > method) excludes 0.5.",
    ]
    aggregates = {
        view: aggregate([row for by_view in reports.values() for row in by_view[view].rows])
        for view in VIEWS
    }
    md += ["", "## Summary", "", *summary(reports, aggregates)]
    records: list[dict[str, Any]] = []
    for view, words in VIEWS.items():
        md += ["", f"## {words}", ""]
        for env, by_view in reports.items():
            report = by_view[view]
            at = report.records[0]["at"]
            md += [f"### {env} at {at:,.0f} {CLOCKS[view]}", "", *env_table(report, env), ""]
            records += report.records
        md += [
            "### All envs: normalized score (0: a random policy, 1: the stated best return)",
            "",
            *aggregate_lines(aggregates[view]),
        ]
        records += aggregate_records(aggregates[view], view)
    if extra:
        md += ["", *extra]
    out.with_suffix(".md").write_text("\n".join(md) + "\n")
    out.with_suffix(".json").write_text(json.dumps(records, indent=1) + "\n")


def figure4(
    found: dict[str, tuple[Store, str]], reports: dict[str, dict[str, Report]], x: str, path: Path
) -> None:
    all_lines = []
    for store, group in found.values():
        ids = [r.id for r in store.runs(RunFilter(group=group))]
        all_lines += plots.lines(store, ids, y="eval", x=x)
    if x == "agent_steps":
        marks = dict(PAPER_POINTS)
        label = "the paper: Multi-DDPG, 1 run"
        title = "Figure 4 at equal agent steps (the paper's x-axis)"
    else:
        marks = {env: (PAPER_AGENTS * a, y) for env, (a, y) in PAPER_POINTS.items()}
        label = "the paper: Multi-DDPG, 1 run, at 3x its agent steps"
        title = "Figure 4 at equal total env steps"
    fig = plots.draw(all_lines, x=x, title=title, marks=marks, mark_label=label)
    for ax, env in zip(fig.axes, dict.fromkeys(line.env_id for line in all_lines), strict=False):
        at = reports[env][x].records[0]["at"]
        ax.set_xlim(0, max(at, marks[env][0]) * 1.04)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def sigma_figure(found: dict[str, tuple[Store, str]], path: Path) -> None:
    envs = list(found)
    fig, axes = plt.subplots(
        2, len(envs), figsize=(4.2 * len(envs), 6.4), squeeze=False, layout="constrained"
    )
    for col, env in enumerate(envs):
        store, group = found[env]
        runs = [r for r in store.runs(RunFilter(group=group)) if r.algo != "ddpg"]
        ids = [r.id for r in runs]
        deltas = {r.algo: float(r.config["delta"]) for r in runs}  # tuned per method
        one_delta = len(set(deltas.values())) == 1
        for row, y in enumerate(("sigma", "distance")):
            ax = axes[row, col]
            for line in plots.lines(store, ids, y=y, x="env_steps", window=5):
                colour = plots.METHODS[line.algo][0]
                ax.plot(line.x, line.mean, color=colour, lw=1.4, label=line.label)
                if line.low is not None and line.high is not None:
                    ax.fill_between(line.x, line.low, line.high, color=colour, alpha=0.2, lw=0)
            if y == "distance" and one_delta:
                delta = next(iter(deltas.values()))
                ax.axhline(delta, color="black", ls="--", lw=1.0, label=f"delta = {delta:g}")
            elif y == "distance":  # each method's own target, in its colour
                for algo, delta in deltas.items():
                    colour = plots.METHODS[algo][0]
                    ax.axhline(delta, color=colour, ls="--", lw=1.0, label=f"delta = {delta:g}")
            ax.set_title(env if row == 0 else "")
            ax.set_xlabel("environment steps (all agents)")
            ax.set_ylabel("sigma (parameter noise std)" if y == "sigma" else "distance d")
            ax.grid(alpha=0.3)
            ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
            if col == 0 or (y == "distance" and not one_delta):
                ax.legend(fontsize=7)
    fig.suptitle(
        "Adaptive parameter noise: sigma, and d against its target delta\n"
        "(mean over seeds, 95% band, 5-episode average)",
        fontsize=10,
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)


def frame_strip(store: Store, group: str, path: Path) -> None:
    """Seed 0 of every method on HalfCheetah: its final policy's first eval episode."""
    rows = []
    runs = sorted(
        (r for r in store.runs(RunFilter(group=group)) if r.seed == 0),
        key=lambda r: list(plots.METHODS).index(r.algo),
    )
    for run in runs:
        policy = store.policy(run.id, "final")
        length = replay.replay(policy, run.env_id, episodes=1, seed=0).lengths[0]
        played = replay.replay(
            policy, run.env_id, episodes=1, seed=0, stills=replay.still_steps(length, FRAMES)
        )
        rows.append((f"{run.algo}\nreturn {played.returns[0]:,.0f}", played.stills))
    title = f"{runs[0].env_id}, seed 0 of each method: the final policy's episode (reset seed 0)"
    fig = replay.strip_figure(rows, title)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--study", default=str(HERE / "paper.toml"))
    parser.add_argument("--no-frames", action="store_true", help="skip the HalfCheetah strip")
    parser.add_argument("--out", default=str(HERE), help="folder for the report and figures")
    args = parser.parse_args()
    out = Path(args.out)
    study = tomllib.loads(Path(args.study).read_text())
    found = groups(study)
    if not found:
        print(
            "error: no env of the study has a database yet; run `make paper` first.",
            file=sys.stderr,
        )
        return 1
    reports = {
        env: {view: group_report(store, group, view) for view in VIEWS}
        for env, (store, group) in found.items()
    }
    posture = on_its_back(*found[FRAME_ENV]) if FRAME_ENV in found else {}
    write_tables(reports, out / "report", posture_lines(posture) if posture else None)
    figure4(found, reports, "env_steps", out / "figure4_env_steps.png")
    figure4(found, reports, "agent_steps", out / "figure4_agent_steps.png")
    sigma_figure(found, out / "sigma.png")
    if FRAME_ENV in found and not args.no_frames:
        frame_strip(*found[FRAME_ENV], out / "half_cheetah_frames.png")
    print(f"report of {', '.join(found)} written to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
