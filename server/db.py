"""Storage: SQLAlchemy 2 models and the engine (SQLite in WAL mode by default, or PostgreSQL
shared by several processes: SPEC §11).

The schema is owned by the Alembic migrations in ``server/migrations``: ``Database.init()``
upgrades the database to the newest revision at start-up (a data dir made by an older server
is migrated in place and keeps its data). A model change needs a new revision there.
"""
from __future__ import annotations

import os
import re
import secrets
import sqlite3
import threading
from datetime import datetime, timezone
from typing import Any, AsyncIterator

from fastapi import Request
from starlette.concurrency import run_in_threadpool
from sqlalchemy import (JSON, BigInteger, Boolean, DateTime, Float, ForeignKey, Index, Integer, String, Text,
                        create_engine, event)
from sqlalchemy.pool import QueuePool
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


def new_id() -> str:
    return secrets.token_hex(8)


class Base(DeclarativeBase):
    pass


class Student(Base):
    __tablename__ = "students"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(200))
    email: Mapped[str | None] = mapped_column(String(320), nullable=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True, index=True)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    #: sha256 of the personal join code of a roster student (None: registered by themselves)
    join_hash: Mapped[str | None] = mapped_column(String(64), nullable=True)
    #: lower-cased e-mail, how a re-imported roster row finds its student
    email_key: Mapped[str | None] = mapped_column(String(320), nullable=True)
    #: when the student first used their personal link (roster students only)
    joined_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)

    __table_args__ = (Index("ix_students_join_hash", "join_hash", unique=True),
                      Index("ix_students_email_key", "email_key", unique=True))


class QuizAttempt(Base):
    __tablename__ = "quiz_attempts"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    student_id: Mapped[str] = mapped_column(ForeignKey("students.id"), index=True)
    quiz_id: Mapped[str] = mapped_column(String(32), index=True)
    choice: Mapped[int] = mapped_column(Integer)
    correct: Mapped[bool] = mapped_column(Boolean)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    __table_args__ = (Index("ix_quiz_attempts_student_quiz", "student_id", "quiz_id", "id"),)


class ChapterVisit(Base):
    __tablename__ = "chapter_visits"
    student_id: Mapped[str] = mapped_column(ForeignKey("students.id"), primary_key=True)
    chapter_id: Mapped[int] = mapped_column(Integer, primary_key=True)
    first_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class SimRun(Base):
    __tablename__ = "sim_runs"
    student_id: Mapped[str] = mapped_column(ForeignKey("students.id"), primary_key=True)
    sim_id: Mapped[str] = mapped_column(String(32), primary_key=True)
    runs: Mapped[int] = mapped_column(Integer, default=0)
    last_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Submission(Base):
    __tablename__ = "submissions"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    lab_id: Mapped[str] = mapped_column(String(64), index=True)
    student_id: Mapped[str] = mapped_column(ForeignKey("students.id"), index=True)
    code: Mapped[str] = mapped_column(Text)
    status: Mapped[str] = mapped_column(String(16))  # graded | error | rejected
    score: Mapped[float] = mapped_column(Float, default=0.0)
    max_score: Mapped[float] = mapped_column(Float, default=0.0)
    result: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow, index=True)
    #: set when an instructor's regrade re-scored this submission
    regraded_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    #: the secret seed the hidden inputs were drawn from (None: not kept, e.g. older rows);
    #: a regrade grades with the same seed, so only a change of the tests changes a score
    grading_seed: Mapped[int | None] = mapped_column(BigInteger, nullable=True)

    __table_args__ = (Index("ix_submissions_lab_student", "lab_id", "student_id"),)


#: connections each process keeps open to PostgreSQL
POOL_SIZE = int(os.environ.get("LECTURE_DB_POOL_SIZE", "20"))
#: connections over POOL_SIZE (closed again when idle); -1: no bound. Bounded below the app's
#: worker threads, a busy process could have every thread wait for a connection another holds
POOL_OVERFLOW = int(os.environ.get("LECTURE_DB_POOL_OVERFLOW", "-1"))
#: SQLite connections each process keeps open (more are opened when needed, never waited for)
SQLITE_POOL_SIZE = int(os.environ.get("LECTURE_SQLITE_POOL_SIZE", "16"))
#: how long a SQLite writer waits for the database before a clear 503
SQLITE_BUSY_SECONDS = 30.0
#: the advisory lock (any fixed number) held while one process migrates a shared database
MIGRATION_LOCK = 7_243_001


def check_url(url: str) -> str:
    """A database URL the server can use, or ValueError saying what to give instead."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError
    try:
        parsed = make_url(url)
    except ArgumentError:
        raise ValueError(f"{url!r} is not a database URL; give sqlite:///path/lecture.db or "
                         f"postgresql+psycopg://user:password@host:5432/dbname") from None
    if parsed.get_backend_name() not in ("sqlite", "postgresql"):
        raise ValueError(f"the database must be SQLite or PostgreSQL, not "
                         f"{parsed.get_backend_name()!r}")
    if parsed.get_backend_name() == "postgresql" and parsed.get_driver_name() != "psycopg":
        raise ValueError("for PostgreSQL use the psycopg 3 driver: postgresql+psycopg://...")
    return url


# ---- SQLite: the writers of one process take turns in line, not by SQLite's polling -------
#
# SQLite lets one connection write at a time; the others get ``SQLITE_BUSY`` and its busy handler
# retries them after growing sleeps (1, 2, 5 … 100 ms), in no order. Under a class — a hundred
# commits a second, each holding the lock for its fsync — that polling let some writers wait
# seconds while the lock stood free between commits. Here a writer first takes a
# ``threading.Lock`` of the process (woken the moment the previous writer commits), then writes;
# SQLite's own lock, and its busy timeout, still guard against other processes.
#
# The lock is taken before a connection's first INSERT / UPDATE / DELETE / REPLACE (the
# statements after which :mod:`sqlite3` holds a transaction open) and given back when the
# transaction ends: commit, rollback, close, or a statement that left no transaction open.

_WRITE = re.compile(r"\s*(INSERT|UPDATE|DELETE|REPLACE)\b", re.IGNORECASE)
# the table a write statement names (SQLAlchemy's forms: INSERT [OR x] INTO t, REPLACE INTO t,
# UPDATE [OR x] t, DELETE FROM t; the name bare or quoted)
_TARGET = re.compile(r"\s*(?:(INSERT)(?:\s+OR\s+(\w+))?\s+INTO|REPLACE\s+INTO|UPDATE(?:\s+OR\s+\w+)?"
                     r"|DELETE\s+FROM)\s+[\"`\[]?(\w+)", re.IGNORECASE)
_UPSERT = re.compile(r"\bDO\s+UPDATE\b", re.IGNORECASE)
#: the table of :func:`write_target` when a statement's table is not known: every table's
ANY_TABLE = "*"


def write_target(sql: str) -> tuple[str, bool]:
    """``(table, edits)`` of a write statement: the table it names, and whether it may change
    or remove rows already there (UPDATE, DELETE, REPLACE, an upsert) rather than only add new
    ones (INSERT, also ``OR IGNORE`` / ``ON CONFLICT DO NOTHING``). A statement of another form
    is an edit of :data:`ANY_TABLE`. (The schema has no triggers and no ``ON DELETE`` actions,
    so a statement writes the table it names only.)"""
    m = _TARGET.match(sql)
    if m is None:
        return ANY_TABLE, True
    insert, conflict, table = m.groups()
    if sql[m.end():].lstrip('"`]').startswith("."):      # schema.table: not told apart
        return ANY_TABLE, True
    adds_only = insert is not None and (conflict or "").upper() != "REPLACE" \
        and not _UPSERT.search(sql)
    return table.lower(), not adds_only
_BUSY = re.compile(r"\s*PRAGMA\s+busy_timeout\s*=\s*(\d+)", re.IGNORECASE)


def connection_class(timeout: float) -> type[sqlite3.Connection]:
    """A :class:`sqlite3.Connection` subclass whose connections share one write lock (pass as
    ``factory=`` to ``sqlite3.connect``); a writer waits for it as long as SQLite's busy
    timeout (``timeout`` seconds, or what a connection set with ``PRAGMA busy_timeout``)."""
    lock = threading.Lock()

    class Cursor(sqlite3.Cursor):
        connection: "Connection"

        def execute(self, sql: str, parameters: Any = (), /) -> Any:
            conn = self.connection
            conn._before(sql)
            try:
                return super().execute(sql, parameters)
            finally:
                conn._after()

        def executemany(self, sql: str, seq_of_parameters: Any, /) -> Any:
            conn = self.connection
            conn._before(sql)
            try:
                return super().executemany(sql, seq_of_parameters)
            finally:
                conn._after()

    class Connection(sqlite3.Connection):
        #: write transactions ended (committed or rolled back) on every connection of this
        #: class, counted after each ends and while its lock is still held (one at a time)
        writes = 0
        #: per table, ``(adding, editing)``: how many of those transactions wrote it only by
        #: adding rows, and how many (also) by changing or deleting rows (:func:`write_target`)
        table_writes: dict[str, tuple[int, int]] = {}

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self._holds = False
            self._wait = timeout
            self._written: dict[str, bool] = {}    # this transaction's tables → edited

        def cursor(self, factory: Any = Cursor) -> Any:
            return super().cursor(factory)

        def _before(self, sql: str) -> None:
            busy = _BUSY.match(sql)
            if busy:
                self._wait = int(busy.group(1)) / 1000
            if _WRITE.match(sql):
                if not self._holds:
                    if not lock.acquire(timeout=self._wait):
                        raise sqlite3.OperationalError("database is locked (another writer "
                                                       "of this process held it too long)")
                    self._holds = True
                table, edits = write_target(sql)
                self._written[table] = self._written.get(table, False) or edits

        def _after(self) -> None:
            if self._holds and not self.in_transaction:   # autocommit, or the write failed
                self._release()

        def _release(self) -> None:
            if self._holds:
                self._holds = False
                counts = Connection.table_writes
                for table, edited in self._written.items():
                    adding, editing = counts.get(table, (0, 0))
                    counts[table] = (adding, editing + 1) if edited else (adding + 1, editing)
                self._written = {}
                Connection.writes += 1
                lock.release()

        def commit(self) -> None:
            try:
                super().commit()
            finally:
                self._after()

        def rollback(self) -> None:
            try:
                super().rollback()
            finally:
                self._after()

        def close(self) -> None:
            try:
                super().close()
            finally:
                self._release()

    return Connection


class Database:
    """The engine and session factory; ``init()`` migrates the schema to the newest revision."""

    def __init__(self, url: str):
        self.url = url
        self._sqlite_class: type | None = None
        kwargs: dict[str, Any] = {}
        if url.startswith("sqlite"):
            self._sqlite_class = connection_class(SQLITE_BUSY_SECONDS)
            kwargs["connect_args"] = {"check_same_thread": False, "timeout": SQLITE_BUSY_SECONDS,
                                      "factory": self._sqlite_class}
            # Connections are kept (opening one costs its pragmas, and closing the last one
            # checkpoints and deletes the WAL: both per request without a pool), but the pool
            # has no limit: a request holds its connection across thread hops (dependencies
            # and endpoint run on separate worker threads), so with a bounded pool a busy
            # class deadlocks — every worker waits for a connection held by a request that
            # waits for a worker. Connections over SQLITE_POOL_SIZE are closed when returned.
            kwargs.update(poolclass=QueuePool, pool_size=SQLITE_POOL_SIZE, max_overflow=-1)
        elif url.startswith("postgresql"):
            # several processes share one server: each keeps a small pool (SPEC §11), checked
            # before use so a restarted PostgreSQL costs one retry, not a failed request
            kwargs.update(pool_size=POOL_SIZE, max_overflow=POOL_OVERFLOW, pool_timeout=30,
                          pool_pre_ping=True, pool_recycle=1800)
        self.engine = create_engine(url, **kwargs)
        if url.startswith("sqlite"):
            @event.listens_for(self.engine, "connect")
            def _sqlite_pragmas(dbapi_conn, _record):  # noqa: ANN001
                cur = dbapi_conn.cursor()
                cur.execute("PRAGMA journal_mode=WAL")
                cur.execute("PRAGMA synchronous=FULL")  # an acknowledged write survives kill -9
                cur.execute("PRAGMA foreign_keys=ON")
                cur.close()
        self.sessions = sessionmaker(self.engine, expire_on_commit=False)

    def init(self) -> None:
        from .migrations import upgrade
        if self.engine.dialect.name != "postgresql":
            upgrade(self.engine)
            return
        # several processes may start at once: one migrates, the others wait, then find it done
        with self.engine.connect() as conn:
            conn.exec_driver_sql(f"SELECT pg_advisory_lock({MIGRATION_LOCK})")
            try:
                upgrade(self.engine)
            finally:
                conn.exec_driver_sql(f"SELECT pg_advisory_unlock({MIGRATION_LOCK})")
                conn.commit()

    def session(self) -> Session:
        return self.sessions()

    def writes(self) -> int | None:
        """How many write transactions this process has ended on a SQLite database: what was
        read after taking the number N is still current while the number is N. None
        on PostgreSQL, where other processes write too. Like the token cache, this assumes one
        process writes a SQLite database (SPEC §11: several processes share PostgreSQL)."""
        cls = self._sqlite_class
        return None if cls is None else cls.writes  # type: ignore[attr-defined]

    def table_writes(self) -> dict[str, tuple[int, int]] | None:
        """Like :meth:`writes`, per table: ``{table: (adding, editing)}``, the write
        transactions ended that only added rows to it, and those that changed or deleted rows
        of it (a table not named: none yet; :data:`ANY_TABLE`: statements of a form not
        recognised, which may have written any table). A copy, taken before the statements
        whose result it stamps. None on PostgreSQL."""
        cls = self._sqlite_class
        return None if cls is None else dict(cls.table_writes)  # type: ignore[attr-defined]


async def get_db(request: Request) -> AsyncIterator[Session]:
    """FastAPI dependency: one session per request.

    Made on the event loop, which costs no thread hop: a session does no I/O until its first
    statement, which runs on the endpoint's worker thread. Closed on the loop too when that
    does no I/O either (no connection held, or SQLite's local rollback); a PostgreSQL session
    still inside a transaction is closed on a worker thread (a round trip to the server)."""
    session = request.app.state.db.session()
    try:
        yield session
    finally:
        if session.in_transaction() and session.get_bind().dialect.name != "sqlite":
            await run_in_threadpool(session.close)
        else:
            session.close()


# the multi-process tables (grading queue, shared limits, live sessions) share this metadata,
# so the migrations and the models are compared as one schema
from .queue import models as _queue_models  # noqa: E402,F401
