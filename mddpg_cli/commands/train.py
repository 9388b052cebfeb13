"""`mddpg train`: one run of one method on one env, stored in the run database.

Its hyper-parameter options are generated from `TrainConfig`'s fields, so the CLI,
experiment files and the stored config always name the same settings.
"""

from __future__ import annotations

import dataclasses
import inspect
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from mddpg_cli.commands.grid_run import fewer_threads, machine_load, parse_sets, threads_that_fit
from mddpg_cli.commands.options import DEFAULT_DB, TENSORBOARD_HELP, DbOption, stdout_console
from mddpg_cli.config import FIELDS, field_type
from mddpg_cli.errors import MddpgError

if TYPE_CHECKING:
    from mddpg_cli.config import TrainConfig
    from mddpg_cli.records import Progress as Progress_
    from mddpg_cli.records import TrainResult
    from mddpg_cli.run import Run

HELP = (
    "Train one run: --algo ddpg | ddpg-param | multi on --env ENV_ID for --steps total "
    "env steps. Prints the run id and a summary; everything goes to the database. "
    "The defaults below are mddpg's: the env's settings file goes over them, --config "
    "over that, and the options given over all."
)

# Options shown first in --help; the rest are grouped as hyper-parameters.
_MAIN = ("algo", "env", "steps", "seed", "agents", "device", "threads")
_NO = "no_"  # prefix of the parameters of the hidden --no-SWITCH options


def _setting_parameters(name: str) -> list[inspect.Parameter]:
    """The option of one config field (a switch also gets a hidden --no-SWITCH)."""
    f = FIELDS[name]
    kind = field_type(name)
    flag = "--" + name.replace("_", "-")
    choices = f.metadata["choices"]
    text = f.metadata["help"]
    if kind is bool:
        text += f" {flag.replace('--', '--no-', 1)} turns it off again (over --config)."
    metavar = f"<{'|'.join(choices)}>" if choices else None
    if metavar and len(metavar) > 24:  # too wide for the options' column: the help lists them
        metavar = "<str>"
    option = typer.Option(
        flag,
        help=text,
        metavar=metavar,
        rich_help_panel="Run" if name in _MAIN else "Hyper-parameters",
    )
    # The real default shows as [default: x] like every other option's; `train` keeps
    # only the options given on the command line, so an experiment file still applies.
    params = [
        inspect.Parameter(
            name,
            inspect.Parameter.KEYWORD_ONLY,
            default=f.default,
            annotation=Annotated[kind, option],
        )
    ]
    if kind is bool:  # hidden: a second column of --no-... would squeeze the help text
        negative = typer.Option(flag.replace("--", "--no-", 1), hidden=True)
        params.append(
            inspect.Parameter(
                _NO + name,
                inspect.Parameter.KEYWORD_ONLY,
                default=False,
                annotation=Annotated[bool, negative],
            )
        )
    return params


def _run_option(name: str, kind: Any, default: Any, flag: str, **option: Any) -> inspect.Parameter:
    """A keyword option of the Run panel: `name` of type `kind`, given as `flag`."""
    annotation = Annotated[kind, typer.Option(flag, rich_help_panel="Run", **option)]
    return inspect.Parameter(
        name, inspect.Parameter.KEYWORD_ONLY, default=default, annotation=annotation
    )


def _fixed_parameters() -> list[inspect.Parameter]:
    """The options that are no config field: where settings come from, and the run's own."""
    return [
        _run_option(
            "config_file", Path | None, None, "--config",
            help="Settings file (TOML) over the env's; CLI options override it. A bare "
            "name such as half_cheetah is one of the shipped env files.",
        ),
        _run_option(
            "no_env_settings", bool, False, "--no-env-settings",
            help="Leave out the env's shipped settings file (the one compare uses, e.g. "
            "inverted_pendulum.toml), which otherwise applies under --config and the CLI "
            "options.",
        ),
        # Hidden like every --no-SWITCH: a second flag column would squeeze the help text.
        _run_option("env_settings", bool, False, "--env-settings", hidden=True),
        _run_option(
            "overrides", list[str] | None, None, "--set",
            help="A setting as KEY=VALUE (repeatable), as compare and study run take it, "
            "e.g. --set critic_layer_norm=true; the same as its option.",
        ),
        inspect.Parameter(
            "db", inspect.Parameter.KEYWORD_ONLY, default=DEFAULT_DB, annotation=DbOption
        ),
        _run_option(
            "tensorboard", Path | None, None, "--tensorboard", metavar="<dir>",
            help=TENSORBOARD_HELP,
        ),
        _run_option("name", str | None, None, "--name", help="A label stored with the run."),
        _run_option(
            "resume", int | None, None, "--resume",
            help="Continue interrupted run RUN_ID to its budget from its last checkpoint; "
            "with --steps N, continue it (finished too, if trained with --keep-checkpoint) "
            "to that larger budget. Takes no other setting.",
        ),
    ]  # fmt: skip


def command() -> Any:
    """The `train` command function, with one keyword option per config field."""

    def train(ctx: typer.Context, **kwargs: Any) -> None:
        config_file = kwargs.pop("config_file")
        env_settings, no_env_settings = kwargs.pop("env_settings"), kwargs.pop("no_env_settings")
        if env_settings and no_env_settings:
            raise MddpgError("give --env-settings or --no-env-settings, not both.")
        env_given = _given(ctx, "env_settings") or _given(ctx, "no_env_settings")
        db = kwargs.pop("db")
        tensorboard = kwargs.pop("tensorboard")
        name = kwargs.pop("name")
        resume = kwargs.pop("resume")
        sets = parse_sets(kwargs.pop("overrides") or [], grid=False)
        typed = {k for k in kwargs if _given(ctx, k)}
        settings = {k: kwargs[k] for k in typed if k in FIELDS}
        for key in sets.keys() & settings.keys():
            raise MddpgError(f"give --{key.replace('_', '-')} or --set {key}=..., not both.")
        settings.update(sets)
        for switch in (k.removeprefix(_NO) for k in typed if k not in FIELDS):
            if switch in settings:
                flag = switch.replace("_", "-")
                raise MddpgError(f"give --{flag} or --no-{flag}, not both.")
            settings[switch] = False
        more_steps = settings.pop("steps", None) if resume is not None else None
        if resume is not None and (settings or config_file or name or env_given):
            given = (
                ", ".join("--" + k.replace("_", "-") for k in settings)
                or "--config/--name/--env-settings"
            )
            raise MddpgError(
                f"--resume continues run {resume} with its stored settings (and --steps "
                f"for a larger budget); drop {given}."
            )
        if more_steps is not None:
            settings["steps"] = more_steps
        run_train(
            settings,
            config_file=config_file,
            env_settings=not no_env_settings,
            db=db,
            name=name,
            resume=resume,
            tensorboard=tensorboard,
        )

    context = inspect.Parameter(
        "ctx", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=typer.Context
    )
    params = [context, *_fixed_parameters()]
    params += [p for n in FIELDS for p in _setting_parameters(n)]
    train.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    train.__annotations__ = {p.name: p.annotation for p in params}
    return train


def _given(ctx: typer.Context, name: str) -> bool:
    source = ctx.get_parameter_source(name)
    return source is not None and source.name == "COMMANDLINE"


def run_train(
    settings: dict[str, Any],
    *,
    config_file: Path | None = None,
    env_settings: bool = True,
    db: str = DEFAULT_DB,
    name: str | None = None,
    resume: int | None = None,
    tensorboard: Path | None = None,
) -> int:
    """Resolve the config (or resume a run), train with a progress bar, print the summary.

    Settings: defaults < the env's settings file (unless `env_settings` is off) <
    `config_file` < `settings`. With `tensorboard`, the run's curves go there too.
    """
    from mddpg_cli import runner  # torch and gymnasium load only here
    from mddpg_cli.settings import resolve
    from mddpg_cli.store import Store
    from mddpg_cli.tensorboard import prepare

    events = prepare(tensorboard) if tensorboard is not None else None
    err = Console(stderr=True)
    bar = _TrainBar(err, resumed=resume is not None, db=db, events=events)
    try:
        if resume is not None:  # its stored settings, threads too (its bits depend on them)
            run_id, result = runner.resume(
                resume, db, steps=settings.get("steps"), progress=bar.show,
                on_start=bar.started, on_compile=lambda: err.print(COMPILING),
                tensorboard=events,
            )  # fmt: skip
        else:
            chosen = resolve(settings, config_file=config_file, env_settings=env_settings)
            bar.sources = f", settings: {chosen.sources}"
            config = _fit_threads(chosen.config, err)
            if config.compile == "on":
                err.print(COMPILING)
            run_id, result = runner.execute(
                config, db, name=name, progress=bar.show, on_start=bar.started,
                tensorboard=events,
            )  # fmt: skip
        bar.ended(result)
    except KeyboardInterrupt:
        bar.stop()
        if bar.run_ids:
            err.print(
                f"run {bar.run_ids[0]} interrupted; resume it with: mddpg train --resume "
                f"{bar.run_ids[0]} --db {db}"
            )
        raise typer.Exit(130) from None
    finally:
        bar.stop()
    # wall time and rate as the run's row holds them, so `show` says the same
    row = Store(db, create=False).get_run(run_id)
    _print_summary(run_id, row.algo, row.env_id, result, row.wall_s)
    return run_id


COMPILING = "compiling the update for this run's shapes (--compile off trains eager)..."


def _fit_threads(config: TrainConfig, err: Console) -> TrainConfig:
    """The config with no more threads than the free cores hold (said when fewer)."""
    cores, load = machine_load()
    fit = threads_that_fit(config.threads, 1, cores, load)
    if fit >= (config.threads or cores):
        return config
    err.print(fewer_threads(f"--threads {config.threads}", config.threads, fit, 1, cores, load))
    return dataclasses.replace(config, threads=fit)


class _TrainBar:
    """`train`'s progress on stderr: the start line once the run exists, then a bar."""

    def __init__(self, err: Console, *, resumed: bool, db: str, events: Path | None) -> None:
        self.err, self.resumed, self.db, self.events = err, resumed, db, events
        self.sources = ""  # where the settings came from, for the start line
        columns = (
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("ep {task.fields[episodes]}"),
            TextColumn("ret {task.fields[ret]}"),
            TextColumn("sigma {task.fields[sigma]}"),
            TextColumn("{task.fields[sps]} steps/s"),
            TimeElapsedColumn(),
        )
        self.bar = Progress(*columns, console=err)  # shown once the run exists
        self.task = self.bar.add_task(
            "env steps", total=None, episodes=0, ret="-", sigma="-", sps="-"
        )
        self.run_ids: list[int] = []

    def started(self, run_id: int, run: Run) -> None:
        from mddpg_cli.networks import native_bf16

        c = run.config
        self.run_ids.append(run_id)
        verb = f"resuming at env step {run.env_steps}" if self.resumed else "training"
        device = str(run.pack.device)
        if c.precision != "fp32":
            device += f", {c.precision} matmuls"
            if not native_bf16(run.pack.device):
                device += " (computed in fp32 on bf16 operands: this CPU has no bf16 kernels)"
        if run.pack.compile_s:
            device += f", update compiled in {run.pack.compile_s:.1f} s"
        self.err.print(
            f"run {run_id}: {verb}, {c.algo} on {c.env}{self.sources}, {c.agents} agent(s), "
            f"{c.steps} env steps, seed {c.seed}, {device} -> {self.db}"
            + ("" if self.events is None else f" and TensorBoard files under {self.events}")
            + " (Ctrl-C stops at the episode's end and saves a checkpoint)"
        )
        self.bar.start()
        self.bar.update(self.task, total=c.steps, completed=run.env_steps)

    def show(self, p: Progress_) -> None:
        self.bar.update(
            self.task,
            completed=p.env_steps,
            episodes=p.episodes,
            ret="-" if p.last_return is None else f"{p.last_return:.1f}",
            sigma="-" if p.sigma is None else f"{p.sigma:.4f}",
            sps=f"{p.steps_per_s:.0f}",
        )

    def ended(self, result: TrainResult) -> None:
        # The last progress report comes before the last episode is counted: end the bar
        # on the stored numbers.
        self.bar.update(self.task, completed=result.env_steps, episodes=result.episodes)

    def stop(self) -> None:
        if self.bar.live.is_started:
            self.bar.stop()


def _print_summary(run_id: int, algo: str, env: str, r: TrainResult, wall_s: float) -> None:
    out = stdout_console()
    out.print(f"run {run_id}")
    table = Table(title=f"run {run_id}: {algo} on {env}", show_header=False)
    fmt = "{:.1f}".format
    for key, value in (
        ("run id", str(run_id)),
        ("env steps", str(r.env_steps)),
        ("agent steps", str(r.agent_steps)),
        ("episodes", str(r.episodes)),
        ("final eval return", "-" if r.final_eval is None else fmt(r.final_eval)),
        ("best eval return", "-" if r.best_eval is None else fmt(r.best_eval)),
        ("wall time", f"{wall_s:.1f} s"),
        ("env steps/s", f"{r.env_steps / wall_s:.0f}" if wall_s > 0 else "-"),
    ):
        table.add_row(key, value)
    out.print(table)
