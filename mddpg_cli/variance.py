"""Spread over seeds and instability within runs: "Multi-DDPG stabilizes the variance of
the DDPG parameter noise method", measured.

Every quantity is over the *finished* runs with an evaluation of each env's group
(`EnvGroup.methods`: run id -> method), one run per seed, at the end of the runs' budget.
A run's evaluation returns y_1, ..., y_m are its evaluations' mean returns in order.

Scores of a run: final = y_m; last quarter = the mean of its last max(1, m // 4)
evaluations (`scores.last_quarter_mean`, the study report's robust score).

Spread over a method's seeds, of each score: std = the sample standard deviation
(ddof 1; none below 2 seeds) and IQR = the 75th minus the 25th percentile (numpy's
linear interpolation).

Ratio of spreads, for every method m other than the challenger c and each spread S
(std, IQR) of each score: R = S(c) / S(m); below 1 the challenger's seeds agree more.
Its 95% interval is the percentile bootstrap of `stats`, each method's seeds resampled
with replacement on their own. Up to `stats.EXACT_VALUES` seeds a side it is counted
exactly (every distinct resample of each side with its probability,
`stats.exact_resamples`; the limit of infinitely many resamples, which no rng seed
moves): an end is the least R whose CDF exceeds 2.5% or 97.5%. Beyond, it is resampled
(`stats.resampled`: `stats.RESAMPLES` resamples from rng seed `SEED`, the same draws
for the std and the IQR of a score), its ends the quantiles of the resampled ratios
(linear interpolation). The IQR of a few seeds takes few values and the ratio of two
spreads has a long upper tail, so resampled ends move: at 200,000 resamples an upper
end of the paper study's 10-seed ratios moved by up to 2.4 (on 125) between rng seeds
0..4 and by 0.11 on one near 4.5, where the counted ones do not move. A resample whose
S(m) is 0 has R = +inf when S(c) > 0 and no R at all when S(c) is 0 too (0 / 0: neither resample
spreads); those 0 / 0 resamples are left out and their share said, and an end that
touches a +inf resample is unbounded (+inf; "inf" in report.md, None with
`..._unbounded` True in report.json). The point ratio is +inf (or undefined) in the
same way. No interval below `stats.MIN_SEEDS` seeds on either side.

Instability within a run. T is the env's threshold (the study's `[report.threshold]`,
else `settings.threshold`), r the env's random_return (`settings.score_range`),
0 where its settings file has none. The run first reaches T at the first evaluation j
with y_j >= T (as "steps to threshold"); b_i = max(y_1, ..., y_i) is its best so far.
A later evaluation i > j dips when y_i < r + 0.5 (b_i - r): below half of the way from
a random policy's return to the best so far (returns may be negative, so not half of
b_i itself). The run's dip fraction = dips / (m - j), over its evaluations after j;
it has none when it never reaches T, when j = m (no later evaluation), or when
y_j <= r (half of the way up from r is then undefined; y_j >= T, so this needs a
threshold at or below the random return, as r = 0 with a negative T can be). Per
method: the runs that reach T, the runs with a dip fraction, their mean dip fraction,
and how many of them ever dip (a fraction above 0).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from mddpg_cli import stats
from mddpg_cli.curves import EnvGroup, evaluated, method_order
from mddpg_cli.scores import last_quarter_mean
from mddpg_cli.settings import score_range, threshold
from mddpg_cli.tables import markdown_table_head

if TYPE_CHECKING:
    from mddpg_cli.study_file import Study

RESAMPLES = stats.RESAMPLES
SEED = 0
SCORES = ("final", "last_quarter")
SPREADS = ("std", "iqr")
SCORE_WORDS = {"final": "final", "last_quarter": "last-quarter"}
SPREAD_WORDS = {"std": "std", "iqr": "IQR"}
SAID_DROPPED = 1e-4  # the least 0 / 0 share report.md names
DIP = 0.5  # a dip: below this share of the way from the random return to the best so far


def spread(values: np.ndarray, kind: str) -> np.ndarray:
    """The spread `kind` (std, iqr) of each row of `values` [..., seeds]."""
    if kind == "std":  # equal values spread 0 exactly (their float mean may round off them)
        return np.where(np.ptp(values, axis=-1) == 0, 0.0, np.std(values, axis=-1, ddof=1))
    q75, q25 = np.percentile(values, [75, 25], axis=-1)
    return np.asarray(q75 - q25)


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """num / den, +inf where den is 0 and num is not, nan where both are 0."""
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.inf)
    return np.where((den == 0) & (num == 0), np.nan, out)


def ratio_of_spreads(ours: np.ndarray, theirs: np.ndarray, kind: str) -> np.ndarray:
    """spread(ours) / spread(theirs) of each row [..., seeds] (`_ratio`: +inf, or nan
    for 0 / 0)."""
    return _ratio(spread(ours, kind), spread(theirs, kind))


@dataclass(frozen=True)
class Ratio:
    """S(challenger) / S(method) of one spread of one score, with its bootstrap interval."""

    value: float | None  # +inf: the method's seeds do not spread, the challenger's do
    low: float | None  # None: no interval (too few seeds, or every resample 0 / 0)
    high: float | None  # +inf: unbounded above
    dropped: float  # the share of resamples left out as 0 / 0


def ratio_interval(ours: np.ndarray, theirs: np.ndarray, kind: str, seed: int = SEED) -> Ratio:
    """spread(ours) / spread(theirs) with its percentile bootstrap interval (module
    docstring): counted exactly up to `stats.EXACT_VALUES` seeds a side, else
    resampled with `seed`."""
    value = float(ratio_of_spreads(ours, theirs, kind))
    point = None if math.isnan(value) else value
    if min(ours.size, theirs.size) < stats.MIN_SEEDS:
        return Ratio(point, None, None, 0.0)
    if max(ours.size, theirs.size) <= stats.EXACT_VALUES:
        return Ratio(point, *_counted_interval(ours, theirs, kind))
    ratios = stats.resampled([ours, theirs], lambda s: ratio_of_spreads(s[0], s[1], kind), seed)
    kept = ratios[~np.isnan(ratios)]
    dropped = 1 - kept.size / RESAMPLES
    if kept.size == 0:
        return Ratio(point, None, None, dropped)
    low, high = stats.percentile_interval(kept)
    return Ratio(point, float(low), float(high), dropped)


def _spread_law(values: np.ndarray, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """The exact bootstrap distribution of spread(values): its distinct values in
    ascending order and their probabilities."""
    rows, probabilities = stats.exact_resamples(values)
    spreads, which = np.unique(spread(rows, kind), return_inverse=True)
    return spreads, np.bincount(which, probabilities)


def _counted_interval(
    ours: np.ndarray, theirs: np.ndarray, kind: str
) -> tuple[float | None, float | None, float]:
    """The interval's ends and the share of 0 / 0 resamples, counted exactly: the
    bootstrap distribution of R = A / B with A and B the two sides' spread laws
    (independent), 0 / 0 left out. Each end is, as in `stats`, the least R whose CDF
    exceeds the quantile: found by bisection on the CDF, P(R <= t) = sum over B's
    values b > 0 of P(B = b) P(A <= t b), then set to the ratio a / b where it jumps."""
    a, pa = _spread_law(ours, kind)
    b, pb = _spread_law(theirs, kind)
    dropped = float(pa[a == 0].sum() * pb[b == 0].sum())
    if dropped >= 1 - 1e-12:
        return None, None, dropped
    at_most = np.cumsum(pa)  # P(A <= a_i)
    spreads = b > 0
    b, pb = b[spreads], pb[spreads]

    def cdf(t: float) -> float:
        below = np.searchsorted(a, t * b, side="right")
        return float(np.where(below > 0, at_most[below - 1], 0.0) @ pb) / (1 - dropped)

    top = float(a[-1] / b[0]) if b.size else math.inf  # the largest finite R

    def end(q: float) -> float:
        q += 1e-12  # a CDF that equals q in exact arithmetic stays below it
        if not b.size or cdf(top) <= q:
            return math.inf  # B = 0 (R = +inf) holds more than the quantile leaves
        low, high = 0.0, top
        if cdf(low) > q:
            return 0.0
        while high - low > 1e-12 * high:
            middle = (low + high) / 2
            low, high = (low, middle) if cdf(middle) > q else (middle, high)
        below = np.searchsorted(a, high * b, side="right") - 1
        return float(np.max(a[below[below >= 0]] / b[below >= 0]))

    alpha = (1 - stats.CONFIDENCE) / 2
    return end(alpha), end(1 - alpha), dropped


def dip_fraction(y: np.ndarray, threshold: float, random_return: float) -> float | None:
    """The share of a run's evaluations after it first reaches `threshold` that dip below
    random_return + DIP (best so far - random_return); None where it has none."""
    hits = np.flatnonzero(y >= threshold)
    if hits.size == 0 or hits[0] == y.size - 1:
        return None
    if y[hits[0]] <= random_return:  # half of the way from random to the best: undefined
        return None
    best = np.maximum.accumulate(y)
    later = slice(int(hits[0]) + 1, None)
    level = random_return + DIP * (best[later] - random_return)
    return float(np.mean(y[later] < level))


@dataclass(frozen=True)
class VarianceRow:
    env: str
    method: str
    seeds: tuple[int, ...]
    scores: dict[str, tuple[float, ...]]  # score -> by seed
    spreads: dict[tuple[str, str], float | None]  # (score, spread) -> value
    ratios: dict[tuple[str, str], Ratio]  # (score, spread) -> vs the challenger (not its own)
    threshold: float | None
    random_return: float
    reached: int  # runs that reach the threshold
    dips: tuple[float, ...]  # the dip fractions of the runs that have one, by seed
    dipped: int  # runs whose dip fraction is above 0

    @property
    def mean_dip(self) -> float | None:
        return float(np.mean(self.dips)) if self.dips else None


def _runs(g: EnvGroup) -> dict[str, list[tuple[int, np.ndarray]]]:
    """method -> (seed, evaluation returns in order) of its finished runs, by seed."""
    found = evaluated(g.store, list(g.methods), g.env)
    curves = found.curves()
    out: dict[str, list[tuple[int, np.ndarray]]] = {}
    for run_id, seed in zip(found.runs["run_id"], found.runs["seed"], strict=True):
        out.setdefault(g.methods[int(run_id)], []).append((int(seed), curves[int(run_id)]))
    return out


def variance_rows(
    groups: Mapping[str, EnvGroup],
    challenger: str | None = None,
    thresholds: Mapping[str, float] | None = None,
) -> list[VarianceRow]:
    """One row per env and method with a finished run; the ratios against `challenger`
    (none without one); `thresholds` over the env settings files' thresholds."""
    rows = []
    for env, g in groups.items():
        limit = (thresholds or {}).get(env, threshold(env))
        span = score_range(env)
        random_return = span[0] if span is not None else 0.0
        by_method = _runs(g)
        scores = {
            method: {
                "final": np.array([y[-1] for _, y in runs]),
                "last_quarter": np.array([last_quarter_mean(y) for _, y in runs]),
            }
            for method, runs in by_method.items()
        }
        for method, runs in by_method.items():
            mine = scores[method]
            spreads: dict[tuple[str, str], float | None] = {
                (s, k): float(spread(mine[s], k)) if mine[s].size >= 2 else None
                for s in SCORES
                for k in SPREADS
            }
            ratios = {}
            if challenger is not None and method != challenger and challenger in scores:
                ours = scores[challenger]
                ratios = {
                    (s, k): ratio_interval(ours[s], mine[s], k)
                    for s in SCORES
                    for k in SPREADS
                    if min(ours[s].size, mine[s].size) >= 2
                }
            fractions = [
                dip_fraction(y, limit, random_return) if limit is not None else None
                for _, y in runs
            ]
            dips = tuple(f for f in fractions if f is not None)
            reached = sum(limit is not None and bool(np.any(y >= limit)) for _, y in runs)
            rows.append(
                VarianceRow(
                    env,
                    method,
                    tuple(seed for seed, _ in runs),
                    {s: tuple(float(v) for v in mine[s]) for s in SCORES},
                    spreads,
                    ratios,
                    limit,
                    random_return,
                    reached,
                    dips,
                    sum(f > 0 for f in dips),
                )
            )
    return rows


# ------------------------------------------------------------ report.md and report.json
def _num(value: float | None, digits: int = 2) -> str:
    if value is None:
        return "-"
    return "inf" if math.isinf(value) else f"{value:,.{digits}f}"


def _ratio_text(r: Ratio | None) -> str:
    if r is None:
        return "-"
    if r.low is None or r.high is None:
        return f"{_num(r.value)} (no CI)"
    return f"{_num(r.value)} [{_num(r.low)}, {_num(r.high)}]"


def variance_lines(study: Study, groups: Mapping[str, EnvGroup]) -> list[str]:
    """report.md's section on the spread over seeds and the dips within runs: one table
    per env."""
    c = study.challenger
    rows = variance_rows(groups, c, study.report.thresholds)
    if not rows:
        return []
    lines = [
        "## Variance: spread over seeds and dips within runs",
        "",
        f"Over the finished runs, one per seed, at the end of their budget. std: the sample "
        "standard deviation over seeds (ddof 1); IQR: the 75th minus the 25th percentile; of "
        "the final evaluation return and of the last-quarter mean. "
        f"{c}/method: the ratio of {c}'s spread to the method's (below 1: {c}'s seeds agree "
        f"more), with a 95% percentile bootstrap interval, each method's seeds resampled on "
        f"their own: counted exactly (every distinct resample with its probability) where "
        f"both have at most {stats.EXACT_VALUES} seeds, else over {RESAMPLES:,} resamples "
        f"(rng seed {SEED}); inf: the method's "
        "spread is 0 in over 2.5% of the resamples (its resampled seeds, or for the IQR its "
        "middle ones, all equal), so the interval is unbounded above. Dips: after a "
        "run first reaches the threshold, the share of its later evaluations below "
        "random + 0.5 (best so far - random), random the env's random_return (0 if none).",
    ]
    order = [m for m in method_order(study) if any(r.method == m for r in rows)]
    for env in dict.fromkeys(r.env for r in rows):
        lines += _env_table(env, {r.method: r for r in rows if r.env == env}, order, c)
    return lines


def _env_table(env: str, mine: dict[str, VarianceRow], order: list[str], c: str) -> list[str]:
    """One env's variance table (method -> its row), with the 0 / 0 shares it has."""
    first = next(iter(mine.values()))
    head = ["method", "seeds"]
    for s in SCORES:
        for k in SPREADS:
            head += [f"{SCORE_WORDS[s]} {SPREAD_WORDS[k]}", f"{c}/method {SPREAD_WORDS[k]}"]
    limit = "the threshold" if first.threshold is None else f"{first.threshold:g}"
    head += [f"runs reaching {limit}", "mean dip share [runs]", "runs that dip"]
    lines = markdown_table_head(env, head)
    dropped = []
    for method in order:
        r = mine.get(method)
        if r is None:
            continue
        n = len(r.seeds)
        cells = [method, str(n)]
        for s in SCORES:
            for k in SPREADS:
                ratio = r.ratios.get((s, k))
                cells += [_num(r.spreads[(s, k)], 1), _ratio_text(ratio)]
                if ratio is not None and ratio.dropped >= SAID_DROPPED:
                    dropped.append(
                        f"{method}, {SCORE_WORDS[s]} {SPREAD_WORDS[k]}: {ratio.dropped:.2%}"
                    )
        cells += [
            f"{r.reached}/{n}",
            f"{_num(r.mean_dip)} [{len(r.dips)}]",
            f"{r.dipped}/{len(r.dips)}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    if dropped:
        lines += [
            "",
            "Share of the resamples dropped as 0/0 (both methods' resampled seeds all "
            f"equal), where {SAID_DROPPED:.2%} or more: " + "; ".join(dropped) + ".",
        ]
    return lines


def _finite(value: float | None) -> float | None:
    return None if value is None or math.isinf(value) else value


def variance_records(study: Study, groups: Mapping[str, EnvGroup]) -> list[dict[str, Any]]:
    """report.json's records: one per env and method (`table`: "variance"; `method` and
    its `algo`). A ratio or end that is +inf is None with `..._unbounded` True (JSON
    has no infinity)."""
    records = []
    for r in variance_rows(groups, study.challenger, study.report.thresholds):
        record: dict[str, Any] = {
            "table": "variance",
            "env_id": r.env,
            "method": r.method,
            "algo": study.methods[r.method].algo,
            "challenger": study.challenger,
            "seeds": len(r.seeds),
            "seed_list": list(r.seeds),
            "threshold": r.threshold,
            "random_return": r.random_return,
            "reached": r.reached,
            "dip_runs": len(r.dips),
            "mean_dip": r.mean_dip,
            "dipped": r.dipped,
        }
        for s in SCORES:
            record[f"{s}_scores"] = list(r.scores[s])
            for k in SPREADS:
                key = f"{s}_{k}"
                record[key] = r.spreads[(s, k)]
                ratio = r.ratios.get((s, k))
                record |= {
                    f"{key}_ratio": _finite(ratio.value) if ratio else None,
                    f"{key}_ratio_unbounded": bool(
                        ratio and ratio.value is not None and math.isinf(ratio.value)
                    ),
                    f"{key}_ratio_ci_low": _finite(ratio.low) if ratio else None,
                    f"{key}_ratio_ci_high": _finite(ratio.high) if ratio else None,
                    f"{key}_ratio_ci_high_unbounded": bool(
                        ratio and ratio.high is not None and math.isinf(ratio.high)
                    ),
                    f"{key}_ratio_dropped_share": ratio.dropped if ratio else None,
                }
        records.append(record)
    return records
