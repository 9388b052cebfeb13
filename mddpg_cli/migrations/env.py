"""Alembic's entry point: migrations run on the connection the store hands over."""

from __future__ import annotations

from alembic import context

from mddpg_cli.errors import MddpgError
from mddpg_cli.models import Base

connection = context.config.attributes.get("connection")
if connection is None:
    raise MddpgError("run migrations through mddpg (`mddpg db upgrade`), not the alembic tool")
context.configure(connection=connection, target_metadata=Base.metadata)
with context.begin_transaction():
    context.run_migrations()
