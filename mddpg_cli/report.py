"""The comparison table of a group: per env x method over seeds, from the store."""

from __future__ import annotations

from rich.table import Table

from mddpg_cli import stats
from mddpg_cli.errors import MddpgError
from mddpg_cli.experiments import threshold
from mddpg_cli.store import RunFilter, Store, read_frame

CHALLENGER = "multi"


def _fmt(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def group_report(store: Store, group: str) -> tuple[Table, list[int]]:
    runs = store.runs(RunFilter(group=group))
    if not runs:
        raise MddpgError(
            f"no runs in group {group!r} in {store.target}; `mddpg runs` lists the groups."
        )
    ids = [r.id for r in runs]
    run_frame = read_frame(store, "runs", ids)
    evals = read_frame(store, "evals", ids)
    finished = run_frame[run_frame["status"] == "finished"]
    thresholds = {env: threshold(env) for env in run_frame["env_id"].unique()}
    rows = stats.summarize(finished, evals, thresholds)
    if not rows:
        raise MddpgError(f"group {group!r} has no finished run with an evaluation yet.")
    table = Table(
        title=f"group {group}: final deterministic eval return over seeds "
        f"({len(finished)}/{len(runs)} runs finished)"
    )
    for column in (
        "env",
        "method",
        "seeds",
        "final mean",
        "95% CI",
        "IQM",
        "AUC",
        "steps to threshold",
        f"P({CHALLENGER} > method) [95% CI]",
    ):
        table.add_column(column, justify="left" if column in ("env", "method") else "right")
    for row in rows:
        if row.threshold is None:
            reach = "-"
        elif row.reached == 0:
            reach = f"not reached ({_fmt(row.threshold, 0)})"
        else:
            reach = (
                f"{row.steps_to_threshold:.0f} ({row.reached}/{row.seeds} >= {row.threshold:.0f})"
            )
        table.add_row(
            row.env,
            row.algo,
            str(row.seeds),
            _fmt(row.final_mean),
            f"[{_fmt(row.ci_low)}, {_fmt(row.ci_high)}]",
            _fmt(row.iqm),
            _fmt(row.auc),
            reach,
            _improvement(finished, evals, row.env, row.algo),
        )
    return table, ids


def _improvement(runs, evals, env: str, algo: str) -> str:  # type: ignore[no-untyped-def]
    if algo == CHALLENGER:
        return "-"
    mine = stats.final_scores(runs, evals, env, CHALLENGER)
    theirs = stats.final_scores(runs, evals, env, algo)
    if not len(mine) or not len(theirs):
        return "-"
    p = stats.probability_of_improvement(mine, theirs)
    low, high = stats.probability_of_improvement_ci(mine, theirs)
    return f"{p:.2f} [{low:.2f}, {high:.2f}]"
