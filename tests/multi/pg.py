"""PostgreSQL for the tests (SPEC §11): a plugin loaded by ``tests/conftest.py``.

The server is the one ``.ci/run`` starts (``.ci/pg-cluster``), named by LECTURE_TEST_PG_URL.
Without it a test that needs PostgreSQL is skipped on a developer's machine and FAILS under CI
(CI=true). The storage, class-server and lab API tests run twice through the ``database_url``
fixture, which ``app_factory`` passes to the app: SQLite (None) and a real PostgreSQL database,
migrated once per session and emptied before each test.
"""
from __future__ import annotations

import os
import uuid
from pathlib import Path

import pytest

#: the test modules that run against both databases
BOTH_DATABASES = ("tests/class/test_instructor_api.py", "tests/class/test_roster.py",
                  "tests/class/test_security.py", "tests/labs/test_labs_api.py",
                  "tests/test_api.py")
ROOT = Path(__file__).resolve().parents[2]


def pg_base_url() -> str:
    url = os.environ.get("LECTURE_TEST_PG_URL")
    if url:
        return url
    message = ("PostgreSQL is needed: set LECTURE_TEST_PG_URL (`.ci/run` starts a throwaway "
               "server with .ci/pg-cluster)")
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(message)
    pytest.skip(message)


def new_database(prefix: str = "t") -> str:
    """A new, empty database on the test server; returns its URL."""
    from sqlalchemy import create_engine
    from sqlalchemy.engine import make_url
    base = make_url(pg_base_url())
    name = f"{prefix}_{uuid.uuid4().hex[:10]}"
    admin = create_engine(base.set(database="postgres"), isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.exec_driver_sql(f'CREATE DATABASE "{name}"')
    admin.dispose()
    return base.set(database=name).render_as_string(hide_password=False)


@pytest.fixture(scope="session")
def pg_url():
    """A fresh database of the test server for this session (not migrated)."""
    return new_database("session")


@pytest.fixture(scope="session")
def _pg_app_url(pg_url):
    from server.db import Database
    db = Database(pg_url)
    db.init()
    tables = [t for t in db.engine.dialect.get_table_names(db.engine.connect())
              if t != "alembic_version"]
    db.engine.dispose()
    return pg_url, tables


def empty(url: str, tables: list[str]) -> None:
    from sqlalchemy import create_engine
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.exec_driver_sql("TRUNCATE " + ", ".join(f'"{t}"' for t in tables)
                             + " RESTART IDENTITY CASCADE")
    engine.dispose()


@pytest.fixture
def database_url(request):
    """None (SQLite in the data dir) or, for the ``postgresql`` parameter, an emptied
    PostgreSQL database at the newest revision."""
    if getattr(request, "param", "sqlite") == "sqlite":
        return None
    url, tables = request.getfixturevalue("_pg_app_url")
    empty(url, tables)
    return url


def pytest_generate_tests(metafunc):
    if "database_url" not in metafunc.fixturenames:
        return
    path = Path(str(metafunc.definition.path)).resolve()
    try:
        rel = path.relative_to(ROOT).as_posix()
    except ValueError:
        return
    if rel in BOTH_DATABASES and "sqlite" not in metafunc.function.__name__:
        metafunc.parametrize("database_url", ["sqlite", "postgresql"], indirect=True)
