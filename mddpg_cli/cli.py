"""The `mddpg` command line (Typer). It holds no algorithm: it parses, calls, prints.

stdout carries results (tables, run ids); progress and errors go to stderr.
Every `MddpgError` is caught in one place (`guarded`) and printed as one line.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import Any, NoReturn, TypeVar

import typer
from sqlalchemy.exc import SQLAlchemyError
from typer.core import TyperGroup

from mddpg_cli.errors import MddpgError

F = TypeVar("F", bound=Callable[..., Any])


class OneLineErrors(TyperGroup):
    """Usage errors (a bad type, an unknown option) as one line, like every other error."""

    def main(self, *args: Any, **kwargs: Any) -> Any:
        standalone = kwargs.pop("standalone_mode", True)
        try:
            code = super().main(*args, **{**kwargs, "standalone_mode": False})
        except Exception as exc:
            # Typer's vendored Click usage errors carry `format_message` and `exit_code`.
            if not standalone or not hasattr(exc, "format_message"):
                raise
            context = getattr(exc, "ctx", None)
            where = f" (see {context.command_path} --help)" if context is not None else ""
            message = exc.format_message()
            if context is not None and hasattr(exc, "option_name"):  # Click's NoSuchOption
                message = _no_such_option(exc.option_name, context.command)
            typer.secho(f"error: {message}{where}", err=True, fg=typer.colors.RED)
            sys.exit(getattr(exc, "exit_code", 2))
        if standalone:
            sys.exit(code if isinstance(code, int) else 0)
        return code


def _no_such_option(typed: str, command: Any) -> str:
    """Click's "did you mean" ranks by shared letters (`--lr` -> `--algo`); name the
    command's options closest in words and spelling instead (`--lr` -> `--actor-lr`)."""
    from mddpg_cli.suggest import close_names

    options = [o for p in command.params for o in (*p.opts, *p.secondary_opts)]
    close = close_names(typed, [o for o in options if o.startswith("--")])
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    return f"no such option: {typed}{hint}"


app = typer.Typer(
    cls=OneLineErrors,
    name="mddpg",
    help="Train and compare DDPG, DDPG + parameter noise and Multi-DDPG; every run goes to SQL.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _fail(message: str) -> NoReturn:
    typer.secho(f"error: {message}", err=True, fg=typer.colors.RED)
    raise typer.Exit(1) from None


def guarded(fn: F) -> F:
    """Turn a user error into one line on stderr and exit code 1 (130 on Ctrl-C)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except MddpgError as exc:
            _fail(str(exc))
        except SQLAlchemyError as exc:  # e.g. a read-only file, a full disk, a lost server
            reason = str(getattr(exc, "orig", None) or exc).splitlines()[0]
            _fail(
                f"database error: {reason}; check that --db is writable, its disk has "
                "space and its server is up"
            )
        except OSError as exc:  # e.g. a checkpoint or figure that cannot be written
            _fail(f"cannot write {exc.filename or 'a file'}: {exc.strerror or exc}")
        except KeyboardInterrupt:
            typer.secho("interrupted", err=True, fg=typer.colors.YELLOW)
            raise typer.Exit(130) from None

    return wrapper  # type: ignore[return-value]


def _register() -> None:
    from mddpg_cli.commands import compare, export, export_policy, plot, replay, runs, train

    app.command("train", help=train.HELP)(guarded(train.command()))
    app.command("runs")(guarded(runs.runs))
    app.command("show")(guarded(runs.show))
    app.command("plot")(guarded(plot.plot))
    app.command("export")(guarded(export.export))
    app.command("replay")(guarded(replay.replay))
    app.command("export-policy")(guarded(export_policy.export_policy))
    app.command("compare")(guarded(compare.compare))


_register()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
