"""The schema of the first release (revision 1): runs, their episodes, per-agent
returns, evaluations and stored policies, and the `meta` row schema_version = 1.

Revision ID: 1
Revises:
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision: str = "1"
down_revision: str | None = None
branch_labels: str | None = None
depends_on: str | None = None


def upgrade() -> None:
    meta = op.create_table(
        "meta",
        sa.Column("key", sa.String(64), primary_key=True),
        sa.Column("value", sa.String(256), nullable=False),
    )
    op.create_table(
        "runs",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("name", sa.String(200)),
        sa.Column("group_name", sa.String(200)),
        sa.Column("algo", sa.String(32), nullable=False),
        sa.Column("env_id", sa.String(200), nullable=False),
        sa.Column("seed", sa.Integer, nullable=False),
        sa.Column("agents", sa.Integer, nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("message", sa.String(2000)),
        sa.Column("config", sa.JSON, nullable=False),
        sa.Column("versions", sa.JSON, nullable=False),
        sa.Column("device", sa.String(32), nullable=False),
        sa.Column("host", sa.String(200), nullable=False),
        sa.Column("pid", sa.Integer, nullable=False),
        sa.Column("pid_start", sa.BigInteger),
        sa.Column("checkpoint_path", sa.String(1000)),
        sa.Column("checkpoint_env_steps", sa.Integer),
        sa.Column("started_at", sa.DateTime, nullable=False),
        sa.Column("ended_at", sa.DateTime),
        sa.Column("budget", sa.Integer, nullable=False),
        sa.Column("env_steps", sa.Integer, nullable=False),
        sa.Column("agent_steps", sa.Integer, nullable=False),
        sa.Column("episodes", sa.Integer, nullable=False),
        sa.Column("wall_s", sa.Float, nullable=False),
        sa.Column("final_return", sa.Float),
        sa.Column("best_return", sa.Float),
    )
    for column in ("group_name", "algo", "env_id", "status"):
        op.create_index(f"ix_runs_{column}", "runs", [column])
    op.create_table(
        "episodes",
        sa.Column(
            "run_id",
            sa.Integer,
            sa.ForeignKey("runs.id", ondelete="CASCADE"),
            primary_key=True,
        ),
        sa.Column("idx", sa.Integer, primary_key=True),
        sa.Column("env_steps", sa.Integer, nullable=False),
        sa.Column("agent_steps", sa.Integer, nullable=False),
        sa.Column("wall_s", sa.Float, nullable=False),
        sa.Column("selected_agent", sa.Integer, nullable=False),
        sa.Column("episode_return", sa.Float, nullable=False),
        sa.Column("length", sa.Integer, nullable=False),
        sa.Column("sigma", sa.Float),
        sa.Column("distance", sa.Float),
        sa.Column("critic_loss", sa.Float),
        sa.Column("actor_loss", sa.Float),
    )
    op.create_table(
        "agent_episodes",
        sa.Column("run_id", sa.Integer, primary_key=True),
        sa.Column("episode", sa.Integer, primary_key=True),
        sa.Column("agent", sa.Integer, primary_key=True),
        sa.Column("episode_return", sa.Float, nullable=False),
        sa.Column("length", sa.Integer, nullable=False),
        sa.ForeignKeyConstraint(
            ["run_id", "episode"], ["episodes.run_id", "episodes.idx"], ondelete="CASCADE"
        ),
    )
    op.create_table(
        "evaluations",
        sa.Column(
            "run_id",
            sa.Integer,
            sa.ForeignKey("runs.id", ondelete="CASCADE"),
            primary_key=True,
        ),
        sa.Column("idx", sa.Integer, primary_key=True),
        sa.Column("env_steps", sa.Integer, nullable=False),
        sa.Column("agent_steps", sa.Integer, nullable=False),
        sa.Column("wall_s", sa.Float, nullable=False),
        sa.Column("mean_return", sa.Float, nullable=False),
        sa.Column("std_return", sa.Float, nullable=False),
        sa.Column("min_return", sa.Float, nullable=False),
        sa.Column("max_return", sa.Float, nullable=False),
        sa.Column("episodes", sa.Integer, nullable=False),
    )
    op.create_table(
        "policies",
        sa.Column(
            "run_id",
            sa.Integer,
            sa.ForeignKey("runs.id", ondelete="CASCADE"),
            primary_key=True,
        ),
        sa.Column("kind", sa.String(16), primary_key=True),
        sa.Column("env_steps", sa.Integer, nullable=False),
        sa.Column("eval_return", sa.Float),
        sa.Column("layout", sa.JSON, nullable=False),
        sa.Column("params", sa.LargeBinary, nullable=False),
    )
    op.bulk_insert(meta, [{"key": "schema_version", "value": "1"}])


def downgrade() -> None:
    for table in ("policies", "evaluations", "agent_episodes", "episodes", "runs", "meta"):
        op.drop_table(table)
