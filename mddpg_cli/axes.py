"""What a figure or a table can put on its axes: the clocks runs are compared on, and the
stored series a figure plots against them."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Clock:
    column: str  # of the episodes and evaluations tables
    label: str  # a figure's axis label
    words: str  # in text: "at 60,000 env steps"


# The agent-step clock is each agent's own experience, env steps / agents (a column the
# readers add); the loop-step clock is the stored loop counter, which a multi-agent run
# advances once per step of its slowest agent (equal to the agent clock while every
# agent steps in lockstep, ahead of it on envs whose episodes end early).
CLOCKS = {
    "env_steps": Clock("env_steps", "environment steps (all agents)", "env steps"),
    "agent_steps": Clock("steps_per_agent", "steps per agent (env steps / agents)", "agent steps"),
    "loop_steps": Clock("agent_steps", "loop steps (the pack loop's counter)", "loop steps"),
    "wall": Clock("wall_s", "wall time (s)", "s of wall time"),
}
# The clocks a study compares its methods on: at equal total env steps, and at equal
# steps per agent (the paper's x-axis).
COMPARED_ON = ("env_steps", "agent_steps")
Y_AXES = {  # name -> (table, column, label)
    "eval": ("evals", "mean_return", "evaluation return (deterministic)"),
    "train": ("episodes", "episode_return", "training episode return"),
    "sigma": ("episodes", "sigma", "parameter-noise sigma"),
    "distance": ("episodes", "distance", "distance d(pi, pi~) (action units)"),
    "critic_loss": ("episodes", "critic_loss", "critic loss (mean per episode)"),
    "actor_loss": ("episodes", "actor_loss", "actor loss (mean per episode)"),
}
