"""`mddpg study report`: a study's tables and figures from its run databases.

Per env and clock (equal env steps; equal agent steps, the paper's x-axis: the
challenger's steps per agent against the others' env steps), per method over the
study's seeds: the final evaluation's mean with its 95% bootstrap interval, IQM, AUC,
steps to the env's threshold, P(challenger > method) with its interval and the exact
permutation test's p-value, and the same P on a robust score (the mean of the last
quarter of a run's evaluations). Over envs with a score range, the aggregate (IQM of
normalized scores and P), with per-env normalized scores beside it and a note where
the pooled IQM trims one env's runs away. Figures (figures.py): Figure 4 at each clock
(with the study's reference points), sigma and d, found rewards, and the frame strip of
one env.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mddpg_cli import figures, scores, sparse_report, stats, variance, verdicts
from mddpg_cli.axes import CLOCKS
from mddpg_cli.curves import EnvGroup, evaluated, method_order
from mddpg_cli.report import (
    ROUGH,
    ROUGH_WHY,
    Aggregate,
    Report,
    aggregate,
    aggregate_records,
    compare_runs,
)
from mddpg_cli.settings import score_range
from mddpg_cli.sparse_report import SparseRow
from mddpg_cli.store import RunFilter, Store
from mddpg_cli.study import stored_runs
from mddpg_cli.study_file import Study
from mddpg_cli.verdicts import Comparison

VIEWS = {
    "env_steps": "equal total env steps: every method at the same env steps, up to the budget",
    "agent_steps": (
        "equal agent steps (the paper's x-axis): the challenger's steps per agent against "
        "the other methods' env steps"
    ),
}


def groups(study: Study, db: str | None = None, *, read_only: bool = False) -> dict[str, EnvGroup]:
    """Each env of the study whose database and group exist, with the runs of its cells."""
    return {
        env: EnvGroup(env, store, group, methods)
        for env, (store, group, methods) in stored_runs(study, db, read_only=read_only).items()
    }


def empty_methods(study: Study, found: dict[str, EnvGroup]) -> list[str]:
    """Each env, and each method of an env, that has no runs in the report, and why: no
    runs in its group, or runs of its algo there whose settings are not the cell's."""
    lines = []
    for env in study.envs:
        g = found.get(env)
        if g is None:
            lines.append(f"{env}: no runs with the study's settings yet")
            continue
        have = set(g.methods.values())
        stray = [
            r for r in g.store.runs(RunFilter(group=g.group))
            if r.env_id == env and r.id not in g.methods
        ]  # fmt: skip
        for method, m in study.methods.items():
            if method in have:
                continue
            other = [r for r in stray if r.algo == m.algo]
            why = (
                f"{len(other)} run(s) of its algo ({m.algo}) in group {g.group} have other "
                f"settings; `mddpg study run {study.path.name} --dry-run` names each and how "
                "it differs"
                if other
                else f"no runs of it in group {g.group}"
            )
            lines.append(f"{env} {method}: {why}")
    return lines


def _num(value: float | None, digits: int = 1) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:,.{digits}f}"


def _p_text(p: float | None, low: float | None, high: float | None) -> str:
    return "-" if p is None else f"{p:.2f} [{_num(low, 2)}, {_num(high, 2)}]"


def last_quarter_scores(store: Store, report: Report) -> dict[tuple[str, str], list[float]]:
    """(env, method) -> each finished run's mean evaluation return over the last quarter
    of its evaluations up to the report's point of its clock, by seed."""
    found = evaluated(store, report.run_ids)
    column = CLOCKS[report.x].column
    at = {r.env: r.at for r in report.rows}
    out: dict[tuple[str, str], list[float]] = {}
    for run_id, env in zip(found.runs["run_id"], found.runs["env_id"], strict=True):
        curve = found.evals[found.evals["run_id"] == run_id].sort_values(column)
        inside = curve[curve[column] <= at.get(env, -1)]["mean_return"].to_numpy(float)
        if inside.size:
            key = (env, report.methods[int(run_id)])
            out.setdefault(key, []).append(scores.last_quarter_mean(inside))
    return out


def enrich(store: Store, report: Report, challenger: str) -> None:
    """Add to each record: the exact permutation test's p-value of P(challenger > method),
    the last-quarter mean and P(challenger > method) on it with its interval and p."""
    robust = last_quarter_scores(store, report)
    finals = {(r.env, r.algo): r.scores for r in report.rows}
    for record in report.records:
        env, method = record["env_id"], record["method"]
        mine = robust.get((env, method), [])
        record["last_quarter_mean"] = float(np.mean(mine)) if mine else None
        theirs, ours = finals.get((env, method)), finals.get((env, challenger))
        record["p_value"] = (
            stats.permutation_p_value(ours, theirs)
            if method != challenger and ours and theirs
            else None
        )
        r_ours = robust.get((env, challenger), [])
        if method != challenger and mine and r_ours:
            record["p_last_quarter"] = stats.probability_of_improvement(r_ours, mine)
            enough = min(len(mine), len(r_ours)) >= stats.MIN_SEEDS
            low, high = (
                stats.probability_of_improvement_ci(r_ours, mine) if enough else (None, None)
            )
            record["p_last_quarter_ci_low"], record["p_last_quarter_ci_high"] = low, high
            record["p_value_last_quarter"] = stats.permutation_p_value(r_ours, mine)
        else:
            record["p_last_quarter"] = record["p_value_last_quarter"] = None
            record["p_last_quarter_ci_low"] = record["p_last_quarter_ci_high"] = None


def build(
    study: Study, found: dict[str, EnvGroup], clocks: tuple[str, ...] | None = None
) -> dict[str, dict[str, Report]]:
    reports: dict[str, dict[str, Report]] = {}
    for env, g in found.items():
        reports[env] = {}
        for clock in clocks or study.clocks:
            report = compare_runs(
                g.store, g.group, g.methods, clock,
                challenger=study.challenger, thresholds=study.report.thresholds,
            )  # fmt: skip
            enrich(g.store, report, study.challenger)
            reports[env][clock] = report
    return reports


def env_table(study: Study, report: Report, env: str) -> list[str]:
    records = {r["method"]: r for r in report.records if r["env_id"] == env}
    first = next(iter(records.values()))
    limit = first["threshold"]
    clock = CLOCKS[report.x].words
    to = f"{clock} to {limit:g}" if limit is not None else f"{clock} to threshold"
    c = study.challenger
    lines = [
        f"| method | seeds | final mean [95% CI] | IQM | AUC | {to} | P({c} > method) [95% CI] "
        f"| exact p | Holm p | last-quarter mean | P({c} > method), last quarter | exact p "
        "| verdict |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    notes: list[str] = []
    for method in method_order(study):
        r = records.get(method)
        if r is None:
            continue
        ci = f"[{_num(r['ci_low'])}, {_num(r['ci_high'])}]" if r["ci_low"] is not None else "no CI"
        if r["threshold"] is None:
            reach = "-"
        elif r["reached"]:
            reach = f"{r['steps_to_threshold']:,.0f} ({r['reached']}/{r['seeds']})"
        else:
            reach = "not reached"
        p = _p_text(r["p_improvement"], r["p_ci_low"], r["p_ci_high"])
        robust = _p_text(
            r["p_last_quarter"], r["p_last_quarter_ci_low"], r["p_last_quarter_ci_high"]
        )
        word = r.get("verdict", "-")
        if r.get("loop_verdict"):
            word += (
                f" (on the loop counter: {r['loop_verdict']}, Holm p {r['loop_p_adjusted']:.3f})"
            )
        lines.append(
            f"| {method} | {r['seeds']}{ROUGH if r['ci_quality'] == 'rough' else ''} "
            f"| {_num(r['final_mean'])} {ci} | {_num(r['iqm'])} "
            f"| {_num(r['auc'])} | {reach} | {p} | {verdicts.p_text(r['p_value'])} "
            f"| {verdicts.p_text(r.get('p_adjusted'))} "
            f"| {_num(r['last_quarter_mean'])} | {robust} "
            f"| {verdicts.p_text(r['p_value_last_quarter'])} "
            f"| {word} |"
        )
        if r.get("power_text"):
            notes.append(f"{method}: {r['power_text']}.")
        low, high = r["scored_at"]
        if high < r["at"]:
            at = f"{low:,.0f}" if low == high else f"{low:,.0f} to {high:,.0f}"
            notes.append(f"{method}: scored by each run's evaluation at {at} {clock}.")
    return lines + (["", *(f"- {note}" for note in notes)] if notes else [])


def per_env_scores(
    reports: dict[str, dict[str, Report]], clock: str
) -> dict[str, dict[str, float]]:
    """method -> env -> mean normalized final score (envs with a score range only)."""
    out: dict[str, dict[str, float]] = {}
    for env, by_view in reports.items():
        span = score_range(env)
        if span is None or clock not in by_view:
            continue
        for row in by_view[clock].rows:
            out.setdefault(row.algo, {})[env] = float(
                np.mean(stats.normalized(np.array(row.scores), *span))
            )
    return out


def trimmed_envs(reports: dict[str, dict[str, Report]], clock: str) -> dict[str, list[str]]:
    """method -> envs none of whose runs lie in the middle half the pooled IQM keeps."""
    out: dict[str, list[str]] = {}
    pooled: dict[str, list[tuple[str, float]]] = {}
    for env, by_view in reports.items():
        span = score_range(env)
        if span is None or clock not in by_view:
            continue
        for row in by_view[clock].rows:
            for v in stats.normalized(np.array(row.scores), *span):
                pooled.setdefault(row.algo, []).append((env, float(v)))
    for method, pairs in pooled.items():
        pairs.sort(key=lambda p: p[1])
        cut = len(pairs) // 4  # what trim_mean(0.25) cuts from each end
        kept = {env for env, _ in pairs[cut : len(pairs) - cut]}
        gone = sorted({env for env, _ in pairs} - kept)
        if gone:
            out[method] = gone
    return out


def aggregate_lines(
    study: Study,
    result: list[Aggregate],
    reports: Any,
    clock: str,
    judged: dict[tuple[str, str], Comparison] | None = None,
) -> list[str]:
    judged = judged or {}
    if not result:
        return [
            "(no aggregate: it needs at least 2 envs with a score range in their settings "
            "file and 3 or more seeds)"
        ]
    c = study.challenger
    per_env = per_env_scores(reports, clock)
    envs = list(dict.fromkeys(e for m in per_env.values() for e in m))
    lines = [
        f"| method | envs | runs | IQM [95% CI] | P({c} > method) [95% CI] | exact p | verdict | "
        + " | ".join(envs)
        + " |",
        "|---|---:|---:|---:|---:|---:|---|" + "---:|" * len(envs),
    ]
    found = {a.algo: a for a in result}
    for method in method_order(study):
        a = found.get(method)
        if a is None:
            continue
        p = _p_text(a.p_improvement, a.p_low, a.p_high)
        cells = [_num(per_env.get(method, {}).get(e), 2) for e in envs]
        lines.append(
            f"| {method} | {a.envs} | {a.runs} | {a.iqm:.2f} [{a.iqm_low:.2f}, {a.iqm_high:.2f}] "
            f"| {p} | {verdicts.p_text(a.p_value)} | {verdicts.cell(judged.get((clock, method)))} "
            f"| {' | '.join(cells)} |"
        )
    gone = trimmed_envs(reports, clock)
    lines.append("")
    lines.append(
        "The per-env columns are each method's mean normalized final score. The IQM pools "
        "every run of every env and keeps the middle half: "
        + (
            "; ".join(f"for {m} it trims away every run of {', '.join(e)}" for m, e in gone.items())
            if gone
            else "no env is trimmed away entirely."
        )
    )
    return lines


def summary(
    study: Study, reports: dict[str, dict[str, Report]], aggregates: dict[str, list[Aggregate]]
) -> list[str]:
    """One line per env and clock: each method's final mean, P(challenger > each baseline)."""
    c = study.challenger
    order = method_order(study)
    head = ["env", "view, at", *order, *(f"P({c} > {b})" for b in study.baselines)]
    lines = [_row(head), "|---|---|" + "---:|" * (len(order) + len(study.baselines))]
    for env, by_view in reports.items():
        for view, report in by_view.items():
            mine = {r["method"]: r for r in report.records if r["env_id"] == env}
            cells = [_num(mine[m]["final_mean"]) if m in mine else "-" for m in order]
            probabilities = [
                _p_text(r["p_improvement"], r["p_ci_low"], r["p_ci_high"]) if r else "-"
                for r in (mine.get(b) for b in study.baselines)
            ]
            at = f"{CLOCKS[view].words}, {report.records[0]['at']:,.0f}"
            lines.append(_row([env, at, *cells, *probabilities]))
    for view, every in aggregates.items():
        if not every:
            continue
        found = {a.algo: a for a in every}
        cells = [f"{found[m].iqm:.2f}" if m in found else "-" for m in order]
        probabilities = [
            _p_text(a.p_improvement, a.p_low, a.p_high) if a else "-"
            for a in (found.get(b) for b in study.baselines)
        ]
        envs = max(a.envs for a in every)
        name = f"all {envs} envs (IQM of normalized scores)"
        lines.append(_row([name, CLOCKS[view].words, *cells, *probabilities]))
    return lines


def verdict_lines(study: Study, judged: Judged) -> list[str]:
    """Every comparison of the report, family by family: its effect, exact p, Holm p and
    word, and for an undecided one its power line."""
    c = study.challenger
    lines = [
        f"Each comparison of {c} against a method, by family (Holm's correction runs within "
        "one): P is P(" + c + " > method) (for success: the rates' difference, as "
        "0.5 + (ours - theirs) / 2; for the first reward: P(sooner)).",
        "",
        "| family | question | method | P | exact p | Holm p | verdict | power |",
        "|---|---|---|---:|---:|---:|---|---|",
    ]
    for x in judged.comparisons:
        if x.p_value is None:
            continue
        p = "-" if x.p_improvement is None else f"{x.p_improvement:.2f}"
        power = verdicts.power_text(x) or "-"
        lines.append(
            f"| {x.family} | {x.question} | {x.method} | {p} | {verdicts.p_text(x.p_value, 4)} "
            f"| {verdicts.p_text(x.adjusted, 4)} | {x.word} | {power} |"
        )
    if len(lines) == 4:
        return [f"(no comparison of {c} with an exact test: each needs finished runs of both)"]
    return lines


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _seeds_text(seeds: tuple[int, ...]) -> str:
    if seeds == tuple(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}-{seeds[-1]}"
    return ", ".join(map(str, seeds))


def _own_seeds_text(study: Study) -> str:
    own = [f"{env}: {_seeds_text(p.seeds)}" for env, p in study.envs.items() if p.seeds]
    return f" ({'; '.join(own)})" if own else ""


@dataclass
class Judged:
    """A study's comparisons decided: every verdict word and power line of the report."""

    comparisons: list[Comparison]
    aggregates: dict[str, list[Aggregate]]  # clock -> the aggregate's rows
    by_aggregate: dict[tuple[str, str], Comparison]  # (clock, method)
    by_sparse: dict[tuple[str, str, str], Comparison]  # (env, method, success | clock)


def judge(
    study: Study,
    reports: dict[str, dict[str, Report]],
    sparse: list[SparseRow],
    loops: dict[str, dict[str, Report]] | None = None,
) -> Judged:
    """Decide every comparison (`verdicts`): the score family and the sparse family, each
    under Holm; each score record gets its verdict fields. With `loops` (the agent-step
    reports on the loop counter), the same family is decided again with those in place
    of the agent-step ones, and a record whose word differs there says so."""
    c = study.challenger
    aggregates = {view: _aggregate(reports, view, c) for view in study.clocks}
    scores = verdicts.score_comparisons(reports, aggregates, c, study.clocks)
    rare = sparse_report.sparse_comparisons(sparse, c)
    verdicts.decide(scores + rare, c)
    for item in scores:
        if "record" in item.extra:
            record: dict[str, Any] = item.extra["record"]  # type: ignore[assignment]
            record |= verdicts.fields(item)
            record["power_text"] = verdicts.power_text(item)
    if loops:
        _note_loop_verdicts(study, reports, scores, loops, aggregates)
    by_aggregate = {(str(x.extra["clock"]), x.method): x for x in scores if "aggregate" in x.extra}
    by_sparse = {
        (x.extra["row"].env, x.method, str(x.extra["what"])): x  # type: ignore[attr-defined]
        for x in rare
    }
    return Judged(scores + rare, aggregates, by_aggregate, by_sparse)


def _aggregate(reports: dict[str, dict[str, Report]], view: str, c: str) -> list[Aggregate]:
    return aggregate([row for by_view in reports.values() for row in by_view[view].rows], c)


def _note_loop_verdicts(
    study: Study,
    reports: dict[str, dict[str, Report]],
    scores: list[Comparison],
    loops: dict[str, dict[str, Report]],
    aggregates: dict[str, list[Aggregate]],
) -> None:
    """Decide the score family with the loop counter as the agent-step clock; mark the
    agent-step records (of `scores`, the family as decided) whose word differs there."""
    c = study.challenger
    swapped = {
        env: {**by_clock, "agent_steps": loops[env]["loop_steps"]}
        for env, by_clock in reports.items()
    }
    swapped_aggregates = {**aggregates, "agent_steps": _aggregate(swapped, "agent_steps", c)}
    shadow = verdicts.score_comparisons(swapped, swapped_aggregates, c, study.clocks)
    verdicts.decide(shadow, c)
    for ours, theirs in zip(scores, shadow, strict=True):
        record = ours.extra.get("record")
        if record is None or ours.question.endswith("env steps"):
            continue
        loop_record: dict[str, Any] = theirs.extra["record"]  # type: ignore[assignment]
        record["loop_at"] = loop_record["at"]  # type: ignore[index]
        record["loop_p_value"] = theirs.p_value  # type: ignore[index]
        record["loop_p_adjusted"] = theirs.adjusted  # type: ignore[index]
        same = theirs.word == record["verdict"]  # type: ignore[index]
        record["loop_verdict"] = None if same else theirs.word  # type: ignore[index]


def _introduction(study: Study) -> list[str]:
    """The report's title and how to read it: seeds, scores, verdicts, tests, intervals,
    power and the clocks."""
    c = study.challenger
    families = "; ".join(f"{name}: {what}" for name, what in verdicts.FAMILIES.items())
    return [
        f"# Study {study.name}: the report",
        "",
        f"Written by `mddpg study report {study.path.name}` from the study's databases. "
        f"Deterministic evaluation returns over seeds {_seeds_text(study.seeds)}"
        f"{_own_seeds_text(study)}. A run's score at a point of a clock is its last "
        "evaluation at or before it (a return its policy had, never a blend of two). "
        f'A verdict is "{c} better" or "{c} worse" only where the exact test\'s p, after '
        f"Holm's correction over its family, is below {verdicts.ALPHA} (the families, one "
        f"per claim of the paper: {families}); the bootstrap interval of P({c} > method) "
        "stays beside it as the effect size. Exact p is the two-sided exact permutation "
        f"test of P({c} > method) = 0.5 (of the aggregate: stratified by env); Holm p is "
        "it adjusted. Intervals are percentile bootstraps, counted exactly over every "
        f"distinct resample up to {stats.EXACT_VALUES} seeds (else {stats.RESAMPLES:,} "
        "resamples), so their ends do not move in the second decimal. An undecided "
        f"comparison gets the seeds per method that would give it {verdicts.POWER:.0%} "
        "power at its observed effect (the observed scores resampled with replacement, "
        f"{verdicts.RESAMPLES:,} times per seed count, each tested with the Mann-Whitney "
        "normal approximation at the level Holm would test it at next). Agent steps are "
        "each agent's own experience, env steps / agents; where a verdict differs on the "
        "loop counter (one step of the slowest agent counted for every agent), its row "
        "says so. The last-quarter mean is each run's mean evaluation return over the last "
        "quarter of its evaluations (less noisy than the final one).",
    ]


def _view_section(
    study: Study,
    reports: dict[str, dict[str, Report]],
    judged: Judged,
    view: str,
    records: list[dict[str, Any]],
) -> list[str]:
    """One clock's section: each env's table, then the aggregate's; their records are
    added to `records`."""
    md = ["", f"## {VIEWS[view]}", ""]
    for env, by_view in reports.items():
        report = by_view[view]
        at = report.records[0]["at"]
        head = f"### {env} at {at:,.0f} {CLOCKS[view].words}"
        md += [head, "", *env_table(study, report, env), ""]
        records += report.records
    aggregates = judged.aggregates
    md += [
        "### All envs: normalized score (0: a random policy, 1: the stated best return)",
        "",
        *aggregate_lines(study, aggregates[view], reports, view, judged.by_aggregate),
    ]
    algos = {m: study.methods[m].algo for m in study.methods}
    for record in aggregate_records(aggregates[view], view, algos):
        found = judged.by_aggregate.get((view, record["method"]))
        records.append(record | (verdicts.fields(found) if found is not None else {}))
    return md


def markdown(
    study: Study,
    reports: dict[str, dict[str, Report]],
    judged: Judged,
    extra: list[str],
    empty: list[str] | None = None,
) -> tuple[str, list[dict[str, Any]]]:
    """The report's text and records; `empty`: the envs and methods with no runs (see
    `empty_methods`), said at the top."""
    md = _introduction(study)
    missing = [
        f"{env} {row.algo} {row.seeds} of {len(study.seeds_of(env))}"
        for env, by_view in reports.items()
        for row in next(iter(by_view.values())).rows
        if row.seeds < len(study.seeds_of(env))
    ]
    if missing:
        md += [
            "",
            "In progress: these methods have fewer finished seeds than their env's study "
            f"seeds so far: {'; '.join(missing)}.",
        ]
    if empty:
        md += ["", "Not in this report (no runs): " + "; ".join(empty) + "."]
    aggregates = judged.aggregates
    md += ["", "## Summary", "", *summary(study, reports, aggregates)]
    md += ["", "## Verdicts", "", *verdict_lines(study, judged)]
    records: list[dict[str, Any]] = []
    for view in study.clocks:
        md += _view_section(study, reports, judged, view, records)
    if any(r.get("ci_quality") == "rough" for r in records):
        md += ["", ROUGH_WHY.replace(ROUGH, "A seed count marked " + ROUGH + ":", 1)]
    while extra and extra[0] == "":
        extra = extra[1:]
    if extra:
        md += ["", *extra]
    return "\n".join(md) + "\n", records


# ------------------------------------------------------------------- on its back
def on_its_back(study: Study, g: EnvGroup) -> list[str]:
    """HalfCheetah: the share of each run's final evaluation steps spent upside down (the
    torso pitched past 90 degrees), read from the evaluation episodes stored with the run
    (recorded as it evaluated, or by `mddpg db backfill`); the paper says the OU agent
    flips on its back while the others run. No simulation here: the table is the same on
    any CPU."""
    shares: dict[str, list[tuple[int, float | None]]] = {}
    backfilled: set[str] = set()
    refilled = 0  # runs whose final evaluation a backfill re-simulated
    for run in sorted(g.run_rows(), key=lambda r: r.seed):
        episodes = g.store.eval_episodes(run.id)
        last = [e for e in episodes if episodes and e.evaluation == episodes[-1].evaluation]
        values = [e.upside_down for e in last if e.upside_down is not None]
        share = float(np.mean(values)) if values else None
        backfilled |= {e.backfill_cpu for e in last if e.backfill_cpu}
        refilled += any(e.backfill_cpu for e in last)
        shares.setdefault(g.methods[run.id], []).append((run.seed, share))
    seeds = sorted({seed for runs in shares.values() for seed, _ in runs})
    source = "recorded as each run evaluated"
    if backfilled:
        source += (
            f", except for {refilled} of the {len(g.methods)} runs, which predate stored "
            "evaluation episodes: re-simulated from their final policies after training on "
            + ", ".join(sorted(backfilled))
            + " (`mddpg db backfill`)"
        )
    lines = [
        f"## {g.env}: on its back",
        "",
        "The paper says the OU agent flips on its back while the parameter-noise agents run. "
        "Share of the steps of each run's final evaluation (its episodes together) spent "
        f"upside down (torso pitched past 90 degrees), {source}; a run is mostly on its "
        "back above 50% (-: no episodes stored; `mddpg db backfill` adds them):",
        "",
        f"| method | {' | '.join(f'seed {s}' for s in seeds)} | runs mostly on its back |",
        f"|---|{'---:|' * len(seeds)}---:|",
    ]
    for method in [m for m in method_order(study) if m in shares]:
        by_seed = dict(shares[method])
        cells = [f"{v:.0%}" if (v := by_seed.get(s)) is not None else "-" for s in seeds]
        known = [v for _, v in shares[method] if v is not None]
        mostly = sum(v > 0.5 for v in known)
        lines.append(f"| {method} | {' | '.join(cells)} | {mostly}/{len(known)} |")
    return lines


def write(
    study: Study, found: dict[str, EnvGroup], out: Path, *, frames: bool = True
) -> tuple[str, list[dict[str, Any]], list[Path]]:
    """report.md, report.json and the figures into `out`; returns the markdown, the
    records and the files written."""
    out.mkdir(parents=True, exist_ok=True)
    reports = build(study, found)
    loops = build(study, found, ("loop_steps",)) if "agent_steps" in study.clocks else None
    rows = sparse_report.sparse_rows(found, study.challenger, study.clocks)
    judged = judge(study, reports, rows, loops)
    strip_env = study.report.frames
    extra: list[str] = []
    if strip_env in found and strip_env is not None and strip_env.startswith("HalfCheetah"):
        extra = on_its_back(study, found[strip_env])
    if strip_env in found and strip_env is not None:
        from mddpg_cli.study_file import short

        extra += [
            "",
            f"The frame strip ({short(strip_env)}_frames.png) is the one figure that "
            "re-simulates: each method's first seed's final policy, played here, so on "
            "another CPU its frames can differ; no table of this report comes from it.",
        ]
    # The paper's other claims: sparse rewards (envs with a goal) and variance.
    sparse = sparse_report.sparse_lines(study, rows, judged.by_sparse)
    extra += (["", *sparse] if extra and sparse else sparse) + [
        "",
        *variance.variance_lines(study, found),
    ]
    text, records = markdown(study, reports, judged, extra, empty_methods(study, found))
    records = [{k: v for k, v in r.items() if k != "power_text"} for r in records]
    records += sparse_report.sparse_records(study, rows, judged.by_sparse)
    records += variance.variance_records(study, found)
    files = [out / "report.md", out / "report.json"]
    files[0].write_text(text)
    files[1].write_text(json.dumps(records, indent=1) + "\n")
    for clock in study.clocks:
        path = out / f"figure4_{clock}.png"
        at = {env: by_clock[clock].records[0]["at"] for env, by_clock in reports.items()}
        figures.figure4(study, found, at, clock, path)
        files.append(path)
    if figures.sigma_figure(study, found, out / "sigma.png"):
        files.append(out / "sigma.png")
    order = method_order(study)
    if figures.found_reward_figure(found, out / "found_reward.png", study.clocks, order):
        files.append(out / "found_reward.png")
    if frames and strip_env is not None and strip_env in found:
        from mddpg_cli.study_file import short

        path = out / f"{short(strip_env)}_frames.png"
        figures.frame_strip(study, found[strip_env], path)
        files.append(path)
    return text, records, files
