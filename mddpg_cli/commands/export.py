"""`mddpg export`: a table of stored runs to CSV or Parquet through pandas, or with
`--tensorboard DIR` their curves as TensorBoard event files (see `mddpg_cli.tensorboard`).

Every row names its run (env, algo, seed, group, name), so one file stands alone.
"""

from __future__ import annotations

import sys
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from mddpg_cli.commands.options import (
    DEFAULT_DB,
    AlgoOption,
    DbOption,
    EnvOption,
    GroupOption,
    RunIdsArgument,
    given,
)
from mddpg_cli.commands.select import select_runs
from mddpg_cli.errors import MddpgError
from mddpg_cli.models import TABLES
from mddpg_cli.outputs import check_output_file
from mddpg_cli.store import Store, read_frame

TableName = StrEnum("TableName", {k: k for k in TABLES})  # type: ignore[misc]
RUN_COLUMNS = ["run_id", "env_id", "algo", "seed", "group_name", "name"]


def export(
    ctx: typer.Context,
    run_ids: RunIdsArgument = None,
    group: GroupOption = None,
    env: EnvOption = None,
    algo: AlgoOption = None,
    table: Annotated[
        TableName,
        typer.Option(
            "--table", help="Which rows: runs, episodes, agents (per-agent returns) or evals."
        ),
    ] = TableName.evals,  # type: ignore[attr-defined]
    out: Annotated[
        Path, typer.Option("--out", help="Output file: .csv or .parquet; - writes CSV to stdout.")
    ] = Path("export.csv"),
    tensorboard: Annotated[
        Path | None,
        typer.Option(
            "--tensorboard",
            metavar="<dir>",
            help="Instead of a table, write the runs' curves as TensorBoard event files "
            "into this directory: one folder per run, [GROUP/]ENV/METHOD/seedSEED-runID, "
            "whose old event files are replaced (so exporting again never doubles a "
            "curve). Takes no --table or --out.",
        ),
    ] = None,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Export one table of the selected runs (CSV or Parquet), or their curves for
    TensorBoard (--tensorboard DIR)."""
    if tensorboard is not None:
        typed = [f"--{name}" for name in ("table", "out") if given(ctx, name)]
        if typed:
            raise MddpgError(
                f"--tensorboard writes event files, not a table; drop {' and '.join(typed)}."
            )
        _export_events(tensorboard, db, run_ids, group, env, algo)
        return
    to_stdout = str(out) == "-"
    if not to_stdout:
        check_output_file(out, "--out", (".csv", ".parquet"))
    store = Store(db, create=False)
    ids = select_runs(store, run_ids, group=group, env=env, algo=algo)
    frame = read_frame(store, str(table.value), ids)
    if table.value != "runs":
        runs = read_frame(store, "runs", ids)[RUN_COLUMNS]
        frame = runs.merge(frame, on="run_id", how="right")
    if to_stdout:
        frame.to_csv(sys.stdout, index=False)
        typer.echo(f"{len(frame)} rows", err=True)
        return
    if out.suffix.lower() == ".csv":
        frame.to_csv(out, index=False)
    else:
        try:
            frame.to_parquet(out, index=False)
        except ImportError:
            raise MddpgError(
                "writing Parquet needs pyarrow; `pip install pyarrow` or use .csv."
            ) from None
    typer.echo(f"{out} ({len(frame)} rows)")


def _export_events(
    folder: Path,
    db: str,
    run_ids: list[int] | None,
    group: str | None,
    env: str | None,
    algo: str | None,
) -> None:
    from mddpg_cli import tensorboard

    tensorboard.require()  # before anything is read or made
    store = Store(db, create=False)
    ids = select_runs(store, run_ids, group=group, env=env, algo=algo)
    root = tensorboard.prepare(folder)
    points = tensorboard.export(store, ids, root)
    typer.echo(f"{root} ({len(ids)} run folder(s), {points} scalars)")
