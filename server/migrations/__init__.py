"""Alembic migrations for the lecture database, shipped inside the package.

``upgrade(engine)`` brings any database to the newest revision: a fresh one gets every table,
one made by an older server is migrated in place (its data kept). A database from before
migrations existed (tables but no ``alembic_version``) holds exactly revision 0001's schema and
is stamped as such first. For a developer: ``alembic -c server/migrations/alembic.ini ...``
works too (``revision --autogenerate`` compares against ``server.db.Base``).
"""
from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import inspect
from sqlalchemy.engine import Engine

HERE = Path(__file__).resolve().parent
#: the schema of the first server release, before migrations were kept
BASELINE = "0001"


def config(engine: Engine | None = None) -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(HERE))
    if engine is not None:
        cfg.set_main_option("sqlalchemy.url", engine.url.render_as_string(hide_password=False)
                            .replace("%", "%%"))
    return cfg


def head() -> str:
    current = ScriptDirectory.from_config(config()).get_current_head()
    assert current is not None, "the migrations folder has no revision"
    return current


def current(engine: Engine) -> str | None:
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Migrate the database behind ``engine`` to ``revision`` (default: the newest)."""
    cfg = config(engine)
    sqlite = engine.dialect.name == "sqlite"
    with engine.connect() as conn:
        if sqlite:
            # a batch migration rebuilds a table (copy, drop, rename): with foreign keys
            # enforced, dropping a referenced table fails. The pragma only works outside a
            # transaction; the keys are checked once the migration is done.
            conn.exec_driver_sql("PRAGMA foreign_keys=OFF")
            conn.commit()
        try:
            with conn.begin():
                cfg.attributes["connection"] = conn
                tables = set(inspect(conn).get_table_names())
                if "students" in tables and "alembic_version" not in tables:
                    command.stamp(cfg, BASELINE)
                command.upgrade(cfg, revision)
                if sqlite:
                    broken = conn.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
                    if broken:
                        raise RuntimeError(f"the migration broke foreign keys: {broken[:5]}")
        finally:
            if sqlite:
                conn.exec_driver_sql("PRAGMA foreign_keys=ON")
                conn.commit()
