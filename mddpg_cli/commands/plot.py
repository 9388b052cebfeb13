"""`mddpg plot`: the Figure-4 style figure of stored runs."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from mddpg_cli.axes import Y_AXES
from mddpg_cli.commands.options import (
    DEFAULT_DB,
    AlgoOption,
    DbOption,
    EnvOption,
    GroupOption,
    RunIdsArgument,
    XAxis,
    announce_figure,
    beside_db,
)
from mddpg_cli.commands.select import select_runs
from mddpg_cli.outputs import file_name
from mddpg_cli.store import Store

YAxis = StrEnum("YAxis", {k: k for k in Y_AXES})  # type: ignore[misc]


def plot(
    run_ids: RunIdsArgument = None,
    group: GroupOption = None,
    env: EnvOption = None,
    algo: AlgoOption = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="Output file: .png, .svg or .pdf. Without it, beside the database: "
            "GROUP.png (figure.png without --group), -Y-X before .png off the default axes.",
        ),
    ] = None,
    x: Annotated[XAxis, typer.Option("--x", help="x-axis clock.")] = XAxis.env_steps,  # type: ignore[attr-defined]
    y: Annotated[YAxis, typer.Option("--y", help="What to plot.")] = YAxis.eval,  # type: ignore[attr-defined]
    smooth: Annotated[
        int, typer.Option("--smooth", min=1, help="Moving-average window in points (1: none).")
    ] = 1,
    by: Annotated[
        list[str] | None,
        typer.Option(
            "--by",
            help="Split each method's runs into lines by these settings (repeatable or a "
            "comma list, e.g. --by ou_sigma,hidden). Default: by every learning setting "
            "that differs among the runs; runs that differ in more than their seed are "
            "never averaged.",
        ),
    ] = None,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Write the Figure-4 plot: one panel per env, one line per method and setting, the mean
    over seeds with a 95% band."""
    from mddpg_cli import curves, plots  # matplotlib and scipy load only when plotting

    keys = curves.grouping_keys(by) if by else None
    y_axis, clock = str(y.value), str(x.value)
    if out is None:  # beside the database, as compare --report's figure
        axes = "" if (y_axis, clock) == ("eval", "env_steps") else f"-{y_axis}-{clock}"
        name = file_name(group) if group else "figure"
        out = beside_db(db, f"{name}{axes}.png")
    plots.check_output(out)
    store = Store(db, create=False)
    ids = select_runs(store, run_ids, group=group, env=env, algo=algo)
    drawn = curves.lines(store, ids, y=y_axis, x=clock, window=smooth, by=keys)
    fig = plots.draw(drawn, y=y_axis, x=clock)
    announce_figure(out)
    typer.echo(str(plots.write(fig, out)))
