"""The `mddpg` command line (Typer). It holds no algorithm: it parses, calls, prints.

stdout carries results (tables, run ids); progress and errors go to stderr.
Every `MddpgError` is caught in one place (`guarded`) and printed as one line.
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Callable
from typing import Annotated, Any, NoReturn, TypeVar

import typer
from sqlalchemy.exc import SQLAlchemyError
from typer.core import TyperCommand, TyperGroup

from mddpg_cli import __version__
from mddpg_cli.errors import MddpgError

F = TypeVar("F", bound=Callable[..., Any])


def _flags_without_type(params: list[Any]) -> list[Any]:
    """Typer's help shows `<bool>` after a flag although a flag takes no value; blank it."""
    for param in params:
        if getattr(param, "is_flag", False):
            param.metavar = ""
    return params


class Command(TyperCommand):
    """A command whose flags (--help, --render, ...) show no value type in --help."""

    def get_params(self, ctx: Any) -> list[Any]:
        return _flags_without_type(super().get_params(ctx))


class OneLineErrors(TyperGroup):
    """Usage errors (a bad type, an unknown option) as one line and exit code 1, like
    every other error."""

    def get_params(self, ctx: Any) -> list[Any]:
        return _flags_without_type(super().get_params(ctx))

    def main(self, *args: Any, **kwargs: Any) -> Any:
        standalone = kwargs.pop("standalone_mode", True)
        try:
            code = super().main(*args, **{**kwargs, "standalone_mode": False})
        except Exception as exc:
            if type(exc).__name__ == "NoArgsIsHelpError":
                sys.exit(0)  # bare `mddpg`: the help is printed already; asking for it is fine
            # Typer's vendored Click usage errors carry `format_message` and `exit_code`.
            if not standalone or not hasattr(exc, "format_message"):
                raise
            context = getattr(exc, "ctx", None)
            where = f" (see {context.command_path} --help)" if context is not None else ""
            message = exc.format_message()
            if context is not None and hasattr(exc, "option_name"):  # Click's NoSuchOption
                message = _no_such_option(exc.option_name, context.command)
            message = _choice_message(exc) or _range_message(exc) or message
            typer.secho(f"error: {message}{where}", err=True, fg=typer.colors.RED)
            sys.exit(1)  # every mistake exits 1, whoever finds it (the parser or the command)
        if standalone:
            sys.exit(code if isinstance(code, int) else 0)
        return code


def _choice_message(exc: Exception) -> str | None:
    """`--format must be table, json or csv` for a value outside an option's choices, in
    place of the library's wording (`Value error, 'xml' is not one of 'table', ...`)."""
    import re

    found = re.search(r"is not one of (.+?)\.?$", str(getattr(exc, "message", "")))
    opts = [o for o in getattr(getattr(exc, "param", None), "opts", []) if o.startswith("--")]
    choices = re.findall(r"'([^']*)'", found.group(1)) if found else []
    if len(choices) < 2 or not opts:
        return None
    return f"{opts[0]} must be {', '.join(choices[:-1])} or {choices[-1]}"


def _range_message(exc: Exception) -> str | None:
    """`--seeds must be at least 1` for a value outside an option's bounds (its `min=` or
    `max=`), in place of the library's `Input should be greater than or equal to 1`."""
    import re

    found = re.search(
        r"should be (greater than or equal to|greater than|less than or equal to|less than) "
        r"(\S+?)\.?$",
        str(getattr(exc, "message", "")),
    )
    opts = [o for o in getattr(getattr(exc, "param", None), "opts", []) if o.startswith("--")]
    if found is None or not opts:
        return None
    words = {
        "greater than or equal to": "at least",
        "greater than": "greater than",
        "less than or equal to": "at most",
        "less than": "less than",
    }
    return f"{opts[0]} must be {words[found.group(1)]} {found.group(2)}"


def _no_such_option(typed: str, command: Any) -> str:
    """Click's "did you mean" ranks by shared letters (`--lr` -> `--algo`); name the
    command's options closest in words and spelling instead (`--lr` -> `--actor-lr`)."""
    import re

    from mddpg_cli.suggest import did_you_mean

    if re.fullmatch(r"-\d+", typed):  # a negative run id reads as an option
        return f"{typed} is not a run id: run ids are 1 or more (`mddpg runs` lists them)"
    options = [o for p in command.params for o in (*p.opts, *p.secondary_opts)]
    hint = did_you_mean(typed, [o for o in options if o.startswith("--")])
    return f"no such option: {typed}" + (f"; {hint}" if hint else "")


app = typer.Typer(
    cls=OneLineErrors,
    name="mddpg",
    help="Train and compare DDPG, DDPG + parameter noise and Multi-DDPG; every run goes to SQL.",
    no_args_is_help=True,
    rich_markup_mode="markdown",  # help paragraphs reflow; `code` stands out
    pretty_exceptions_enable=False,
)


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"mddpg {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_print_version, is_eager=True, help="Print the version and exit."
        ),
    ] = False,
) -> None:
    """The options of `mddpg` itself (its help text is the app's)."""


def _fail(message: str) -> NoReturn:
    typer.secho(f"error: {message}", err=True, fg=typer.colors.RED)
    raise typer.Exit(1) from None


def _quiet_stdout() -> None:
    """Point stdout at /dev/null, so flushing it at exit cannot fail again."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())


def _database_error(exc: BaseException) -> BaseException | None:
    """The database's error behind `exc` (itself, or what caused it), else None."""
    import sqlite3

    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, SQLAlchemyError | sqlite3.Error):
            return seen
        seen = seen.__cause__ or seen.__context__
    return None


def guarded(fn: F) -> F:
    """Turn a user error into one line on stderr and exit code 1 (130 on Ctrl-C)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            result = fn(*args, **kwargs)
            sys.stdout.flush()  # a reader that stopped early fails here, not at exit
            return result
        except MddpgError as exc:
            _fail(str(exc))
        except BrokenPipeError:  # the reader of stdout stopped (`mddpg export --out - | head`)
            _quiet_stdout()
            raise typer.Exit(0) from None
        except (SQLAlchemyError, OSError) as exc:  # pandas' reader wraps a database's in one
            cause = _database_error(exc)
            if cause is None:  # e.g. a checkpoint or figure that cannot be written
                assert isinstance(exc, OSError)
                _fail(f"cannot write {exc.filename or 'a file'}: {exc.strerror or exc}")
            from mddpg_cli.database import damaged, recover_hint

            reason = damaged(cause)
            if reason is not None:
                _fail(f"the --db file (DB) is damaged (SQLite: {reason}); {recover_hint('DB')}")
            reason = str(getattr(cause, "orig", None) or cause).splitlines()[0]
            _fail(  # e.g. a read-only file, a full disk, a lost server
                f"database error: {reason}; check that --db is writable, its disk has "
                "space and its server is up"
            )
        except KeyboardInterrupt:
            typer.secho("interrupted", err=True, fg=typer.colors.YELLOW)
            raise typer.Exit(130) from None

    return wrapper  # type: ignore[return-value]


def _register() -> None:
    from mddpg_cli.commands import (
        compare,
        dashboard,
        db,
        export,
        export_policy,
        plot,
        replay,
        runs,
        study,
        train,
    )

    app.command("train", help=train.HELP, cls=Command)(guarded(train.command()))
    app.command("runs", cls=Command)(guarded(runs.runs))
    app.command("groups", cls=Command)(guarded(runs.groups))
    app.command("show", cls=Command)(guarded(runs.show))
    app.command("plot", cls=Command)(guarded(plot.plot))
    app.command("export", cls=Command)(guarded(export.export))
    app.command("replay", cls=Command)(guarded(replay.replay))
    app.command("export-policy", cls=Command)(guarded(export_policy.export_policy))
    app.command("compare", cls=Command)(guarded(compare.compare))
    app.command("dashboard", help=dashboard.HELP, cls=Command)(guarded(dashboard.dashboard))
    schema = typer.Typer(help=db.HELP, no_args_is_help=True)
    schema.command("current", cls=Command)(guarded(db.current))
    schema.command("upgrade", help=db.UPGRADE_HELP, cls=Command)(guarded(db.upgrade))
    schema.command("backfill", help=db.BACKFILL_HELP, cls=Command)(guarded(db.backfill))
    app.add_typer(schema, name="db")
    studies = typer.Typer(help=study.HELP, no_args_is_help=True)
    studies.command("tune", cls=Command)(guarded(study.tune))
    studies.command("run", cls=Command)(guarded(study.run))
    studies.command("report", cls=Command)(guarded(study.report))
    studies.command("plan", help=study.PLAN_HELP, cls=Command)(guarded(study.plan))
    app.add_typer(studies, name="study")


_register()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
