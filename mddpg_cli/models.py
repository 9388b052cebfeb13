"""The run database's tables as SQLAlchemy 2.0 ORM models: runs, their episodes (and
each agent's), evaluations (and each of their episodes) and stored policies; Alembic
migrations keep databases in step."""

from __future__ import annotations

from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    ForeignKeyConstraint,
    Integer,
    LargeBinary,
    String,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

RUN_STATUSES = ("running", "finished", "interrupted", "failed", "diverged", "pruned")


class Base(DeclarativeBase):
    pass


class Meta(Base):
    __tablename__ = "meta"
    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(String(256))


class RunRow(Base):
    __tablename__ = "runs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str | None] = mapped_column(String(200))
    group_name: Mapped[str | None] = mapped_column(String(200), index=True)
    algo: Mapped[str] = mapped_column(String(32), index=True)
    env_id: Mapped[str] = mapped_column(String(200), index=True)
    seed: Mapped[int] = mapped_column(Integer)
    agents: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16), index=True)
    message: Mapped[str | None] = mapped_column(String(2000))
    config: Mapped[dict[str, Any]] = mapped_column(JSON)
    versions: Mapped[dict[str, str]] = mapped_column(JSON)
    device: Mapped[str] = mapped_column(String(32))
    host: Mapped[str] = mapped_column(String(200))
    pid: Mapped[int] = mapped_column(Integer)
    pid_start: Mapped[int | None] = mapped_column(BigInteger)  # to tell a reused pid apart
    checkpoint_path: Mapped[str | None] = mapped_column(String(1000))
    checkpoint_env_steps: Mapped[int | None] = mapped_column(Integer)
    started_at: Mapped[datetime] = mapped_column(DateTime)
    ended_at: Mapped[datetime | None] = mapped_column(DateTime)
    budget: Mapped[int] = mapped_column(Integer)
    env_steps: Mapped[int] = mapped_column(Integer, default=0)
    agent_steps: Mapped[int] = mapped_column(Integer, default=0)
    episodes: Mapped[int] = mapped_column(Integer, default=0)
    wall_s: Mapped[float] = mapped_column(Float, default=0.0)
    final_return: Mapped[float | None] = mapped_column(Float)
    best_return: Mapped[float | None] = mapped_column(Float)
    pack: Mapped[str | None] = mapped_column(String(64), default=None)  # runs trained together


class Episode(Base):
    __tablename__ = "episodes"
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True)
    index: Mapped[int] = mapped_column("idx", Integer, primary_key=True)
    env_steps: Mapped[int] = mapped_column(Integer)
    agent_steps: Mapped[int] = mapped_column(Integer)
    wall_s: Mapped[float] = mapped_column(Float)
    selected_agent: Mapped[int] = mapped_column(Integer)
    episode_return: Mapped[float] = mapped_column(Float)  # the selected agent's
    length: Mapped[int] = mapped_column(Integer)
    sigma: Mapped[float | None] = mapped_column(Float)
    distance: Mapped[float | None] = mapped_column(Float)
    critic_loss: Mapped[float | None] = mapped_column(Float)
    actor_loss: Mapped[float | None] = mapped_column(Float)
    # True: ran to its end; False: the budget cut it off; None: not recorded (revision 1).
    complete: Mapped[bool | None] = mapped_column(Boolean, default=None)


class AgentEpisode(Base):
    __tablename__ = "agent_episodes"
    __table_args__ = (
        ForeignKeyConstraint(
            ["run_id", "episode"], ["episodes.run_id", "episodes.idx"], ondelete="CASCADE"
        ),
    )
    run_id: Mapped[int] = mapped_column(Integer, primary_key=True)
    episode: Mapped[int] = mapped_column(Integer, primary_key=True)
    agent: Mapped[int] = mapped_column(Integer, primary_key=True)
    episode_return: Mapped[float] = mapped_column(Float)
    length: Mapped[int] = mapped_column(Integer)


class Evaluation(Base):
    __tablename__ = "evaluations"
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True)
    index: Mapped[int] = mapped_column("idx", Integer, primary_key=True)
    env_steps: Mapped[int] = mapped_column(Integer)
    agent_steps: Mapped[int] = mapped_column(Integer)
    wall_s: Mapped[float] = mapped_column(Float)
    mean_return: Mapped[float] = mapped_column(Float)
    std_return: Mapped[float] = mapped_column(Float)
    min_return: Mapped[float] = mapped_column(Float)
    max_return: Mapped[float] = mapped_column(Float)
    episodes: Mapped[int] = mapped_column(Integer)


class EvalEpisode(Base):
    """One episode of an evaluation: what a claim about the policy's episodes needs
    (revision 3). `upside_down` is recorded for HalfCheetah bodies only. A row written
    after training, by re-simulating the run's stored final policy, names the CPU that
    simulated it in `backfill_cpu` (NULL: recorded as the run evaluated)."""

    __tablename__ = "eval_episodes"
    __table_args__ = (
        ForeignKeyConstraint(
            ["run_id", "evaluation"], ["evaluations.run_id", "evaluations.idx"], ondelete="CASCADE"
        ),
    )
    run_id: Mapped[int] = mapped_column(Integer, primary_key=True)
    evaluation: Mapped[int] = mapped_column(Integer, primary_key=True)
    episode: Mapped[int] = mapped_column(Integer, primary_key=True)
    episode_return: Mapped[float] = mapped_column(Float)
    length: Mapped[int] = mapped_column(Integer)
    upside_down: Mapped[float | None] = mapped_column(Float)  # share of the episode's steps
    backfill_cpu: Mapped[str | None] = mapped_column(String(200), default=None)


class Policy(Base):
    """An unperturbed actor, stored as raw float32 with its layout (no pickle)."""

    __tablename__ = "policies"
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True)
    kind: Mapped[str] = mapped_column(String(16), primary_key=True)  # final | best
    env_steps: Mapped[int] = mapped_column(Integer)
    eval_return: Mapped[float | None] = mapped_column(Float)
    layout: Mapped[dict[str, Any]] = mapped_column(JSON)
    params: Mapped[bytes] = mapped_column(LargeBinary)

    def array(self) -> np.ndarray:
        return np.frombuffer(self.params, dtype=np.float32).copy()


# The tables `mddpg export` writes, by the name it gives them.
TABLES: dict[str, type[Base]] = {
    "runs": RunRow,
    "episodes": Episode,
    "agents": AgentEpisode,
    "evals": Evaluation,
    "eval_episodes": EvalEpisode,
}
