"""TensorBoard event files of runs: the curves the database holds, as scalars.

`export` writes stored runs (`mddpg export --tensorboard DIR`); `EventSink` writes a run
as it trains (`train | compare | study run --tensorboard DIR`), teed with the store's
sink by `Tee`. Both write the same scalars at the same steps and wall times, so a folder
written live equals the one an export writes.

Each run has a folder `DIR/[GROUP/]ENV/METHOD/seedSEED-runID` with its curves over env
steps, and in it `agent_steps/` with the same curves over agent steps, env steps /
agents as in the figures (tags under `agent_steps/`). The two clocks are two files
because TensorBoard drops, where a file starts with a purge step, every earlier event
at or after that step: a resumed run drops on each clock what it is about to write
again.
"""

from __future__ import annotations

import contextlib
import os
import re
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mddpg_cli.errors import MddpgError
from mddpg_cli.records import EpisodeRecord, EvalRecord, MetricsSink, PolicySnapshot

if TYPE_CHECKING:
    from mddpg_cli.models import RunRow
    from mddpg_cli.store import Store

MISSING = "--tensorboard needs the tensorboard package; pip install 'mddpg[tensorboard]'"
AGENT_STEPS = "agent_steps"  # the subfolder, and the tags' prefix, of the agent-step curves
EVAL_RETURN = "eval/return"
FLUSH_S = 30  # the writer's own flush, between the flushes at evaluations and the end
EVENT_FILES = "events.out.tfevents.*"

Purge = tuple[int, int]  # the purge steps of a resumed run: env steps, agent steps


def require() -> None:
    """Refuse `--tensorboard` where the tensorboard package is not installed."""
    try:
        import torch.utils.tensorboard  # noqa: F401
    except ImportError:
        raise MddpgError(MISSING) from None


def prepare(folder: Path) -> Path:
    """The `--tensorboard` directory, absolute (workers may start elsewhere); refused
    where the tensorboard package is missing or the directory could not be written (its
    nearest existing part is a file, or not writable). Nothing is made here: the run
    folders are, as their runs start."""
    require()
    folder = folder.expanduser().resolve()
    existing = next(p for p in (folder, *folder.parents) if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        what = "a file" if not existing.is_dir() else "a directory this user cannot write"
        raise MddpgError(
            f"--tensorboard {folder}: {existing} is {what}; give a directory that can be written."
        )
    return folder


def safe(part: str) -> str:
    """`part` as one folder name: anything but letters, digits and . _ - + = becomes _."""
    name = re.sub(r"[^A-Za-z0-9._+=-]", "_", part)
    return name if name.strip(".") else "_"


def method_of(run: RunRow) -> str:
    """The run's method: what its name says where it is `ENV METHOD seed SEED` (how
    compare and study run name their runs: a study's methods, e.g. multi-n5, are told
    apart), else its algo."""
    name, head, tail = run.name or "", f"{run.env_id} ", f" seed {run.seed}"
    if name.startswith(head) and name.endswith(tail) and len(name) > len(head) + len(tail):
        return name[len(head) : -len(tail)]
    return run.algo


def run_folder(run: RunRow) -> Path:
    """The run's folder under DIR: `[GROUP/]ENV/METHOD/seedSEED-runID`, each part safe."""
    parts = [run.group_name] if run.group_name else []
    parts += [run.env_id, method_of(run), f"seed{run.seed}-run{run.id}"]
    return Path(*(safe(p) for p in parts))


def agent_step(env_steps: int, agents: int) -> int:
    """The agent-step clock of the figures and tables, each agent's own experience:
    env steps / agents (whole steps: TensorBoard's steps are integers)."""
    return env_steps // agents


def purge_after(counters: dict[str, Any] | None, agents: int) -> Purge:
    """The purge steps of a run resumed from a checkpoint with these counters: one past
    its env and agent steps, so what it wrote after the checkpoint (which it writes
    again) is dropped and the events at the checkpoint stay. None: the run starts over,
    and every earlier event goes."""
    if counters is None:
        return 0, 0
    env_steps = int(counters["env_steps"])
    return env_steps + 1, agent_step(env_steps, agents) + 1


def episode_scalars(record: EpisodeRecord) -> dict[str, float | None]:
    """A training episode's scalars by tag (None: the run has no such value)."""
    values: dict[str, float | None] = {
        "train/return": record.returns[record.selected_agent],
        "train/sigma": record.sigma,
        "train/distance": record.distance,
        "train/critic_loss": record.critic_loss,
        "train/actor_loss": record.actor_loss,
    }
    if len(record.returns) > 1:  # multi: every agent's own return
        values.update({f"agents/{i}/return": r for i, r in enumerate(record.returns)})
    return values


class EventWriter:
    """A run's two event files, over env steps and (in `agent_steps/`) over agent steps.
    An event's wall time is the run's start plus the seconds stored with it."""

    def __init__(
        self, folder: Path, started_at: datetime, agents: int, purge: Purge | None = None
    ) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.agents = agents
        self.start = started_at.replace(tzinfo=UTC).timestamp()  # stored as naive UTC
        env_purge, agent_purge = purge if purge is not None else (None, None)
        self.by_env = SummaryWriter(str(folder), purge_step=env_purge, flush_secs=FLUSH_S)
        self.by_agent = SummaryWriter(
            str(folder / AGENT_STEPS), purge_step=agent_purge, flush_secs=FLUSH_S
        )
        self.points = 0  # scalars written (each on both clocks)

    def write(self, values: dict[str, float | None], env_steps: int, wall_s: float) -> None:
        walltime = self.start + wall_s
        agent_steps = agent_step(env_steps, self.agents)
        for tag, value in values.items():
            if value is None:
                continue
            self.by_env.add_scalar(tag, value, env_steps, walltime)
            self.by_agent.add_scalar(f"{AGENT_STEPS}/{tag}", value, agent_steps, walltime)
            self.points += 1

    def flush(self) -> None:
        self.by_env.flush()
        self.by_agent.flush()

    def close(self) -> None:
        """Flush and close both files (again: nothing)."""
        self.by_env.close()
        self.by_agent.close()


class EventSink:
    """The `MetricsSink` that writes a training run's scalars; on disk at every
    evaluation, checkpoint and the run's end (policies and checkpoints are the store's)."""

    def __init__(self, writer: EventWriter) -> None:
        self.writer = writer

    def episode(self, record: EpisodeRecord) -> None:
        self.writer.write(episode_scalars(record), record.env_steps, record.wall_s)

    def evaluation(self, record: EvalRecord) -> None:
        self.writer.write({EVAL_RETURN: record.mean}, record.env_steps, record.wall_s)
        self.writer.flush()

    def policy(self, snapshot: PolicySnapshot) -> None:
        pass

    def checkpoint(self, state: dict[str, Any]) -> None:
        self.writer.flush()  # a resume from here finds every event up to it

    def end(self, status: str, message: str | None) -> None:
        self.writer.close()


class Tee:
    """A `MetricsSink` that forwards every call to each of its sinks, in order."""

    def __init__(self, *sinks: MetricsSink) -> None:
        self.sinks = sinks

    def episode(self, record: EpisodeRecord) -> None:
        for sink in self.sinks:
            sink.episode(record)

    def evaluation(self, record: EvalRecord) -> None:
        for sink in self.sinks:
            sink.evaluation(record)

    def policy(self, snapshot: PolicySnapshot) -> None:
        for sink in self.sinks:
            sink.policy(snapshot)

    def checkpoint(self, state: dict[str, Any]) -> None:
        for sink in self.sinks:
            sink.checkpoint(state)

    def end(self, status: str, message: str | None) -> None:
        for sink in self.sinks:
            sink.end(status, message)


def live_sinks(
    store: Store,
    run_ids: list[int],
    sinks: list[MetricsSink],
    root: Path,
    purges: list[Purge | None],
    closing: contextlib.ExitStack,
) -> list[MetricsSink]:
    """Each run's `sinks` entry teed with an `EventSink` into its folder under `root`
    (`purges`: a resumed run's, see `purge_after`); every writer closes with `closing`
    at the latest (a run that ends closes its own)."""
    teed: list[MetricsSink] = []
    for run_id, sink, purge in zip(run_ids, sinks, purges, strict=True):
        run = store.get_run(run_id)
        writer = EventWriter(root / run_folder(run), run.started_at, run.agents, purge)
        closing.callback(writer.close)
        teed.append(Tee(sink, EventSink(writer)))
    return teed


# ------------------------------------------------------------------ export
def export(store: Store, run_ids: list[int], root: Path) -> int:
    """Write the stored curves of `run_ids` under `root`; returns the scalars written.
    A run's folder is replaced: its event files (on both clocks) go first, so exporting
    again never doubles a curve; other files in it stay."""
    points = 0
    for run_id in run_ids:
        run = store.get_run(run_id)
        folder = root / run_folder(run)
        for old in (folder, folder / AGENT_STEPS):
            for file in old.glob(EVENT_FILES):
                file.unlink()
        writer = EventWriter(folder, run.started_at, run.agents)
        try:
            _write_stored(store, run, writer)
        finally:
            writer.close()
        points += writer.points
    return points


def _write_stored(store: Store, run: RunRow, writer: EventWriter) -> None:
    """The run's stored episodes and evaluations, as a live run writes them."""
    agents = _agent_episodes(store, run.id)
    for row in store.episodes(run.id):
        returns, lengths = agents.get(row.index, ([row.episode_return], [row.length]))
        record = EpisodeRecord(
            index=row.index,
            env_steps=row.env_steps,
            agent_steps=row.agent_steps,
            wall_s=row.wall_s,
            selected_agent=row.selected_agent if row.index in agents else 0,
            sigma=row.sigma,
            distance=row.distance,
            critic_loss=row.critic_loss,
            actor_loss=row.actor_loss,
            returns=returns,
            lengths=lengths,
        )
        writer.write(episode_scalars(record), row.env_steps, row.wall_s)
    for ev in store.evaluations(run.id):
        writer.write({EVAL_RETURN: ev.mean_return}, ev.env_steps, ev.wall_s)


def _agent_episodes(store: Store, run_id: int) -> dict[int, tuple[list[float], list[int]]]:
    """Each episode's per-agent returns and lengths, by episode index, agents in order."""
    from sqlalchemy import select

    from mddpg_cli.models import AgentEpisode

    query = (
        select(AgentEpisode.episode, AgentEpisode.episode_return, AgentEpisode.length)
        .where(AgentEpisode.run_id == run_id)
        .order_by(AgentEpisode.episode, AgentEpisode.agent)
    )
    found: dict[int, tuple[list[float], list[int]]] = {}
    with store.session() as session:
        for episode, ret, length in session.execute(query):
            returns, lengths = found.setdefault(episode, ([], []))
            returns.append(ret)
            lengths.append(length)
    return found
