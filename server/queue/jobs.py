"""The grading queue: a plain table in the shared database, taken with ``FOR UPDATE SKIP LOCKED``.

Why a table and not procrastinate: one small table holds the submission itself (its code, who
sent it, the seed) next to its grading state, so "stored" and "enqueued" are one commit; the
handover is one indexed UPDATE (≈ 2 ms), waking is a NOTIFY, and nothing polls for seconds.
A worker that dies stops beating its heartbeat: after ``LEASE_SECONDS`` any worker puts the job
back in the queue (once), or fails it cleanly with a stored ``error`` result (the second time).
SQLAlchemy drops SKIP LOCKED on SQLite, where the conditional UPDATE alone keeps a job single.
"""
from __future__ import annotations

import logging
import time
from datetime import datetime
from typing import Any

from sqlalchemy import func, select, text, update
from sqlalchemy.orm import Session

from ..db import Database, Submission, utcnow
from .models import DONE, FAILED, QUEUED, RUNNING, GradeJob

log = logging.getLogger("lecture.queue")

#: a running job whose worker has not beaten its heartbeat for this long is taken back
LEASE_SECONDS = 10.0
HEARTBEAT_SECONDS = 1.0
#: the first try and one retry on another worker
MAX_ATTEMPTS = 2
#: NOTIFY channels: a job was queued (workers listen), a job finished (serving processes listen)
JOBS_CHANNEL = "lecture_jobs"
DONE_CHANNEL = "lecture_done"

GAVE_UP = ("Grading stopped twice while your code was running (the grading process ended, "
           "not because of your code). Nothing was scored; submit again, and tell the "
           "instructor if this keeps happening.")


def notify(session: Session, channel: str, payload: str = "") -> None:
    """Queue a NOTIFY (sent when the transaction commits); nothing on SQLite."""
    if session.get_bind().dialect.name == "postgresql":
        session.execute(text("SELECT pg_notify(:c, :p)"), {"c": channel, "p": payload})


def enqueue(session: Session, *, submission_id: str, lab_id: str, student_id: str, code: str,
            address: str = "", kind: str = "grade", seed: int | None = None) -> GradeJob:
    """Add a job to the session (the caller commits: that stores the submission)."""
    job = GradeJob(submission_id=submission_id, kind=kind, lab_id=lab_id, student_id=student_id,
                   address=address[:64], code=code, seed=seed, state=QUEUED, attempts=0)
    session.add(job)
    session.flush()
    notify(session, JOBS_CHANNEL, str(job.id))
    return job


def claim(db: Database, worker: str) -> GradeJob | None:
    """Take the oldest queued job for ``worker`` (marked running, its attempt counted), or None.

    One statement: the oldest queued row not locked by another claimer, updated in place. Its
    commit need not wait for the disk: a claim lost in a crash leaves the job queued, and the
    job would be graded again (its result is stored once, by ``finish``)."""
    oldest = (select(GradeJob.id).where(GradeJob.state == QUEUED).order_by(GradeJob.id)
              .limit(1).with_for_update(skip_locked=True).scalar_subquery())
    with db.session() as s:
        _no_fsync(s)
        job = s.scalars(update(GradeJob)
                        .where(GradeJob.id == oldest, GradeJob.state == QUEUED)
                        .values(state=RUNNING, worker=worker, attempts=GradeJob.attempts + 1,
                                started_at=utcnow(), heartbeat_at=time.time())
                        .returning(GradeJob)).first()
        s.commit()
        return job


def _no_fsync(s: Session) -> None:
    if s.get_bind().dialect.name == "postgresql":
        s.execute(text("SET LOCAL synchronous_commit = off"))


def heartbeat(db: Database, worker: str) -> None:
    with db.session() as s:
        _no_fsync(s)
        s.execute(update(GradeJob).where(GradeJob.worker == worker, GradeJob.state == RUNNING)
                  .values(heartbeat_at=time.time()))
        s.commit()


def finish(db: Database, job: GradeJob, worker: str, result: dict[str, Any], *,
           seconds: float, seed: int | None) -> bool:
    """Store a graded job: the submission row (or a regrade's new result) and the job's state,
    in one commit. False when the job was taken back meanwhile (another worker owns it)."""
    with db.session() as s:
        row = s.scalar(select(GradeJob).where(GradeJob.id == job.id).with_for_update())
        if row is None or row.state != RUNNING or row.worker != worker:
            s.rollback()
            return False
        _store(s, row, result, seed)
        row.state, row.result, row.seconds = DONE, result, round(seconds, 4)
        row.finished_at = utcnow()
        notify(s, DONE_CHANNEL, str(row.id))
        s.commit()
    return True


def _store(s: Session, job: GradeJob, result: dict[str, Any], seed: int | None) -> None:
    status: str = result["status"]  # a LabResult's dump: status is required
    if job.kind == "regrade":
        sub = s.get(Submission, job.submission_id)
        if sub is not None:
            created = sub.created_at
            data = dict(result)
            if created is not None:
                data["created_at"] = created.isoformat()
            sub.status, sub.score, sub.max_score = status, result["score"], result["max_score"]
            sub.result, sub.regraded_at = data, utcnow()
        return
    if status == "rejected":          # refused before running: answered, not stored
        return
    created = datetime.fromisoformat(result["created_at"]) if result.get("created_at") else utcnow()
    s.add(Submission(id=job.submission_id, lab_id=job.lab_id, student_id=job.student_id,
                     code=job.code, status=status, score=result["score"],
                     max_score=result["max_score"], result=result, created_at=created,
                     grading_seed=seed))


def recover(db: Database, failed_result) -> int:
    """Take back running jobs whose worker stopped beating: queued again after the first try,
    failed cleanly (``failed_result(job)`` stored as its result) after the second. Returns how
    many jobs it touched."""
    stale = time.time() - LEASE_SECONDS
    touched = 0
    with db.session() as s:
        rows = list(s.scalars(select(GradeJob)
                              .where(GradeJob.state == RUNNING, GradeJob.heartbeat_at < stale)
                              .order_by(GradeJob.id).limit(50).with_for_update(skip_locked=True)))
        for job in rows:
            touched += 1
            if job.attempts < MAX_ATTEMPTS:
                log.warning("job %s: worker %s stopped; queued again", job.id, job.worker)
                job.state, job.heartbeat_at = QUEUED, None
                notify(s, JOBS_CHANNEL, str(job.id))
            else:
                log.warning("job %s: its worker stopped twice; failed", job.id)
                result = failed_result(job)
                _store(s, job, result, job.seed)
                job.state, job.result, job.error = FAILED, result, GAVE_UP
                job.finished_at = utcnow()
                notify(s, DONE_CHANNEL, str(job.id))
        s.commit()
    return touched


def state_of(db: Database, job_id: int) -> tuple[str, dict[str, Any] | None] | None:
    with db.session() as s:
        row = s.execute(select(GradeJob.state, GradeJob.result).where(GradeJob.id == job_id)).first()
        return (row[0], row[1]) if row else None


def counts(db: Database) -> dict[str, int]:
    """Jobs per state (for /healthz and the benchmark)."""
    with db.session() as s:
        return dict(s.execute(select(GradeJob.state, func.count()).group_by(GradeJob.state)).all())
