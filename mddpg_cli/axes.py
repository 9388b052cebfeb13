"""What `mddpg plot` can put on its axes: the three clocks and the stored series."""

X_AXES = {
    "env_steps": ("env_steps", "environment steps (all agents)"),
    "agent_steps": ("agent_steps", "steps per agent"),
    "wall": ("wall_s", "wall time (s)"),
}
Y_AXES = {  # name -> (table, column, label)
    "eval": ("evals", "mean_return", "evaluation return (deterministic)"),
    "train": ("episodes", "episode_return", "training episode return"),
    "sigma": ("episodes", "sigma", "parameter-noise sigma"),
    "distance": ("episodes", "distance", "distance d(pi, pi~) (action units)"),
    "critic_loss": ("episodes", "critic_loss", "critic loss (mean per episode)"),
    "actor_loss": ("episodes", "actor_loss", "actor loss (mean per episode)"),
}
