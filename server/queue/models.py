"""The tables several processes share through one database (SPEC §11): the grading queue,
rate-limit buckets, values every process must agree on (join code, instructor token), the
processes themselves (a heartbeat each), their open sim sessions, and regrade progress."""
from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, BigInteger, Boolean, DateTime, Float, Index, Integer, String, Text, text
from sqlalchemy.orm import Mapped, mapped_column

from ..db import Base, utcnow

#: job states: waiting for a worker, being graded, graded (result stored), given up
QUEUED, RUNNING, DONE, FAILED = "queued", "running", "done", "failed"
#: the partial index that keeps one submission per student in the queue, on both engines
_IN_QUEUE = text("state IN ('queued', 'running') AND kind = 'grade'")


class GradeJob(Base):
    """One submission to grade: its code, who sent it, and where its grading stands.

    The serving process inserts the row (that is the durable store of the submission); a
    worker claims it (``FOR UPDATE SKIP LOCKED``), beats a heartbeat while grading, then writes
    the ``submissions`` row and marks the job done in one transaction."""
    __tablename__ = "grade_jobs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    submission_id: Mapped[str] = mapped_column(String(32), index=True)
    kind: Mapped[str] = mapped_column(String(16), default="grade")     # grade | regrade
    lab_id: Mapped[str] = mapped_column(String(64))
    student_id: Mapped[str] = mapped_column(String(32))
    address: Mapped[str] = mapped_column(String(64), default="")
    code: Mapped[str] = mapped_column(Text)
    seed: Mapped[int | None] = mapped_column(BigInteger, nullable=True)
    state: Mapped[str] = mapped_column(String(16), default=QUEUED)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    worker: Mapped[str | None] = mapped_column(String(80), nullable=True)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    heartbeat_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    """epoch seconds of the grading worker's last beat; a stale one means the worker died"""
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    seconds: Mapped[float | None] = mapped_column(Float, nullable=True)
    """wall-clock seconds the grading took (charged to the student's per-minute budget)"""
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)

    __table_args__ = (
        Index("ix_grade_jobs_state_id", "state", "id"),
        Index("ix_grade_jobs_student_created", "student_id", "created_at"),
        Index("ix_grade_jobs_one_in_queue", "student_id", unique=True,
              postgresql_where=_IN_QUEUE, sqlite_where=_IN_QUEUE),
    )


class RateBucket(Base):
    """A token bucket of a rate limit (``name``) for one key (an address, a student)."""
    __tablename__ = "rate_buckets"
    name: Mapped[str] = mapped_column(String(32), primary_key=True)
    key: Mapped[str] = mapped_column(String(200), primary_key=True)
    tokens: Mapped[float] = mapped_column(Float)
    at: Mapped[float] = mapped_column(Float)
    """epoch seconds of the last change"""


class SharedValue(Base):
    """A value every process must agree on: the first process to start writes it."""
    __tablename__ = "shared_values"
    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(Text)


class ServerNode(Base):
    """A running process (``serve`` or ``worker``) and its last heartbeat."""
    __tablename__ = "server_nodes"
    node: Mapped[str] = mapped_column(String(80), primary_key=True)
    kind: Mapped[str] = mapped_column(String(16))
    seen_at: Mapped[float] = mapped_column(Float)
    started_at: Mapped[float] = mapped_column(Float)


class LiveSessionRow(Base):
    """An open simulation socket of one process, as its live panel entry."""
    __tablename__ = "live_sessions"
    node: Mapped[str] = mapped_column(String(80), primary_key=True)
    sid: Mapped[str] = mapped_column(String(32), primary_key=True)
    sim: Mapped[str] = mapped_column(String(32))
    student_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    since: Mapped[float] = mapped_column(Float)
    running: Mapped[bool] = mapped_column(Boolean, default=False)


class RegradeRun(Base):
    """A regrade's progress, readable by every process."""
    __tablename__ = "regrade_runs"
    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    lab_id: Mapped[str] = mapped_column(String(64))
    status: Mapped[dict[str, Any]] = mapped_column(JSON)
    updated_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
