"""Sparse-reward tasks: success rates and the steps to the first reward, per env and method.

An env is a sparse task here when its settings file has `[compare] success_above` (s, see
`success_above`): an episode whose return is above s found the reward (mddpg_cli/sparse.py
says why, env by env). Every quantity is over the *finished* runs of each env's group
(`EnvGroup.methods`: run id -> method), one run per seed; runs that did not finish
(running, interrupted, failed, diverged, pruned), or finished without an evaluation,
are left out and counted as left out.

Success. A run succeeds when its final policy solved the task: at least half of its
final evaluation's episodes (its last evaluation, at the end of its budget) returned at
least the env's `[compare] solved_at` (`solved_at`: a milestone that means the task was
done, not one rewarded step; mddpg_cli/sparse.py gives each task's and why), counted from
the evaluation's stored episodes. A run whose final evaluation has no stored episodes
(trained before the database kept them, and not backfilled by `mddpg db backfill`)
counts as no success, and the tables say how many (`no episodes`); the tables also say
how many final evaluations were re-simulated by a backfill rather than recorded.

success rate = successes / seeds, with its Wilson 95% interval (`stats.wilson_interval`)
and, against the challenger's, Fisher's exact two-sided test (`stats.fisher_exact_p`).

First reward. A run's first rewarded training episode is its first episode (by index) in
which some agent's training return (the agent episodes table: one row per agent that
stepped, length > 0) is above s; its time on a clock is the episode row's env_steps
(all agents) or its steps per agent (env steps / agents) at the episode's end: for a
multi-agent episode that is when the slowest agent ended, so a time is never early. The
clocks: equal env steps, and equal agent steps (the paper's x-axis), as in
`study_report`. On each clock the env's horizon H is the least budget of its runs there
(a run's env-step budget; that over its agents), so every run is watched for the
same stretch; with one budget per env (a study) H is that budget on the env-step clock
and the challenger's steps per agent on the agent-step clock. A run that found no reward
by H is censored: its time is H. Per method and clock:

* found: the seeds whose first reward came by H;
* median: the median over seeds of the times, censored ones as H; it is a lower bound
  (">= median") when a censored time is among the middle one or two;
* P(challenger sooner) = P(T_c < T_m) + P(T_c = T_m) / 2 over all pairs of the
  challenger's and the method's times (two censored times tie): the probability of
  improvement of the negated times, `stats.probability_of_improvement`; with the exact
  two-sided permutation p-value of its difference from 0.5 (`stats.permutation_p_value`).
  Both are rank statistics of censored times: simple, and no log-rank test.

`figures.found_reward_figure` draws, per env and clock, the fraction of each method's
seeds that have found the reward against the clock (a step function up to H).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from mddpg_cli import stats
from mddpg_cli.axes import CLOCKS, COMPARED_ON
from mddpg_cli.curves import EnvGroup, evaluated, method_order
from mddpg_cli.settings import compare_table
from mddpg_cli.store import Store, read_frame
from mddpg_cli.tables import markdown_table_head
from mddpg_cli.verdicts import SCORE_CLOCK_WORDS, Comparison, p_text, power_text
from mddpg_cli.verdicts import cell as verdict_cell
from mddpg_cli.verdicts import fields as verdict_fields

if TYPE_CHECKING:
    from mddpg_cli.study_file import Study


def clock_budget(runs: pd.DataFrame, clock: str) -> pd.Series:
    """Each run's budget on a clock: its env-step budget, that over its agents, or its
    loop counter at its end (a finished run has spent its budget)."""
    if clock == "env_steps":
        return runs["budget"]
    if clock == "agent_steps":
        return runs["budget"] / runs["agents"]
    return runs["agent_steps"]


def success_above(env_id: str) -> float | None:
    """The `[compare] success_above` of the env's settings file: an episode whose return
    is above it found the reward; None where the file or the key is missing."""
    value = compare_table(env_id).get("success_above")
    return float(value) if value is not None else None


def solved_at(env_id: str) -> float | None:
    """The `[compare] solved_at` of the env's settings file: an evaluation episode that
    returns at least this solved the task; None where the file or the key is missing."""
    value = compare_table(env_id).get("solved_at")
    return float(value) if value is not None else None


def final_success(returns: Sequence[float], solved: float) -> bool:
    """Whether at least half of a final evaluation's episodes returned `solved` or more."""
    return sum(r >= solved for r in returns) >= math.ceil(len(returns) / 2)


# ------------------------------------------------------------------ the rows
@dataclass(frozen=True)
class FirstReward:
    """One method's first rewarded training episodes on one clock."""

    clock: str
    horizon: float  # H: the env's runs' least budget on this clock
    times: tuple[float, ...]  # by seed; censored ones are H
    censored: tuple[bool, ...]
    median: float
    median_censored: bool  # the median is a lower bound
    p_sooner: float | None  # P(challenger sooner); None for the challenger itself
    p_value: float | None

    @property
    def found(self) -> int:
        return sum(not c for c in self.censored)


@dataclass(frozen=True)
class SparseRow:
    env: str
    method: str
    above: float  # success_above
    solved: float  # solved_at
    seeds: tuple[int, ...]  # of the finished runs
    left_out: int  # runs of the method that did not finish
    successes: int
    undecided: int  # final evaluations without stored episodes (counted as no success)
    backfilled: int  # final evaluations whose episodes a backfill re-simulated
    rate_low: float  # Wilson 95%
    rate_high: float
    fisher_p: float | None  # against the challenger's rate; None for the challenger
    first_reward: dict[str, FirstReward]  # clock -> its first rewards

    @property
    def rate(self) -> float:
        return self.successes / len(self.seeds)


def _first_rewards(store: Store, run_ids: list[int], above: float) -> dict[int, dict[str, float]]:
    """run id -> clock -> the clock at the end of its first rewarded training episode
    (empty for a run without one)."""
    episodes = read_frame(store, "episodes", run_ids, clocks=True)
    agents = read_frame(store, "agents", run_ids)
    agents = agents[agents["length"] > 0]
    with_agents = set(agents["run_id"].unique())
    rewarded = agents.loc[agents["episode_return"] > above, ["run_id", "episode"]]
    # A run written without agent rows (none stepped?) falls back on its episode rows:
    # the selected agent's return is the best return of the agents that stepped.
    bare = episodes[~episodes["run_id"].isin(with_agents)]
    rewarded = pd.concat(
        [
            rewarded,
            bare.loc[bare["episode_return"] > above, ["run_id", "idx"]].rename(
                columns={"idx": "episode"}
            ),
        ]
    )
    first = rewarded.groupby("run_id")["episode"].min()
    at = episodes.set_index(["run_id", "idx"])
    out: dict[int, dict[str, float]] = {r: {} for r in run_ids}
    for run_id, episode in first.items():
        row = at.loc[(run_id, episode)]
        out[int(run_id)] = {c: float(row[CLOCKS[c].column]) for c in COMPARED_ON}
    return out


def _median(times: np.ndarray, censored: np.ndarray) -> tuple[float, bool]:
    """The median of the times and whether a censored time is among its middle values
    (found times sort before censored ones at the same value)."""
    order = np.lexsort((censored, times))
    n = times.size
    middle = order[[(n - 1) // 2, n // 2]]
    return float(np.median(times)), bool(censored[middle].any())


@dataclass(frozen=True)
class _Method:
    """One method's finished runs of an env, before the comparisons."""

    seeds: tuple[int, ...]
    left_out: int
    verdicts: tuple[bool | None, ...]  # final_success of each run (None: no episodes)
    backfilled: int
    times: dict[str, np.ndarray]  # clock -> first-reward times by seed, censored ones H
    censored: dict[str, np.ndarray]
    horizon: dict[str, float]  # clock -> H, the same for every method of the env


def _final_episodes(store: Store, finals: pd.DataFrame) -> pd.DataFrame:
    """The stored episodes of each run's final evaluation (`finals`: indexed by run id)."""
    episodes = read_frame(store, "eval_episodes", [int(r) for r in finals.index])
    last = episodes["run_id"].map(finals["idx"])
    return episodes[episodes["evaluation"] == last]


def _methods(g: EnvGroup, above: float, solved: float, clocks: Sequence[str]) -> dict[str, _Method]:
    found = evaluated(g.store, list(g.methods), g.env)
    if found.runs.empty:
        return {}
    done = found.runs.assign(method=found.runs["run_id"].map(g.methods))
    unfinished = found.others["run_id"].map(g.methods)  # the method of each run left out
    finals = _final_episodes(g.store, found.finals())
    by_run = {int(r): e for r, e in finals.groupby("run_id")}
    firsts = _first_rewards(g.store, [int(i) for i in done["run_id"]], above)
    horizon = {c: float(clock_budget(done, c).min()) for c in clocks}
    out = {}
    for method, mine in done.groupby("method", sort=False):
        mine_ids = [int(r) for r in mine["run_id"]]
        verdicts = tuple(
            final_success(by_run[r]["episode_return"].tolist(), solved) if r in by_run else None
            for r in mine_ids
        )
        backfilled = sum(
            bool(r in by_run and by_run[r]["backfill_cpu"].notna().any()) for r in mine_ids
        )
        times, censored = {}, {}
        for clock in clocks:
            h = horizon[clock]
            at = [firsts[r].get(clock, math.inf) for r in mine_ids]
            censored[clock] = np.array([t > h for t in at])
            times[clock] = np.minimum(np.array(at, dtype=float), h)
        out[str(method)] = _Method(
            tuple(int(s) for s in mine["seed"]),
            int((unfinished == method).sum()),
            verdicts,
            backfilled,
            times,
            censored,
            horizon,
        )
    return out


def sparse_rows(
    groups: Mapping[str, EnvGroup],
    challenger: str | None = None,
    clocks: Sequence[str] = COMPARED_ON,
) -> list[SparseRow]:
    """One row per sparse env (one with success_above) and method with a finished run;
    the comparisons against `challenger` (none without one)."""
    rows: list[SparseRow] = []
    for env, g in groups.items():
        above = success_above(env)
        if above is None:
            continue
        solved = solved_at(env)
        if solved is None:  # no milestone stated: any rewarded episode (above s) counts
            solved = float(np.nextafter(above, math.inf))
        methods = _methods(g, above, solved, clocks)
        ours = methods.get(challenger) if challenger is not None else None
        for method, m in methods.items():
            n, successes = len(m.seeds), sum(v is True for v in m.verdicts)
            rival = ours if ours is not None and method != challenger else None
            fisher = None
            if rival is not None:
                won = sum(v is True for v in rival.verdicts)
                fisher = stats.fisher_exact_p(won, len(rival.seeds), successes, n)
            first = {}
            for clock in clocks:
                t, cens = m.times[clock], m.censored[clock]
                sooner = value = None
                if rival is not None:  # sooner is better: P(X > Y) of negated times
                    sooner = stats.probability_of_improvement(-rival.times[clock], -t)
                    value = stats.permutation_p_value(rival.times[clock], t)
                first[clock] = FirstReward(
                    clock, m.horizon[clock], tuple(float(v) for v in t),
                    tuple(bool(c) for c in cens), *_median(t, cens), sooner, value,
                )  # fmt: skip
            low, high = stats.wilson_interval(successes, n)
            undecided = sum(v is None for v in m.verdicts)
            rows.append(
                SparseRow(
                    env,
                    method,
                    above,
                    solved,
                    m.seeds,
                    m.left_out,
                    successes,
                    undecided,
                    m.backfilled,
                    low,
                    high,
                    fisher,
                    first,
                )
            )
    return rows


# ------------------------------------------------------------ report.md and report.json
def _median_text(first: FirstReward) -> str:
    text = f"{first.median:,.0f}"
    return f">= {text}" if first.median_censored else text


Judged = Mapping[tuple[str, str, str], "Comparison"]  # (env, method, what) -> its verdict


def sparse_lines(
    study: Study, rows: Sequence[SparseRow], judged: Judged | None = None
) -> list[str]:
    """report.md's section on the sparse envs: one table per env with success_above (none,
    and no section, without one); `judged` gives each comparison's verdict and power."""
    if not rows:
        return []
    c = study.challenger
    judged = judged or {}
    lines = [
        "## Sparse rewards: success and the first reward",
        "",
        "Over the finished runs, one per seed. Success: the run's final policy solved the "
        "task: at least half of its final evaluation's episodes returned at least the "
        "env's solved_at (a milestone, below each table), counted from the stored "
        "episodes, with the Wilson 95% interval and Fisher's exact two-sided p against "
        f"{c}'s rate. First reward: the env or agent steps at the end of a run's first "
        "training episode in which some agent's return is above success_above; a run "
        "without one by the horizon (the runs' least budget on that clock) counts as the "
        "horizon. Median: over seeds (>=: a censored run is among the middle ones); "
        f"P({c} sooner): over all pairs of seeds, ties half; exact p: the two-sided exact "
        "permutation test of that P = 0.5. Verdicts: Holm over this section's comparisons.",
    ]
    order = [m for m in method_order(study) if any(r.method == m for r in rows)]
    for env in dict.fromkeys(r.env for r in rows):
        lines += _env_lines(study, [r for r in rows if r.env == env], order, judged)
    return lines


def _env_lines(study: Study, rows: list[SparseRow], order: list[str], judged: Judged) -> list[str]:
    c = study.challenger
    mine = {r.method: r for r in rows}
    first = rows[0]
    head = ["method", "seeds", "success rate [95% CI]", f"Fisher p vs {c}", "verdict"]
    for clock in study.clocks:
        words, h = CLOCKS[clock].words, first.first_reward[clock].horizon
        head += [
            f"found by {h:,.0f} {words}", f"median {words} to first reward",
            f"P({c} sooner), {words}", "exact p", "verdict",
        ]  # fmt: skip
    lines = markdown_table_head(
        f"{first.env}: solved at {first.solved:g}, reward above {first.above:g}", head
    )
    notes: list[str] = []
    for method in order:
        r = mine.get(method)
        if r is None:
            continue
        n = len(r.seeds)
        cells = [
            method,
            str(n) + (f" ({r.left_out} unfinished left out)" if r.left_out else ""),
            f"{r.successes}/{n} = {r.rate:.2f} [{r.rate_low:.2f}, {r.rate_high:.2f}]",
            p_text(r.fisher_p),
            verdict_cell(judged.get((r.env, method, "success"))),
        ]
        for clock in study.clocks:
            f = r.first_reward[clock]
            sooner = "-" if f.p_sooner is None else f"{f.p_sooner:.2f}"
            verdict = verdict_cell(judged.get((r.env, method, clock)))
            cells += [f"{f.found}/{n}", _median_text(f), sooner, p_text(f.p_value), verdict]
        lines.append("| " + " | ".join(cells) + " |")
        if r.undecided:
            notes.append(
                f"{method}: {r.undecided} final evaluation(s) without stored episodes, "
                "counted as no success (`mddpg db backfill` re-simulates them)."
            )
        for what in ("success", *study.clocks):
            found = judged.get((r.env, method, what))
            text = power_text(found) if found is not None else ""
            if text:
                label = "success" if what == "success" else f"first reward, {CLOCKS[what].words}"
                notes.append(f"{method}, {label}: {text}.")
    backfilled = sum(r.backfilled for r in rows)
    if backfilled:
        notes.insert(
            0,
            f"{backfilled} of the {sum(len(r.seeds) for r in rows)} final evaluations were "
            "re-simulated from the stored final policies after training (`mddpg db "
            "backfill`; a re-simulated episode may differ from the one the run evaluated).",
        )
    return lines + (["", *(f"- {note}" for note in notes)] if notes else [])


def sparse_records(
    study: Study, rows: Sequence[SparseRow], judged: Judged | None = None
) -> list[dict[str, Any]]:
    """report.json's records of the sparse envs: one per env and method (`table`:
    "sparse"; `method` and its `algo`, as the other records), with each comparison's
    verdict fields (`success_...`, `CLOCK_...`)."""
    judged = judged or {}
    records = []
    for r in rows:
        record: dict[str, Any] = {
            "table": "sparse",
            "env_id": r.env,
            "method": r.method,
            "algo": study.methods[r.method].algo,
            "challenger": study.challenger,
            "success_above": r.above,
            "seeds": len(r.seeds),
            "seed_list": list(r.seeds),
            "left_out": r.left_out,
            "solved_at": r.solved,
            "successes": r.successes,
            "undecided": r.undecided,
            "backfilled": r.backfilled,
            "success_rate": r.rate,
            "success_ci_low": r.rate_low,
            "success_ci_high": r.rate_high,
            "fisher_p": r.fisher_p,
        }
        for clock, f in r.first_reward.items():
            record |= {
                f"{clock}_horizon": f.horizon,
                f"{clock}_found": f.found,
                f"{clock}_times": list(f.times),
                f"{clock}_censored": list(f.censored),
                f"{clock}_median": f.median,
                f"{clock}_median_censored": f.median_censored,
                f"{clock}_p_sooner": f.p_sooner,
                f"{clock}_p_value": f.p_value,
            }
        for what in ("success", *r.first_reward):
            found = judged.get((r.env, r.method, what))
            if found is not None:
                record |= {f"{what}_{k}": v for k, v in verdict_fields(found).items()}
        records.append(record)
    return records


def sparse_comparisons(rows: Sequence[SparseRow], challenger: str) -> list[Comparison]:
    """The sparse family: each sparse env's success rate, then its first reward per clock."""
    out: list[Comparison] = []
    ours = {r.env: r for r in rows if r.method == challenger}
    for r in rows:
        mine = ours.get(r.env)
        if mine is None or r.method == challenger:
            continue
        won = [1.0] * mine.successes + [0.0] * (len(mine.seeds) - mine.successes)
        lost = [1.0] * r.successes + [0.0] * (len(r.seeds) - r.successes)
        effect = 0.5 + (mine.rate - r.rate) / 2  # above 0.5: the challenger succeeds more
        out.append(
            Comparison(
                "sparse", f"{r.env}, success", r.method, effect, r.fisher_p, won, lost,
                extra={"row": r, "what": "success"},
            )
        )  # fmt: skip
        for clock, f in r.first_reward.items():
            times = mine.first_reward[clock].times
            out.append(
                Comparison(
                    "sparse", f"{r.env}, first reward, {SCORE_CLOCK_WORDS[clock]}", r.method,
                    f.p_sooner, f.p_value, [-t for t in times], [-t for t in f.times],
                    extra={"row": r, "what": clock},
                )
            )  # fmt: skip
    return out
