"""One typed config for every hyper-parameter of a run.

Each field carries a one-line help text; the CLI builds its `train` options from
these fields, experiment files (TOML) set them by name, and the resolved config
is stored with every run. `settings.resolve` layers them: field default < the env's
settings file (mddpg_cli/settings/ENV.toml) < experiment file (--config) or a study
file's tables < CLI.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from mddpg_cli.errors import MddpgError


class Algo(StrEnum):
    """The three methods compared by the paper."""

    DDPG = "ddpg"
    DDPG_PARAM = "ddpg-param"
    MULTI = "multi"


PAPER_ENVS = ("Pendulum-v1", "InvertedPendulum-v5", "InvertedDoublePendulum-v5", "HalfCheetah-v5")


def _f(
    default: Any,
    help: str,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    positive: bool = False,
    choices: tuple[str, ...] | None = None,
) -> Any:
    """A config field with its help text and the bounds `validate` checks."""
    return field(
        default=default,
        metadata={
            "help": help,
            "minimum": minimum,
            "maximum": maximum,
            "positive": positive,
            "choices": choices,
        },
    )


def _cuda() -> bool:
    import torch

    return torch.cuda.is_available()


COMPILE_FROM = 20_000  # env steps from which `compile auto` compiles the update
INT_MAX = 2**40  # no count needs more; keeps every integer inside a 64-bit SQL column


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run."""

    algo: str = _f(
        "multi", "Method: ddpg, ddpg-param or multi.", choices=tuple(a.value for a in Algo)
    )
    env: str = _f("Pendulum-v1", "Gymnasium env id with a Box action space (module:EnvId works).")
    steps: int = _f(20_000, "Budget: total environment steps, all agents together.", positive=True)
    seed: int = _f(0, "Seed of every random generator of the run.", minimum=0)
    agents: int = _f(
        0, "Running agents N for multi (0: 3 for multi, 1 otherwise).", minimum=0, maximum=256
    )
    device: str = _f("auto", "Torch device: auto, cpu or cuda.", choices=("auto", "cpu", "cuda"))
    threads: int = _f(
        1,
        "Torch CPU threads (0: torch's default, every core). More than one speeds up a "
        "single run on an idle machine, but collapses beside another CPU-heavy process, "
        "so a new run or grid takes no more than the cores free at its start (and says so).",
        minimum=0,
    )
    precision: str = _f(
        "fp32",
        "Matrix products of the updates: fp32, or bf16 for the hidden layers of both "
        "networks, of the actor alone (bf16-actor) or of the critic alone (bf16-critic); "
        "weights, Adam, the output layers and the TD target stay fp32. Fast on CPUs with "
        "AVX512-BF16 or AMX; a CPU without bf16 kernels computes the same bf16 products "
        "in fp32.",
        choices=("fp32", "bf16", "bf16-actor", "bf16-critic"),
    )

    compile: str = _f(
        "auto",
        "Compile the update (forward, hand-written backward) with torch.compile: on, off, "
        f"or auto (on for CPU runs with a budget of {COMPILE_FROM:,} env steps or "
        "more, which earns back the first update's compile of several seconds).",
        choices=("auto", "on", "off"),
    )
    hidden: int = _f(
        256, "Units in each of the two hidden layers of actor and critic.", positive=True
    )
    critic_layer_norm: bool = _f(False, "LayerNorm after the critic's hidden layers too.")
    final_init: float = _f(
        3e-3, "Final layers start uniform in +-this (DDPG paper).", positive=True
    )
    batch_size: int = _f(256, "Mini-batch size of each agent's update.", positive=True)
    buffer_size: int = _f(1_000_000, "Replay buffer capacity in transitions.", positive=True)
    learning_starts: int = _f(1000, "Env steps collected before the first update.", minimum=0)
    random_warmup: int = _f(
        0, "Env steps of uniform random actions at the start (paper: 0).", minimum=0
    )
    gamma: float = _f(0.99, "Discount factor.", positive=True)
    tau: float = _f(0.005, "Soft target update rate.", positive=True)
    actor_lr: float = _f(1e-3, "Adam learning rate of the actor.", positive=True)
    critic_lr: float = _f(1e-3, "Adam learning rate of the critic.", positive=True)

    ou_theta: float = _f(0.15, "Ornstein-Uhlenbeck mean reversion (ddpg, multi).", minimum=0.0)
    ou_sigma: float = _f(0.2, "Ornstein-Uhlenbeck scale in [-1, 1] action units.", minimum=0.0)
    ou_dt: float = _f(1e-2, "Ornstein-Uhlenbeck time step.", positive=True)

    sigma0: float = _f(0.1, "Initial parameter-noise std (paper: 0.1).", positive=True)
    delta: float = _f(0.2, "Target action-space distance of eq. (5) (paper: 0.2).", positive=True)
    alpha: float = _f(1.01, "Sigma scaling factor of eq. (5), > 1 (paper: 1.01).", positive=True)
    sigma_min: float = _f(1e-3, "Lower clamp of sigma.", positive=True)
    sigma_max: float = _f(1.0, "Upper clamp of sigma (saturated tanh reads d = 0).", positive=True)
    adapt_every: int = _f(
        0,
        "Adapt sigma every this many env steps on a replay batch "
        "(0: once per episode, as the paper).",
        minimum=0,
    )
    distance_states: str = _f(
        "episode",
        "States d is measured on at episode end: the "
        "episode's (paper) or a replay batch (baselines).",
        choices=("episode", "replay"),
    )
    shared_perturbation: bool = _f(
        False,
        "multi: one perturbation for all agents (the "
        "literal 'perturb the distributor, then copy').",
    )
    perturbed_training: bool = _f(
        False,
        "multi: train theta + eps itself, the literal eq. (3). Off by default: the noise "
        "then piles up episode after episode (on InvertedPendulum it drove the actor's "
        "weight RMS from 0.04 to 2.7; its tanh saturated and it stalled at 318 while both "
        "baselines reached 1000).",
    )

    max_episode_steps: int = _f(
        0, "Per-episode step cap, a truncation (0: the env's limit).", minimum=0
    )
    eval_every: int = _f(
        5000, "Evaluate every this many env steps (0: only at the end).", minimum=0
    )
    eval_episodes: int = _f(5, "Deterministic episodes per evaluation.", positive=True)
    checkpoint_every: int = _f(
        10_000,
        "Save a resumable checkpoint every this many env steps "
        "(at the next episode end; 0: only when stopped).",
        minimum=0,
    )
    keep_checkpoint: bool = _f(
        False,
        "Keep the final checkpoint (buffer, networks, Adam and generator state: about "
        "42 floats per stored transition), so `train --resume RUN_ID --steps N` can "
        "continue the finished run to a larger budget.",
    )

    @property
    def is_resolved(self) -> bool:
        """Whether its automatic values are filled, as `build_config` (and so
        `settings.resolve`) fills them: what a pack trains."""
        return self.agents > 0 and self.compile != "auto"

    @property
    def asks_to_compile(self) -> bool:
        """`compile on`, or `compile auto` with a budget long enough to earn the compile
        back (which then compiles on a CPU: see `_filled`)."""
        return self.compile == "on" or (self.compile == "auto" and self.steps >= COMPILE_FROM)

    @property
    def param_noise(self) -> bool:
        return self.algo in (Algo.DDPG_PARAM, Algo.MULTI)

    @property
    def action_noise(self) -> bool:
        return self.algo in (Algo.DDPG, Algo.MULTI)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


FIELDS: dict[str, dataclasses.Field[Any]] = {f.name: f for f in dataclasses.fields(TrainConfig)}


def _check_type(name: str, value: Any, kind: type) -> Any:
    """Coerce a value read from a file or the CLI to the field's type, or explain."""
    if kind is bool:
        if isinstance(value, bool):
            return value
        raise MddpgError(f"{name} must be true or false, got {value!r}.")
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise MddpgError(f"{name} must be a whole number, got {value!r}.")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise MddpgError(f"{name} must be a number, got {value!r}.")
        if not math.isfinite(value):
            raise MddpgError(f"{name} must be a finite number, got {value!r}.")
        return float(value)
    if not isinstance(value, str):
        raise MddpgError(f"{name} must be text, got {value!r}.")
    return value


_TYPES = {"bool": bool, "int": int, "float": float, "str": str}


def field_type(name: str) -> type:
    return _TYPES[str(FIELDS[name].type)]


def build_config(values: dict[str, Any], base: TrainConfig | None = None) -> TrainConfig:
    """Apply `values` (by field name) over `base`, checking names, types and bounds, and
    fill the automatic values (agents, compile): the typed step of `settings.resolve`."""
    unknown = sorted(set(values) - set(FIELDS))
    if unknown:
        raise MddpgError(
            f"unknown setting {unknown[0]!r}; valid settings are: {', '.join(FIELDS)}."
        )
    checked = {k: _check_type(k, v, field_type(k)) for k, v in values.items()}
    config = dataclasses.replace(base or TrainConfig(), **checked)
    validate(config)
    return _filled(config)


def _filled(config: TrainConfig) -> TrainConfig:
    """The config with its automatic values filled: agents 0 is 3 for multi and 1
    otherwise; compile auto compiles a CPU run that `asks_to_compile`."""
    if config.agents == 0:
        config = dataclasses.replace(config, agents=3 if config.algo == Algo.MULTI else 1)
    if config.compile == "auto":
        compiles = config.asks_to_compile and (
            config.device == "cpu" or (config.device == "auto" and not _cuda())
        )
        config = dataclasses.replace(config, compile="on" if compiles else "off")
    return config


def stored_config(values: dict[str, Any]) -> TrainConfig:
    """The config of a stored run; a run stored before the `compile` setting existed
    trained with the eager update, and continues so."""
    return build_config({"compile": "off", **values})


def check_setting(name: str, value: Any) -> Any:
    """One setting's value as its field takes it: its type, choices and bounds, checked
    (the rules between settings are `validate`'s)."""
    checked = _check_type(name, value, field_type(name))
    _check_range(name, checked)
    return checked


def _check_range(name: str, value: Any) -> None:
    """Raise MddpgError if one setting's value is outside its choices or bounds."""
    meta = FIELDS[name].metadata
    flag = "--" + name.replace("_", "-")
    if meta["choices"] and value not in meta["choices"]:
        raise MddpgError(f"{flag} must be one of {', '.join(meta['choices'])}, got {value!r}.")
    if meta["positive"] and not value > 0:
        raise MddpgError(f"{flag} must be greater than 0, got {value!r}.")
    if meta["minimum"] is not None and value < meta["minimum"]:
        raise MddpgError(f"{flag} must be at least {meta['minimum']}, got {value!r}.")
    maximum = (
        meta["maximum"]
        if meta["maximum"] is not None
        else (INT_MAX if isinstance(value, int) and not isinstance(value, bool) else None)
    )
    if maximum is not None and value > maximum:
        raise MddpgError(f"{flag} must be at most {maximum}, got {value!r}.")
    if name == "env" and not value.strip():
        raise MddpgError("--env is empty; give a Gymnasium env id such as Pendulum-v1.")
    if name == "alpha" and value <= 1.0:
        raise MddpgError(f"--alpha must be greater than 1, got {value}.")
    if name in ("gamma", "tau") and value > 1.0:
        raise MddpgError("--gamma and --tau must lie in (0, 1].")


def validate(config: TrainConfig) -> None:
    """Raise MddpgError naming the first setting that is out of range, or the first rule
    between settings that does not hold."""
    for name in FIELDS:
        _check_range(name, getattr(config, name))
    if config.algo != Algo.MULTI and config.agents not in (0, 1):
        raise MddpgError(
            f"--agents {config.agents} applies to multi only; {config.algo} has one agent "
            "(drop --agents or use --algo multi)."
        )
    if config.perturbed_training and config.algo != Algo.MULTI:
        raise MddpgError(
            f"--perturbed-training applies to multi only; {config.algo} trains its "
            "unperturbed actor (drop --perturbed-training or use --algo multi)."
        )
    if config.sigma_min > config.sigma_max:
        raise MddpgError("--sigma-min is above --sigma-max; make the clamp range non-empty.")
    if config.sigma0 < config.sigma_min or config.sigma0 > config.sigma_max:
        raise MddpgError("--sigma0 lies outside [--sigma-min, --sigma-max]; widen the clamp.")


def read_toml(path: Path, what: str) -> dict[str, Any]:
    """A TOML file's tables, or one line saying why it cannot be read (`what`: e.g.
    "study file")."""
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise MddpgError(f"{what} {path} does not exist; check the path.") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MddpgError(f"cannot read {what} {path}: {exc}.") from None
    except tomllib.TOMLDecodeError as exc:
        raise MddpgError(f"{what} {path} is not valid TOML: {exc}.") from None


def load_experiment(path: Path, algo: str | None = None) -> dict[str, Any]:
    """Read an experiment file: top-level settings, then the `[per_algo.NAME]` overrides
    of `algo` (else of the file's own `algo`, else of the default method)."""
    data = read_toml(path, "experiment file")
    data.pop("compare", None)  # read by `compare` (thresholds), not a training setting
    per_algo = data.pop("per_algo", {})
    if not isinstance(per_algo, dict):
        raise MddpgError(f"{path}: per_algo must be a table such as [per_algo.multi].")
    values = dict(data)
    for name, overrides in per_algo.items():
        if name not in {a.value for a in Algo}:
            raise MddpgError(
                f"{path}: unknown [per_algo.{name}] table; use ddpg, ddpg-param or multi."
            )
        if not isinstance(overrides, dict):
            raise MddpgError(f"{path}: [per_algo.{name}] must be a table of settings.")
    # The run's method picks its table; with none given anywhere, the default method's.
    chosen = algo or values.get("algo") or FIELDS["algo"].default
    if isinstance(chosen, str) and chosen in per_algo:
        values.update(per_algo[chosen])
    unknown = sorted(set(values) - set(FIELDS))
    if unknown:
        from mddpg_cli.suggest import did_you_mean

        hint = did_you_mean(
            unknown[0], FIELDS, "the settings are the options of `mddpg train --help`."
        )
        raise MddpgError(f"{path}: unknown setting {unknown[0]!r}; {hint}")
    return values
