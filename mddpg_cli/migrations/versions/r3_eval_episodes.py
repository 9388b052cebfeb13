"""Revision 3: `eval_episodes`, one row per episode of an evaluation (its return, length
and, for HalfCheetah bodies, the share of its steps spent upside down). Databases from
before have none; `mddpg db backfill` re-simulates each finished run's final policy to
fill its last evaluation, marking the rows with the CPU that simulated them.

Revision ID: 3
Revises: 2
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision: str = "3"
down_revision: str | None = "2"
branch_labels: str | None = None
depends_on: str | None = None


def upgrade() -> None:
    op.create_table(
        "eval_episodes",
        sa.Column("run_id", sa.Integer, primary_key=True),
        sa.Column("evaluation", sa.Integer, primary_key=True),
        sa.Column("episode", sa.Integer, primary_key=True),
        sa.Column("episode_return", sa.Float, nullable=False),
        sa.Column("length", sa.Integer, nullable=False),
        sa.Column("upside_down", sa.Float, nullable=True),
        sa.Column("backfill_cpu", sa.String(200), nullable=True),
        sa.ForeignKeyConstraint(
            ["run_id", "evaluation"],
            ["evaluations.run_id", "evaluations.idx"],
            ondelete="CASCADE",
        ),
    )
    op.execute("UPDATE meta SET value = '3' WHERE key = 'schema_version'")


def downgrade() -> None:
    op.execute("UPDATE meta SET value = '2' WHERE key = 'schema_version'")
    op.drop_table("eval_episodes")
