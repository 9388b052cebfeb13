"""Revision 2: `episodes.complete` (True: the episode ran to its end, False: the budget
cut it off, NULL: unknown, as for every episode recorded before) and `runs.pack` (an id
shared by runs trained together in one process; NULL for a run trained alone).

Revision ID: 2
Revises: 1
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision: str = "2"
down_revision: str | None = "1"
branch_labels: str | None = None
depends_on: str | None = None


def upgrade() -> None:
    op.add_column("episodes", sa.Column("complete", sa.Boolean, nullable=True))
    op.add_column("runs", sa.Column("pack", sa.String(64), nullable=True))
    # A release that predates the migrations reads `meta` only: let it refuse this one.
    op.execute("UPDATE meta SET value = '2' WHERE key = 'schema_version'")


def downgrade() -> None:
    op.execute("UPDATE meta SET value = '1' WHERE key = 'schema_version'")
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("pack")
    with op.batch_alter_table("episodes") as batch:
        batch.drop_column("complete")
