"""`mddpg replay`: play a stored policy, print its returns, optionally record a video."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from mddpg_cli.commands.options import DEFAULT_DB, DbOption, stdout_console
from mddpg_cli.errors import MddpgError
from mddpg_cli.store import Store


class Checkpoint(StrEnum):
    final = "final"
    best = "best"


def replay(
    run_id: Annotated[int, typer.Argument(help="The run whose policy to play (see `mddpg runs`).")],
    episodes: Annotated[
        int, typer.Option("--episodes", help="Deterministic episodes to play.")
    ] = 3,
    checkpoint: Annotated[
        Checkpoint,
        typer.Option(
            "--checkpoint", help="final: the policy at the end; best: the best evaluation's."
        ),
    ] = Checkpoint.final,
    seed: Annotated[
        int,
        typer.Option("--seed", help="Seed of the first episode's reset (episode k uses seed + k)."),
    ] = 0,
    video: Annotated[
        Path | None,
        typer.Option("--video", help="Write a video (.mp4 or .gif), rendered off-screen."),
    ] = None,
    render: Annotated[
        bool, typer.Option("--render", help="Show the episodes in a window (needs a display).")
    ] = False,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Play a stored policy deterministically and print each return and their mean."""
    from mddpg_cli import replay as playback  # torch and gymnasium load only here

    if episodes < 1:
        raise MddpgError(f"--episodes must be at least 1, got {episodes}.")
    if seed < 0:
        raise MddpgError(f"--seed must be at least 0, got {seed}.")
    if video is not None:
        playback.check_video_path(video)
    if render:
        playback.check_display()
    store = Store(db, create=False)
    run = store.get_run(run_id)
    policy = store.policy(run_id, checkpoint.value)
    result = playback.replay(
        policy,
        run.env_id,
        episodes=episodes,
        seed=seed,
        video=video,
        render=render,
        max_episode_steps=int(run.config.get("max_episode_steps", 0)),
    )
    out = stdout_console()
    out.print(
        f"run {run_id} ({run.algo} on {run.env_id}), {checkpoint.value} policy from env "
        f"step {policy.env_steps}"
    )
    for k, (ret, length) in enumerate(zip(result.returns, result.lengths, strict=True)):
        out.print(f"episode {k}: return {ret:.1f} ({length} steps)")
    mean = sum(result.returns) / len(result.returns)
    out.print(f"mean return {mean:.1f} over {episodes} episode(s)")
    if video is not None:
        out.print(f"video {video} ({result.frames} frames)")
