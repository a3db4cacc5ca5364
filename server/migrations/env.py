"""Alembic environment: runs on the connection ``server.migrations.upgrade`` hands over, or on
``sqlalchemy.url`` when Alembic's own command line is used."""
from __future__ import annotations

from alembic import context
from sqlalchemy import engine_from_config, pool

from server.db import Base

config = context.config
target_metadata = Base.metadata


def _run(connection) -> None:
    # batch mode: SQLite cannot ALTER most things in place; PostgreSQL ignores the batching
    context.configure(connection=connection, target_metadata=target_metadata,
                      render_as_batch=True, compare_type=True)
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _run(connection)
        return
    engine = engine_from_config(config.get_section(config.config_ini_section, {}),
                                prefix="sqlalchemy.", poolclass=pool.NullPool)
    with engine.connect() as conn:
        _run(conn)


if context.is_offline_mode():
    context.configure(url=config.get_main_option("sqlalchemy.url"), target_metadata=target_metadata,
                      render_as_batch=True, literal_binds=True)
    with context.begin_transaction():
        context.run_migrations()
else:
    run_migrations_online()
