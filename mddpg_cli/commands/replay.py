"""`mddpg replay`: play a stored policy, print its returns, optionally record a video."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
)

from mddpg_cli.commands.options import DEFAULT_DB, DbOption, stdout_console
from mddpg_cli.errors import MddpgError
from mddpg_cli.models import Policy, RunRow
from mddpg_cli.outputs import check_output_file
from mddpg_cli.store import Store

if TYPE_CHECKING:
    from mddpg_cli.playback import ReplayProgress, VideoOptions

STRIP_SUFFIXES = (".png", ".svg", ".pdf")
STRIP_FRAMES = 6


class Checkpoint(StrEnum):
    final = "final"
    best = "best"


class Quality(StrEnum):
    fast = "fast"
    full = "full"


def replay(
    run_id: Annotated[int, typer.Argument(help="The run whose policy to play (see `mddpg runs`).")],
    episodes: Annotated[
        int, typer.Option("--episodes", min=1, help="Deterministic episodes to play.")
    ] = 3,
    checkpoint: Annotated[
        Checkpoint,
        typer.Option(
            "--checkpoint", help="final: the policy at the end; best: the best evaluation's."
        ),
    ] = Checkpoint.final,
    seed: Annotated[
        int,
        typer.Option(
            "--seed", min=0, help="Seed of the first episode's reset (episode k uses seed + k)."
        ),
    ] = 0,
    video: Annotated[
        Path | None,
        typer.Option("--video", help="Write a video (.mp4 or .gif), rendered off-screen."),
    ] = None,
    render: Annotated[
        bool, typer.Option("--render", help="Show the episodes in a window (needs a display).")
    ] = False,
    size: Annotated[
        str,
        typer.Option(
            "--size",
            help="Video frame size WIDTHxHEIGHT in pixels (MuJoCo envs; classic-control "
            "envs draw at their own size).",
        ),
    ] = "480x270",
    every: Annotated[
        int | None,
        typer.Option(
            "--every",
            min=1,
            help="Record every K-th step; the video plays at the env's fps / K, so still "
            "in real time.",
            show_default="1 for .mp4, 2 for .gif",
        ),
    ] = None,
    strip: Annotated[
        Path | None,
        typer.Option(
            "--strip",
            help="Write one image (.png, .svg or .pdf) of the first episode's frames at "
            "--frames steps spread over it, rendered off-screen.",
        ),
    ] = None,
    frames: Annotated[
        int, typer.Option("--frames", min=1, max=24, help="Frames in the --strip image.")
    ] = STRIP_FRAMES,
    quality: Annotated[
        Quality,
        typer.Option(
            "--quality",
            help="fast: no multisampling or reflections and a small shadow map, about 6x "
            "faster on a CPU; full: MuJoCo's own settings.",
        ),
    ] = Quality.fast,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Play a stored policy deterministically and print each return and their mean."""
    from mddpg_cli import playback  # torch and gymnasium load only here

    width, height = _parse_size(size)
    _check_outputs(video, strip, frames)
    if render:
        playback.check_display()
    store = Store(db, create=False)
    run = store.get_run(run_id)
    policy = store.policy(run_id, checkpoint.value)
    gif = video is not None and video.suffix.lower() == ".gif"
    options = playback.VideoOptions(
        width=width,
        height=height,
        every=every or (2 if gif else 1),  # a GIF of every step is large and slow to play
        fast=quality is Quality.fast,
    )
    bar = _EpisodeBars(episodes, video is not None)
    with bar.bar:
        result = playback.replay(
            policy,
            run.env_id,
            episodes=episodes,
            seed=seed,
            video=video,
            render=render,
            max_episode_steps=int(run.config.get("max_episode_steps", 0)),
            options=options,
            progress=bar.show,
        )
    if strip is not None:
        _write_strip(policy, run, strip, result.lengths[0], frames, seed, options)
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
    if strip is not None:
        out.print(f"frames {strip} ({frames} stills of episode 0)")


def _check_outputs(video: Path | None, strip: Path | None, frames: int) -> None:
    """The files asked for can be written, and --frames goes with --strip."""
    from mddpg_cli import playback

    if video is not None:
        playback.check_video_path(video)
    if strip is not None:
        check_output_file(strip, "--strip", STRIP_SUFFIXES)
    if frames != STRIP_FRAMES and strip is None:
        raise MddpgError("--frames is the number of frames of --strip FILE; give --strip too.")


class _EpisodeBars:
    """One progress bar per episode on stderr, with the video frames written so far."""

    def __init__(self, episodes: int, video: bool) -> None:
        self.episodes = episodes
        self.bar = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            # frames counts video frames; a --strip alone renders after this pass, not in it
            TextColumn("steps, {task.fields[frames]} frames" if video else "steps"),
            TimeElapsedColumn(),
            console=Console(stderr=True),
        )
        self.tasks: list[TaskID] = []

    def show(self, p: ReplayProgress) -> None:
        if len(self.tasks) <= p.episode:
            self.tasks.append(
                self.bar.add_task(
                    f"episode {p.episode + 1}/{self.episodes}", total=p.max_steps, frames=0
                )
            )
        total = p.steps if p.done else p.max_steps  # an episode may end before its limit
        self.bar.update(self.tasks[p.episode], completed=p.steps, total=total, frames=p.frames)


def _write_strip(
    policy: Policy,
    run: RunRow,
    path: Path,
    length: int,
    count: int,
    seed: int,
    options: VideoOptions,
) -> None:
    """The first episode again (deterministic, so the same one, `length` steps long),
    keeping `count` frames spread over it."""
    import matplotlib.pyplot as plt

    from mddpg_cli import playback

    result = playback.replay(
        policy,
        run.env_id,
        episodes=1,
        seed=seed,
        max_episode_steps=int(run.config.get("max_episode_steps", 0)),
        options=options,
        stills=playback.still_steps(length, count),
    )
    label = f"run {run.id}: {run.algo}"
    title = f"{run.env_id}, {policy.kind} policy (env step {policy.env_steps}), reset seed {seed}"
    fig = playback.strip_figure([(label, result.stills)], title)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _parse_size(text: str) -> tuple[int, int]:
    width, sep, height = text.lower().partition("x")
    if not (sep and width.isdigit() and height.isdigit()):
        raise MddpgError(f"--size must be WIDTHxHEIGHT, e.g. 480x270; got {text!r}.")
    w, h = int(width), int(height)
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise MddpgError(f"--size {text}: each side must be 16 to 4096 pixels.")
    return w, h
