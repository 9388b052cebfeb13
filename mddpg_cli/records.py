"""What a run reports: per-episode and per-evaluation records and stored policies.

The trainer produces these and hands them to a `MetricsSink`; the store
implements the sink. Neither side knows the other.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

POLICY_FORMAT = "mddpg-actor-v1"


@dataclass(frozen=True)
class EpisodeRecord:
    index: int
    env_steps: int  # all agents, at the episode's end
    agent_steps: int  # steps of one agent (the paper's x-axis)
    wall_s: float
    selected_agent: int
    sigma: float | None  # the sigma this episode explored with
    distance: float | None  # d measured at this episode's end
    critic_loss: float | None  # mean over the episode's updates
    actor_loss: float | None
    returns: list[float]  # one per agent
    lengths: list[int]
    complete: bool = True  # False: the budget ended the episode before every agent was done


@dataclass(frozen=True)
class EvalEpisodes:
    """The episodes of one evaluation, side by side."""

    returns: list[float]
    lengths: list[int]
    upside_down: list[float] | None = None  # share of each episode's steps (HalfCheetah bodies)


@dataclass(frozen=True)
class EvalRecord:
    index: int
    env_steps: int
    agent_steps: int
    wall_s: float
    returns: list[float]
    lengths: list[int] | None = None  # per episode; None: not recorded
    upside_down: list[float] | None = None

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))


@dataclass(frozen=True)
class PolicySnapshot:
    """The unperturbed actor of one agent: what `replay` needs, and nothing else."""

    kind: str  # "final" or "best"
    env_steps: int
    eval_return: float | None
    params: np.ndarray  # [P] float32
    layout: dict[str, Any]


class MetricsSink(Protocol):
    def episode(self, record: EpisodeRecord) -> None: ...

    def evaluation(self, record: EvalRecord) -> None: ...

    def policy(self, snapshot: PolicySnapshot) -> None: ...

    def checkpoint(self, state: dict[str, Any]) -> None: ...

    def end(self, status: str, message: str | None) -> None:
        """The run ended: finished, diverged, or interrupted (checkpointed on request)."""
        ...


class NullSink:
    """A `MetricsSink` that keeps nothing: for timing or probing training alone."""

    def episode(self, record: EpisodeRecord) -> None:
        pass

    def evaluation(self, record: EvalRecord) -> None:
        pass

    def policy(self, snapshot: PolicySnapshot) -> None:
        pass

    def checkpoint(self, state: dict[str, Any]) -> None:
        pass

    def end(self, status: str, message: str | None) -> None:
        pass


@dataclass(frozen=True)
class Progress:
    """A training run's progress, reported every 100 agent steps and at its end."""

    env_steps: int
    budget: int
    episodes: int
    last_return: float | None
    sigma: float | None
    steps_per_s: float


@dataclass
class TrainResult:
    """How a training session of a run ended."""

    status: str  # finished, interrupted (checkpointed on request) or diverged
    message: str | None
    env_steps: int
    agent_steps: int
    episodes: int
    wall_s: float
    final_eval: float | None
    best_eval: float | None
    evals: list[float] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)  # seconds per Stopwatch lap name
