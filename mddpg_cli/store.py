"""The run store: reads and writes of runs, episodes, evaluations (and their episodes)
and policies, and
`RunSink`, the metrics sink a training run writes through; also which runs' processes died.

Writes are batched: one short transaction per flush of queued episodes (their rows and
per-agent rows), per evaluation and per stored policy; never one per environment step.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import socket
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from sqlalchemy import delete, select
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from mddpg_cli import checkpoints
from mddpg_cli.database import open_database
from mddpg_cli.errors import MddpgError
from mddpg_cli.models import (
    TABLES,
    AgentEpisode,
    Episode,
    EvalEpisode,
    Evaluation,
    Policy,
    RunRow,
)
from mddpg_cli.records import EpisodeRecord, EvalEpisodes, EvalRecord, PolicySnapshot

if TYPE_CHECKING:
    import pandas as pd


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in ("mddpg", "torch", "numpy", "gymnasium", "mujoco", "sqlalchemy"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "unknown"
    return versions


def process_start(pid: int) -> int | None:
    """When process `pid` started (clock ticks since boot, Linux), or None if unknown."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[19])


def process_alive(pid: int, started: int | None) -> bool:
    """Whether the process that wrote a run still runs (a reused pid does not count)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    if _process_state(pid) in ("Z", "X"):  # a zombie: killed, not yet reaped by its parent
        return False
    now = process_start(pid)
    return started is None or now is None or now == started


def _process_state(pid: int) -> str | None:
    """The state letter of /proc/PID/stat (R, S, Z, ...), or None if unknown."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return None


def _now() -> datetime:
    return datetime.now(UTC).replace(tzinfo=None)


@dataclass(frozen=True)
class RunFilter:
    env_id: str | None = None
    algo: str | None = None
    status: str | None = None
    group: str | None = None
    limit: int | None = None


class Store:
    """Opens a run database at this mddpg's schema revision.

    `create=True` (train, compare) makes a new database where none is; `create=False`
    (every command that only reads) refuses a missing file or an empty database.
    `read_only=True` (the dashboard) opens it so that nothing can be written, not even
    the status of runs whose process is gone.
    """

    def __init__(self, target: str, *, create: bool = True, read_only: bool = False) -> None:
        self.target = target
        self.url, self.engine = open_database(target, create=create, read_only=read_only)
        self.sessions = sessionmaker(self.engine, expire_on_commit=False)
        self._episodes: list[tuple[int, EpisodeRecord]] = []  # queued by the run sinks
        self._flushed = time.monotonic()
        if read_only:
            return
        with contextlib.suppress(OperationalError):  # a read-only file can still be read
            self.mark_gone_runs()

    def session(self) -> Session:
        return self.sessions()

    # --------------------------------------------------------------- writing
    def create_run(
        self,
        config: dict[str, Any],
        *,
        device: str,
        name: str | None = None,
        group: str | None = None,
        pack: str | None = None,
    ) -> int:
        run = RunRow(
            name=name,
            group_name=group,
            pack=pack,
            algo=config["algo"],
            env_id=config["env"],
            seed=config["seed"],
            agents=config["agents"],
            status="running",
            config=config,
            versions=package_versions(),
            device=device,
            host=socket.gethostname(),
            pid=os.getpid(),
            pid_start=process_start(os.getpid()),
            started_at=_now(),
            budget=config["steps"],
            env_steps=0,
            agent_steps=0,
            episodes=0,
            wall_s=0.0,
        )
        with self.sessions.begin() as session:
            session.add(run)
        return run.id

    def queue_episode(self, run_id: int, record: EpisodeRecord) -> None:
        self._episodes.append((run_id, record))
        if time.monotonic() - self._flushed >= EPISODE_FLUSH_S:
            self.flush_episodes()

    def flush_episodes(self) -> None:
        """Write every queued episode (with its per-agent rows) in one transaction."""
        self._flushed = time.monotonic()
        if not self._episodes:
            return
        queued, self._episodes = self._episodes, []
        with self.sessions.begin() as session:
            session.add_all(
                Episode(
                    run_id=run_id,
                    index=r.index,
                    env_steps=r.env_steps,
                    agent_steps=r.agent_steps,
                    wall_s=r.wall_s,
                    selected_agent=r.selected_agent,
                    episode_return=r.returns[r.selected_agent],
                    length=r.lengths[r.selected_agent],
                    sigma=r.sigma,
                    distance=r.distance,
                    critic_loss=r.critic_loss,
                    actor_loss=r.actor_loss,
                    complete=r.complete,
                )
                for run_id, r in queued
            )
            session.flush()
            session.add_all(
                AgentEpisode(
                    run_id=run_id, episode=r.index, agent=i, episode_return=ret, length=length
                )
                for run_id, r in queued
                for i, (ret, length) in enumerate(zip(r.returns, r.lengths, strict=True))
            )
            last = {run_id: r for run_id, r in queued}  # each run's newest episode
            for run_id, r in last.items():
                run = session.get_one(RunRow, run_id)
                run.env_steps = r.env_steps
                run.agent_steps = r.agent_steps
                run.episodes = r.index + 1
                run.wall_s = r.wall_s

    def finish_run(self, run_id: int, status: str, message: str | None = None) -> None:
        with self.sessions.begin() as session:
            run = session.get(RunRow, run_id)
            if run is None:
                return
            run.status = status
            run.message = message
            run.ended_at = _now()

    def sink(self, run_id: int) -> RunSink:
        return RunSink(self, run_id)

    # ------------------------------------------------------ crashes, resume
    def mark_gone_runs(self) -> list[int]:
        """Runs of this host left `running` by a process that is gone become `interrupted`."""
        host = socket.gethostname()
        with self.sessions.begin() as session:
            stale = [
                run
                for run in session.scalars(
                    select(RunRow).where(RunRow.status == "running", RunRow.host == host)
                )
                if not process_alive(run.pid, run.pid_start)
            ]
            for run in stale:
                run.status = "interrupted"
                run.message = f"its process (pid {run.pid}) ended without finishing the run"
                run.ended_at = _now()
            return [run.id for run in stale]

    def save_checkpoint(self, run_id: int, state: dict[str, Any]) -> Path:
        """Write the run's checkpoint file and record its path in the run."""
        path = checkpoints.write(checkpoints.run_dir(self.engine, run_id), state)
        with self.sessions.begin() as session:
            run = session.get_one(RunRow, run_id)
            run.checkpoint_path = str(path)
            run.checkpoint_env_steps = int(state["counters"]["env_steps"])
        return path

    def load_checkpoint(self, run: RunRow) -> dict[str, Any] | None:
        """The state of the run's last checkpoint; None if it has none."""
        if run.checkpoint_path is None:
            return None
        return checkpoints.read(run.id, Path(run.checkpoint_path))

    def remove_checkpoint(self, run_id: int) -> None:
        checkpoints.remove(checkpoints.run_dir(self.engine, run_id))
        with self.sessions.begin() as session:
            session.get_one(RunRow, run_id).checkpoint_path = None

    def set_budget(self, run_id: int, config: dict[str, Any]) -> None:
        """A run continued to a larger budget: its stored config and budget say so."""
        with self.sessions.begin() as session:
            run = session.get_one(RunRow, run_id)
            run.config, run.budget = config, config["steps"]

    def rewind(
        self, run_id: int, counters: dict[str, Any] | None, best: PolicySnapshot | None
    ) -> None:
        """Drop what a run wrote after its checkpoint (or everything, without one), so a
        resumed run rewrites it exactly; the run is `running` again, in this process."""
        episodes = counters["episodes"] if counters else 0
        evals = counters["evals"] if counters else 0
        history = counters["eval_history"] if counters else []
        with self.sessions.begin() as session:
            session.execute(
                delete(AgentEpisode).where(
                    AgentEpisode.run_id == run_id, AgentEpisode.episode >= episodes
                )
            )
            session.execute(
                delete(Episode).where(Episode.run_id == run_id, Episode.index >= episodes)
            )
            session.execute(
                delete(EvalEpisode).where(
                    EvalEpisode.run_id == run_id, EvalEpisode.evaluation >= evals
                )
            )
            session.execute(
                delete(Evaluation).where(Evaluation.run_id == run_id, Evaluation.index >= evals)
            )
            session.execute(delete(Policy).where(Policy.run_id == run_id))
            run = session.get_one(RunRow, run_id)
            run.status, run.message, run.ended_at = "running", None, None
            run.pid, run.pid_start, run.host = (
                os.getpid(),
                process_start(os.getpid()),
                socket.gethostname(),
            )
            run.env_steps = counters["env_steps"] if counters else 0
            run.agent_steps = counters["agent_steps"] if counters else 0
            run.episodes = episodes
            run.final_return = history[-1] if history else None
            run.best_return = max(history) if history else None
        if best is not None:
            self.sink(run_id).policy(best)

    # --------------------------------------------------------------- reading
    def get_run(self, run_id: int) -> RunRow:
        run = None
        if 0 < run_id < 2**63:  # anything else cannot be an id (and overflows SQL integers)
            with self.session() as session:
                run = session.get(RunRow, run_id)
        if run is None:
            raise MddpgError(f"no run with id {run_id} in {self.target}; `mddpg runs` lists them.")
        return run

    def runs(self, where: RunFilter | None = None) -> list[RunRow]:
        f = where or RunFilter()
        query = select(RunRow).order_by(RunRow.id)
        if f.env_id:
            query = query.where(RunRow.env_id == f.env_id)
        if f.algo:
            query = query.where(RunRow.algo == f.algo)
        if f.status:
            query = query.where(RunRow.status == f.status)
        if f.group:
            query = query.where(RunRow.group_name == f.group)
        if f.limit:
            query = query.order_by(None).order_by(RunRow.id.desc()).limit(f.limit)
        with self.session() as session:
            rows = list(session.scalars(query))
        return sorted(rows, key=lambda r: r.id)

    def episodes(self, run_id: int) -> list[Episode]:
        with self.session() as session:
            return list(
                session.scalars(
                    select(Episode).where(Episode.run_id == run_id).order_by(Episode.index)
                )
            )

    def evaluations(self, run_id: int) -> list[Evaluation]:
        with self.session() as session:
            return list(
                session.scalars(
                    select(Evaluation).where(Evaluation.run_id == run_id).order_by(Evaluation.index)
                )
            )

    def eval_episodes(self, run_id: int) -> list[EvalEpisode]:
        """The run's evaluation episodes, by evaluation and episode (none before revision 3
        unless backfilled)."""
        with self.session() as session:
            return list(
                session.scalars(
                    select(EvalEpisode)
                    .where(EvalEpisode.run_id == run_id)
                    .order_by(EvalEpisode.evaluation, EvalEpisode.episode)
                )
            )

    def runs_with_eval_episodes(self) -> set[int]:
        with self.session() as session:
            return set(session.scalars(select(EvalEpisode.run_id).distinct()))

    def has_policy(self, run_id: int, kind: str) -> bool:
        with self.session() as session:
            return (
                session.scalar(select(Policy.run_id).filter_by(run_id=run_id, kind=kind))
                is not None
            )

    def add_eval_episodes(
        self, run_id: int, evaluation: int, episodes: EvalEpisodes, backfill_cpu: str
    ) -> None:
        """Episodes re-simulated after training for the run's evaluation `evaluation`."""
        with self.sessions.begin() as session:
            session.add_all(_episode_rows(run_id, evaluation, episodes, backfill_cpu))

    def policy(self, run_id: int, kind: str = "final") -> Policy:
        with self.session() as session:
            row = session.get(Policy, (run_id, kind))
        if row is None:
            other = "final" if kind == "best" else "best"
            raise MddpgError(
                f"run {run_id} has no stored {kind} policy; it may not have "
                f"finished an evaluation (try --checkpoint {other} or another run)."
            )
        return row


def _episode_rows(
    run_id: int, evaluation: int, episodes: EvalEpisodes, backfill_cpu: str | None
) -> list[EvalEpisode]:
    shares: list[float | None] = [None] * len(episodes.returns)
    if episodes.upside_down is not None:
        shares = list(episodes.upside_down)
    return [
        EvalEpisode(
            run_id=run_id,
            evaluation=evaluation,
            episode=k,
            episode_return=float(ret),
            length=int(length),
            upside_down=share,
            backfill_cpu=backfill_cpu,
        )
        for k, (ret, length, share) in enumerate(
            zip(episodes.returns, episodes.lengths, shares, strict=True)
        )
    ]


def read_frame(
    store: Store, table: str, run_ids: list[int], *, clocks: bool = False
) -> pd.DataFrame:
    """One table's rows of `run_ids` as a DataFrame (column names as in the database).
    With `clocks`, the episodes and evaluations get `steps_per_agent` too: each agent's
    own experience, env steps / agents (the stored `agent_steps` is the pack loop's
    counter, which counts a step of the slowest agent as one of every agent's)."""
    import pandas as pd  # only the readers need it

    model = TABLES[table]
    key = model.id if model is RunRow else model.run_id  # type: ignore[attr-defined]
    query = select(model.__table__).where(key.in_(run_ids))
    with store.engine.connect() as con:
        frame = pd.read_sql(query, con)
        if clocks and "env_steps" in frame and table != "runs":
            agents = pd.read_sql(
                select(RunRow.id, RunRow.agents).where(RunRow.id.in_(run_ids)), con
            )
            per_run = frame["run_id"].map(agents.set_index("id")["agents"])
            frame["steps_per_agent"] = frame["env_steps"] / per_run
    if table == "runs":
        for column in ("config", "versions"):
            frame[column] = frame[column].map(lambda v: json.dumps(v, sort_keys=True))
        frame = frame.rename(columns={"id": "run_id"})
    return frame


EPISODE_FLUSH_S = 1.0  # episode rows wait at most this long before they are written


class RunSink:
    """The trainer's metrics sink for one run.

    Episode rows are queued on the store and written together, the queue of every run
    of a pack in one transaction, once a second and before anything else is written
    (an evaluation, a policy, a checkpoint, the run's end): a pack of short episodes
    would otherwise queue on the database lock. What a kill -9 loses is at most the
    last second's episodes, all after the last checkpoint, which a resume redoes.
    """

    def __init__(self, store: Store, run_id: int) -> None:
        self.store = store
        self.run_id = run_id

    def episode(self, record: EpisodeRecord) -> None:
        self.store.queue_episode(self.run_id, record)

    def evaluation(self, record: EvalRecord) -> None:
        self.store.flush_episodes()
        r = np.asarray(record.returns)
        with self.store.sessions.begin() as session:
            session.add(
                Evaluation(
                    run_id=self.run_id,
                    index=record.index,
                    env_steps=record.env_steps,
                    agent_steps=record.agent_steps,
                    wall_s=record.wall_s,
                    mean_return=float(r.mean()),
                    std_return=float(r.std()),
                    min_return=float(r.min()),
                    max_return=float(r.max()),
                    episodes=len(r),
                )
            )
            if record.lengths is not None:
                episodes = EvalEpisodes(record.returns, record.lengths, record.upside_down)
                session.flush()  # the evaluation row first: its episodes refer to it
                session.add_all(_episode_rows(self.run_id, record.index, episodes, None))
            run = session.get_one(RunRow, self.run_id)
            run.final_return = float(r.mean())
            if run.best_return is None or r.mean() > run.best_return:
                run.best_return = float(r.mean())

    def checkpoint(self, state: dict[str, Any]) -> None:
        self.store.flush_episodes()
        self.store.save_checkpoint(self.run_id, state)

    def end(self, status: str, message: str | None) -> None:
        self.store.flush_episodes()
        self.store.finish_run(self.run_id, status, message)
        run = self.store.get_run(self.run_id)
        if status == "finished" and not run.config.get("keep_checkpoint", False):
            self.store.remove_checkpoint(self.run_id)

    def policy(self, snapshot: PolicySnapshot) -> None:
        self.store.flush_episodes()
        with self.store.sessions.begin() as session:
            row = session.get(Policy, (self.run_id, snapshot.kind))
            if row is None:
                row = Policy(run_id=self.run_id, kind=snapshot.kind)
                session.add(row)
            row.env_steps = snapshot.env_steps
            row.eval_return = snapshot.eval_return
            row.layout = snapshot.layout
            row.params = snapshot.params.astype(np.float32).tobytes()
