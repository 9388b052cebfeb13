"""The `mddpg` command line (Typer). It holds no algorithm: it parses, calls, prints.

stdout carries results (tables, run ids); progress and errors go to stderr.
Every `MddpgError` is caught in one place (`guarded`) and printed as one line.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

import typer

from mddpg_cli.errors import MddpgError

F = TypeVar("F", bound=Callable[..., Any])

app = typer.Typer(
    name="mddpg",
    help="Train and compare DDPG, DDPG + parameter noise and Multi-DDPG; every run goes to SQL.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def guarded(fn: F) -> F:
    """Turn a user error into one line on stderr and exit code 1 (130 on Ctrl-C)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except MddpgError as exc:
            typer.secho(f"error: {exc}", err=True, fg=typer.colors.RED)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            typer.secho("interrupted", err=True, fg=typer.colors.YELLOW)
            raise typer.Exit(130) from None

    return wrapper  # type: ignore[return-value]


def _register() -> None:
    from mddpg_cli.commands import compare, export, plot, replay, runs, train

    app.command("train", help=train.HELP)(guarded(train.command()))
    app.command("runs")(guarded(runs.runs))
    app.command("show")(guarded(runs.show))
    app.command("plot")(guarded(plot.plot))
    app.command("export")(guarded(export.export))
    app.command("replay")(guarded(replay.replay))
    app.command("compare")(guarded(compare.compare))


_register()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
