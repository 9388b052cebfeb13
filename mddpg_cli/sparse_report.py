"""Sparse-reward tasks: success rates and the steps to the first reward, per env and method.

An env is a sparse task here when its settings file has `[compare] success_above` (s, see
`success_above`): an episode whose return is above s reached the goal (mddpg_cli/sparse.py
says why, env by env). Every quantity is over the *finished* runs of each env's group
(`EnvGroup.methods`: run id -> method), one run per seed; runs that did not finish
(running, interrupted, failed, diverged, pruned), or finished without an evaluation,
are left out and counted as left out.

Success. A run succeeds when its final evaluation (its last, at the end of its budget)
reached the goal in at least half of its n deterministic episodes: k >= ceil(n / 2), with
k the episodes whose return is above s. The store keeps only n and the mean, the
population std (ddof 0), the min and the max of the n returns, which bound k but do not
always fix it. With y = return - s, Y1 = sum y = n (mean - s), Y2 = sum y^2 =
n (std^2 + (mean - s)^2), ymin = min - s, ymax = max - s (`success_bounds`):

* ymin > 0: k = n; ymax <= 0: k = 0.
* otherwise the min episode failed and the max one succeeded, 1 <= k <= n - 1, and
  - the successes' sum P = Y1 - (failures' sum) >= P0 = max(ymax, Y1 - ymin) (the
    failures' sum is at most ymin, the min episode's y; the others are <= 0), and their
    sum of squares Q <= Y2 - ymin^2; Cauchy-Schwarz (P^2 <= k Q) and y <= ymax give
    k >= max(P0^2 / (Y2 - ymin^2), P0 / ymax);
  - symmetrically the failures' |sum| Z >= Z0 = max(-ymin, ymax - Y1) and their sum of
    squares <= Y2 - ymax^2, so n - k >= max(Z0^2 / (Y2 - ymax^2), Z0 / -ymin) (the
    second where ymin < 0).
  Each bound is rounded to the whole number of episodes it proves, after a relative
  slack of 1e-9 against the stored floats' rounding (the slack only weakens a bound).

The final evaluation counts as a success only when the lower bound proves
k >= ceil(n / 2); it counts as no success when the upper bound proves k < ceil(n / 2),
and as *undecided* otherwise. Undecided evaluations count as no success, so the success
rate is exact where nothing is undecided and a lower bound of the at-least-half rate
where something is (the tables say how many). Where every failed episode returns exactly
s and every successful one the same value (SparseMountainCar-v0's 0 or 1) the lower bound
is k itself, so no success is missed there.

success rate = successes / seeds, with its Wilson 95% interval (`stats.wilson_interval`)
and, against the challenger's, Fisher's exact two-sided test (`stats.fisher_exact_p`).

First reward. A run's first rewarded training episode is its first episode (by index) in
which some agent's training return (the agent episodes table: one row per agent that
stepped, length > 0) is above s; its time on a clock is the episode row's env_steps
(all agents) or agent_steps (steps of one agent) at the episode's end: for a
multi-agent episode that is when the slowest agent ended, so a time is never early. The
clocks: equal env steps, and equal agent steps (the paper's x-axis), as in
`study_report`. On each clock the env's horizon H is the least budget of its runs there
(a run's env-step budget; its agent steps at its end), so every run is watched for the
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
from mddpg_cli.axes import CLOCKS
from mddpg_cli.curves import EnvGroup, evaluated, method_order
from mddpg_cli.settings import compare_table
from mddpg_cli.store import Store, read_frame
from mddpg_cli.study_file import CLOCKS as STUDY_CLOCKS

if TYPE_CHECKING:
    from mddpg_cli.study_file import Study

SLACK = 1e-9  # relative: what the stored floats' rounding may have moved a bound by
# The columns a run's clock budget is read from: env steps are its budget, agent steps
# its count at its end (a finished run has spent its budget).
BUDGETS = {"env_steps": "budget", "agent_steps": "agent_steps"}


def success_above(env_id: str) -> float | None:
    """The `[compare] success_above` of the env's settings file: an episode whose return
    is above it reached the goal; None where the file or the key is missing."""
    value = compare_table(env_id).get("success_above")
    return float(value) if value is not None else None


# ------------------------------------------------------------- the final evaluation
def _proved(value: float) -> int:
    """The whole number of episodes a bound `value` proves, after the rounding slack."""
    return math.ceil(value - SLACK * max(1.0, abs(value)))


def success_bounds(
    episodes: int, mean: float, std: float, low: float, high: float, above: float
) -> tuple[int, int]:
    """(least, most) episodes of an evaluation whose return is above `above`, as far as
    its stored n, mean, population std, min and max prove (module docstring)."""
    n = episodes
    if low > above:
        return n, n
    if high <= above:
        return 0, 0
    ymin, ymax = low - above, high - above
    y1 = n * (mean - above)
    y2 = n * (std * std + (mean - above) ** 2)
    slack = SLACK * (abs(y2) + ymin * ymin + ymax * ymax)  # never tighten a bound
    p0 = max(ymax, y1 - ymin) - SLACK * (abs(y1) + abs(ymin) + ymax)
    q_most = y2 - ymin * ymin + slack
    least = max(1, _proved(p0 / ymax))
    if p0 > 0 and q_most > 0:
        least = max(least, _proved(p0 * p0 / q_most))
    z0 = max(-ymin, ymax - y1) - SLACK * (abs(y1) + abs(ymin) + ymax)
    zq_most = y2 - ymax * ymax + slack
    failed = 1
    if z0 > 0 and zq_most > 0:
        failed = max(failed, _proved(z0 * z0 / zq_most))
    if z0 > 0 and ymin < 0:
        failed = max(failed, _proved(z0 / -ymin))
    most = n - failed
    return min(least, most), most  # (crossed bounds would mean rows that lie: keep sound)


def final_success(
    episodes: int, mean: float, std: float, low: float, high: float, above: float
) -> bool | None:
    """Whether at least half of the evaluation's episodes are proved above `above`
    (True), proved not (False), or neither (None: undecided)."""
    need = math.ceil(episodes / 2)
    least, most = success_bounds(episodes, mean, std, low, high, above)
    if least >= need:
        return True
    if most < need:
        return False
    return None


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
    seeds: tuple[int, ...]  # of the finished runs
    left_out: int  # runs of the method that did not finish
    successes: int
    undecided: int  # final evaluations the stored statistics leave undecided (no success)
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
    episodes = read_frame(store, "episodes", run_ids)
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
        out[int(run_id)] = {c: float(row[CLOCKS[c].column]) for c in STUDY_CLOCKS}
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
    verdicts: tuple[bool | None, ...]  # final_success of each run
    times: dict[str, np.ndarray]  # clock -> first-reward times by seed, censored ones H
    censored: dict[str, np.ndarray]
    horizon: dict[str, float]  # clock -> H, the same for every method of the env


def _methods(g: EnvGroup, above: float, clocks: Sequence[str]) -> dict[str, _Method]:
    found = evaluated(g.store, list(g.methods), g.env)
    if found.runs.empty:
        return {}
    done = found.runs.assign(method=found.runs["run_id"].map(g.methods))
    unfinished = found.others["run_id"].map(g.methods)  # the method of each run left out
    finals = found.finals()
    firsts = _first_rewards(g.store, [int(i) for i in done["run_id"]], above)
    horizon = {c: float(done[BUDGETS[c]].min()) for c in clocks}
    out = {}
    for method, mine in done.groupby("method", sort=False):
        mine_ids = [int(r) for r in mine["run_id"]]
        verdicts = tuple(
            final_success(
                int(f["episodes"]), float(f["mean_return"]), float(f["std_return"]),
                float(f["min_return"]), float(f["max_return"]), above,
            )
            for f in (finals.loc[r] for r in mine_ids)
        )  # fmt: skip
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
            times,
            censored,
            horizon,
        )
    return out


def sparse_rows(
    groups: Mapping[str, EnvGroup],
    challenger: str | None = None,
    clocks: Sequence[str] = STUDY_CLOCKS,
) -> list[SparseRow]:
    """One row per sparse env (one with success_above) and method with a finished run;
    the comparisons against `challenger` (none without one)."""
    rows: list[SparseRow] = []
    for env, g in groups.items():
        above = success_above(env)
        if above is None:
            continue
        methods = _methods(g, above, clocks)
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
                    m.seeds,
                    m.left_out,
                    successes,
                    undecided,
                    low,
                    high,
                    fisher,
                    first,
                )
            )
    return rows


# ------------------------------------------------------------ report.md and report.json
def _p(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def _median_text(first: FirstReward) -> str:
    text = f"{first.median:,.0f}"
    return f">= {text}" if first.median_censored else text


def sparse_lines(study: Study, groups: Mapping[str, EnvGroup]) -> list[str]:
    """report.md's section on the sparse envs: one table per env with success_above (none,
    and no section, without one)."""
    rows = sparse_rows(groups, study.challenger, study.clocks)
    if not rows:
        return []
    c = study.challenger
    lines = [
        "## Sparse rewards: success and the first reward",
        "",
        "Over the finished runs, one per seed. Success: the run's final evaluation reached "
        "the goal (a return above the env's success_above) in at least half of its episodes, "
        "as far as its stored mean, std, min and max prove it (an evaluation they leave "
        "undecided counts as no success; the column says how many), with the Wilson 95% "
        f"interval and Fisher's exact two-sided p against {c}'s rate. First reward: the env "
        "or agent steps at the end of a run's first training episode in which some agent's "
        "return is above success_above; a run without one by the horizon (the runs' least "
        "budget on that clock) counts as the horizon. Median: over seeds (>=: a censored run "
        f"is among the middle ones); P({c} sooner): over all pairs of seeds, ties half; "
        "exact p: the two-sided exact permutation test of that P = 0.5.",
    ]
    order = [m for m in method_order(study) if any(r.method == m for r in rows)]
    for env in dict.fromkeys(r.env for r in rows):
        mine = {r.method: r for r in rows if r.env == env}
        first = next(iter(mine.values()))
        head = [
            "method", "seeds", "success rate [95% CI]", "undecided", f"Fisher p vs {c}",
        ]  # fmt: skip
        for clock in study.clocks:
            words, h = CLOCKS[clock].words, first.first_reward[clock].horizon
            head += [
                f"found by {h:,.0f} {words}", f"median {words} to first reward",
                f"P({c} sooner), {words}", "exact p",
            ]  # fmt: skip
        lines += [
            "",
            f"### {env}: success above {first.above:g}",
            "",
            "| " + " | ".join(head) + " |",
            "|---|" + "---:|" * (len(head) - 1),
        ]
        for method in order:
            r = mine.get(method)
            if r is None:
                continue
            n = len(r.seeds)
            cells = [
                method,
                str(n) + (f" ({r.left_out} unfinished left out)" if r.left_out else ""),
                f"{r.successes}/{n} = {r.rate:.2f} [{r.rate_low:.2f}, {r.rate_high:.2f}]",
                str(r.undecided),
                _p(r.fisher_p),
            ]
            for clock in study.clocks:
                f = r.first_reward[clock]
                sooner = "-" if f.p_sooner is None else f"{f.p_sooner:.2f}"
                cells += [f"{f.found}/{n}", _median_text(f), sooner, _p(f.p_value)]
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def sparse_records(study: Study, groups: Mapping[str, EnvGroup]) -> list[dict[str, Any]]:
    """report.json's records of the sparse envs: one per env and method (`table`:
    "sparse"; `algo`: the study method, as the other records)."""
    records = []
    for r in sparse_rows(groups, study.challenger, study.clocks):
        record: dict[str, Any] = {
            "table": "sparse",
            "env_id": r.env,
            "algo": r.method,
            "challenger": study.challenger,
            "success_above": r.above,
            "seeds": len(r.seeds),
            "seed_list": list(r.seeds),
            "left_out": r.left_out,
            "successes": r.successes,
            "undecided": r.undecided,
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
        records.append(record)
    return records
