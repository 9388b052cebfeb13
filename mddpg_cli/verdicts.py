"""The rule that turns a study's numbers into verdict words, and the seeds a question needs.

A comparison is the challenger against one baseline on one question (an env's score at
one clock, the aggregate score at one clock, a sparse env's success rate, its first
reward at one clock). Its word follows its exact test, never the bootstrap interval
(which stays beside it as the effect size): "CHALLENGER better" or "CHALLENGER worse"
where the test's p, after Holm's step-down correction over the comparison's family, is
below ALPHA; "no clear difference" otherwise. A family is one claim of the paper: every
score comparison of a report (its envs and aggregates, at every clock) is one family,
the sparse-reward comparisons (success rates and first rewards) another; the correction
keeps the chance of any false verdict within a claim at ALPHA.

An undecided comparison gets the seeds per method that would give POWER at the observed
effect: the observed scores (or outcomes) resampled with replacement, RESAMPLES times
per seed count, each resample tested with the tie-corrected normal approximation of the
Mann-Whitney test (the exact test's large-sample form), at the level Holm's correction
would test it at next (ALPHA over the comparisons of its family not yet decided). A
seed count whose smallest possible exact p is above that level cannot decide anything,
whatever the scores: 2 / C(2n, n) at n seeds per side (0.1 at 3).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy import stats as sps

if TYPE_CHECKING:
    from mddpg_cli.report import Aggregate, Report

ALPHA = 0.05
POWER = 0.8
RESAMPLES = 2000
SEED_COUNTS = (5, 10, 15, 20, 25, 30, 40, 50, 60, 80, 100, 125, 150, 200, 300, 400, 500)
FAMILIES = {
    "scores": "every score comparison (each env and the aggregate, at every clock)",
    "sparse": "every sparse-reward comparison (success rates and first rewards)",
}


@dataclass
class Comparison:
    """The challenger against one method on one question; `decide` fills the rest."""

    family: str
    question: str  # e.g. "HalfCheetah-v5, env steps"
    method: str
    p_improvement: float | None  # the effect: P(challenger > method), or its rate's sign
    p_value: float | None  # the exact test's two-sided p
    ours: Sequence[float] = ()  # the resampled scores for the power line (sooner: negated)
    theirs: Sequence[float] = ()
    adjusted: float | None = None  # Holm-adjusted p
    level: float | None = None  # the level it was (or would next be) tested at
    word: str = "-"
    seeds_needed: int | None = None  # per method for POWER; None: decided, or beyond 500
    power_now: float | None = None  # at the study's own seed count
    unreachable: bool = False  # the seed count cannot reach `level` at all
    extra: dict[str, object] = field(default_factory=dict)


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values (monotone, capped at 1), in the given order."""
    m = len(p_values)
    order = np.argsort(p_values, kind="stable")
    adjusted = np.empty(m)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p_values[i]))
        adjusted[i] = running
    return adjusted.tolist()


def smallest_p(n: int, m: int) -> float:
    """The smallest two-sided exact permutation p with n and m values per side."""
    return min(1.0, 2 / math.comb(n + m, n))


def word(p_improvement: float | None, adjusted: float | None, challenger: str) -> str:
    if p_improvement is None or adjusted is None:
        return "-"
    if adjusted < ALPHA and p_improvement != 0.5:
        return f"{challenger} better" if p_improvement > 0.5 else f"{challenger} worse"
    return "no clear difference"


def power(ours: Sequence[float], theirs: Sequence[float], n: int, level: float) -> float:
    """The share of RESAMPLES resamples of n per side whose Mann-Whitney p is below `level`."""
    x, y = np.asarray(ours, float), np.asarray(theirs, float)
    rng = np.random.default_rng(0)
    a = rng.choice(x, size=(RESAMPLES, n))
    b = rng.choice(y, size=(RESAMPLES, n))
    distinct = ~(np.all(a == a[:, :1], axis=1) & np.all(b == a[:, :1], axis=1))
    p = np.ones(RESAMPLES)
    if distinct.any():  # every value equal: no test, never significant
        p[distinct] = sps.mannwhitneyu(
            a[distinct], b[distinct], axis=1, method="asymptotic", use_continuity=True
        ).pvalue
    return float(np.mean(p < level))


def seeds_for_power(ours: Sequence[float], theirs: Sequence[float], level: float) -> int | None:
    """The fewest seeds per method of SEED_COUNTS with POWER at `level`; None beyond them."""
    for n in SEED_COUNTS:
        if smallest_p(n, n) < level and power(ours, theirs, n, level) >= POWER:
            return n
    return None


def decide(comparisons: list[Comparison], challenger: str) -> None:
    """Holm within each family, then each comparison's word and, undecided, its power."""
    for family in dict.fromkeys(c.family for c in comparisons):
        tested = [c for c in comparisons if c.family == family and c.p_value is not None]
        if not tested:
            continue
        for c, adjusted in zip(tested, holm([c.p_value for c in tested]), strict=True):  # type: ignore[misc]
            c.adjusted = adjusted
            c.word = word(c.p_improvement, adjusted, challenger)
        decided = sum(c.word not in ("-", "no clear difference") for c in tested)
        for rank, c in enumerate(sorted(tested, key=lambda c: c.p_value)):  # type: ignore[arg-type, return-value]
            c.level = ALPHA / (len(tested) - min(rank, decided))
            if c.word != "no clear difference" or not (len(c.ours) and len(c.theirs)):
                continue  # decided, or no scores to resample (the aggregate)
            n = min(len(c.ours), len(c.theirs))
            c.unreachable = smallest_p(len(c.ours), len(c.theirs)) >= c.level
            c.power_now = power(c.ours, c.theirs, n, c.level)
            c.seeds_needed = seeds_for_power(c.ours, c.theirs, c.level)


def cell(c: Comparison | None) -> str:
    """A table cell of a comparison's verdict: its word with its Holm p, or "-"."""
    if c is None or c.adjusted is None:
        return "-"
    return f"{c.word} (Holm p {c.adjusted:.3f})"


def power_text(c: Comparison) -> str:
    """The power line of an undecided comparison, in words."""
    if c.word != "no clear difference" or c.level is None or c.power_now is None:
        return ""
    n = min(len(c.ours), len(c.theirs))
    if c.unreachable:
        return f"{n} seeds cannot reach p < {c.level:.4f} whatever the scores"
    now = "" if c.power_now is None else f"power {c.power_now:.2f} at {n} seeds; "
    need = (
        f"about {c.seeds_needed} seeds per method for {POWER:.0%}"
        if c.seeds_needed is not None
        else f"more than {SEED_COUNTS[-1]} seeds per method for {POWER:.0%} (no effect to speak of)"
    )
    return f"{now}{need} at p < {c.level:.4f}"


# ------------------------------------------------------------------ a study's verdicts
SCORE_CLOCK_WORDS = {
    "env_steps": "env steps",
    "agent_steps": "agent steps",
    "loop_steps": "agent steps",
}


def score_comparisons(
    reports: Mapping[str, Mapping[str, Report]],
    aggregates: Mapping[str, Sequence[Aggregate]],
    challenger: str,
    clocks: Sequence[str],
) -> list[Comparison]:
    """The score family: each env's score at each clock, then each clock's aggregate.
    A comparison's `extra` holds the record (or aggregate) it belongs to."""
    out: list[Comparison] = []
    for clock in clocks:
        for env, by_clock in reports.items():
            report = by_clock[clock]
            finals = {r.algo: r.scores for r in report.rows}
            for record in report.records:
                method = record["method"]
                if method == challenger or record.get("p_value") is None:
                    continue
                out.append(
                    Comparison(
                        "scores", f"{env}, {SCORE_CLOCK_WORDS[clock]}", method,
                        record["p_improvement"], record["p_value"],
                        finals.get(challenger, ()), finals.get(method, ()),
                        extra={"record": record},
                    )
                )  # fmt: skip
        for a in aggregates.get(clock, ()):
            if a.p_value is not None:
                out.append(
                    Comparison(
                        "scores", f"all envs, {SCORE_CLOCK_WORDS[clock]}", a.algo,
                        a.p_improvement, a.p_value, extra={"aggregate": a, "clock": clock},
                    )
                )  # fmt: skip
    return out


def fields(c: Comparison) -> dict[str, object]:
    """What report.json keeps of a comparison's verdict."""
    return {
        "verdict": c.word,
        "p_adjusted": c.adjusted,
        "test_level": c.level,
        "family": c.family,
        "power": c.power_now,
        "seeds_for_power": c.seeds_needed,
        "seeds_cannot_decide": c.unreachable,
    }


def p_text(p: float | None, digits: int = 3) -> str:
    """A p-value to `digits` decimals (- for none); one below the last decimal reads
    `<0.001`, never 0.000."""
    if p is None or math.isnan(p):
        return "-"
    if 0 < p < 10**-digits:
        return f"<{10**-digits:.{digits}f}"
    return f"{p:.{digits}f}"
