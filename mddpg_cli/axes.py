"""What a figure or a table can put on its axes: the clocks runs are compared on, and the
stored series a figure plots against them."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Clock:
    column: str  # of the episodes and evaluations tables
    label: str  # a figure's axis label
    words: str  # in text: "at 60,000 env steps"


CLOCKS = {
    "env_steps": Clock("env_steps", "environment steps (all agents)", "env steps"),
    "agent_steps": Clock("agent_steps", "steps per agent", "agent steps"),
    "wall": Clock("wall_s", "wall time (s)", "s of wall time"),
}
Y_AXES = {  # name -> (table, column, label)
    "eval": ("evals", "mean_return", "evaluation return (deterministic)"),
    "train": ("episodes", "episode_return", "training episode return"),
    "sigma": ("episodes", "sigma", "parameter-noise sigma"),
    "distance": ("episodes", "distance", "distance d(pi, pi~) (action units)"),
    "critic_loss": ("episodes", "critic_loss", "critic loss (mean per episode)"),
    "actor_loss": ("episodes", "actor_loss", "actor loss (mean per episode)"),
}
