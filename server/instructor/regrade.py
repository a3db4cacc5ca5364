"""Regrade a lab: every stored submission graded again with the lab's current hidden tests.

A :class:`Regrades` registry runs one job per lab at a time on its own thread (grading blocks
on the sandbox) and keeps the jobs in this process; the router polls ``status()``. Each
submission's new result replaces its stored one in its own commit, so a stopped server leaves
every submission with one whole result. The summary says how many scores changed, up and down.
"""
from __future__ import annotations

import logging
import threading
import uuid
from dataclasses import dataclass, field
from datetime import datetime
from typing import Callable

from sqlalchemy import select

from ..db import Database, Submission, utcnow
from ..labs.service import grade_submission
from ..labs.registry import Lab

log = logging.getLogger(__name__)
KEEP_JOBS = 20


@dataclass
class Job:
    id: str
    lab_id: str
    total: int = 0
    done: int = 0
    state: str = "running"            # running | done | failed
    changed: int = 0
    up: int = 0
    down: int = 0
    unchanged: int = 0
    failed: int = 0
    error: str | None = None
    started_at: datetime = field(default_factory=utcnow)
    finished_at: datetime | None = None
    changes: list[dict] = field(default_factory=list)

    def status(self) -> dict:
        return {"id": self.id, "lab_id": self.lab_id, "state": self.state, "total": self.total,
                "done": self.done, "changed": self.changed, "up": self.up, "down": self.down,
                "unchanged": self.unchanged, "failed": self.failed, "error": self.error,
                "started_at": self.started_at, "finished_at": self.finished_at,
                "changes": self.changes[:500]}


class Busy(Exception):
    def __init__(self, job: Job):
        self.job = job


class Regrades:
    def __init__(self) -> None:
        self._jobs: dict[str, Job] = {}
        self._lock = threading.Lock()

    def get(self, job_id: str) -> Job | None:
        return self._jobs.get(job_id)

    def start(self, db: Database, lab: Lab, grader, on_done: Callable[[Job], None] | None = None
              ) -> Job:
        with self._lock:
            for job in self._jobs.values():
                if job.lab_id == lab.id and job.state == "running":
                    raise Busy(job)
            job = Job(id=uuid.uuid4().hex, lab_id=lab.id)
            self._jobs[job.id] = job
            old = [j for j in self._jobs.values() if j.state != "running"]
            for j in old[:-KEEP_JOBS]:
                self._jobs.pop(j.id, None)
        thread = threading.Thread(target=self._run, args=(job, db, lab, grader, on_done),
                                  name=f"regrade-{lab.id}", daemon=True)
        thread.start()
        return job

    def _run(self, job: Job, db: Database, lab: Lab, grader, on_done) -> None:
        try:
            with db.session() as s:
                ids = list(s.scalars(select(Submission.id).where(Submission.lab_id == lab.id)
                                     .order_by(Submission.created_at)))
            job.total = len(ids)
            for sub_id in ids:
                self._one(job, db, lab, grader, sub_id)
                job.done += 1
            job.state = "done"
        except Exception as e:  # noqa: BLE001 - reported to the instructor, server stays up
            log.exception("regrade of %s failed", lab.id)
            job.state, job.error = "failed", f"{type(e).__name__}: {e}"
        finally:
            job.finished_at = utcnow()
            if on_done:
                on_done(job)

    def _one(self, job: Job, db: Database, lab: Lab, grader, sub_id: str) -> None:
        with db.session() as s:
            sub = s.get(Submission, sub_id)
            if sub is None:
                return
            code, student_id, old_score = sub.code, sub.student_id, sub.score
            created, seed = sub.created_at, sub.grading_seed
        try:
            # the stored seed redraws the same hidden inputs; without one (not kept) the
            # inputs are fresh, and code with partial credit may score a little differently
            # (on the app's grading process, like a student's submission)
            result = grade_submission(lab, code, grader, student_id, sub_id, seed)
        except Exception as e:  # noqa: BLE001 - e.g. the sandbox went away: keep the old score
            job.failed += 1
            log.warning("regrade of submission %s failed: %s", sub_id, e)
            return
        data = result.model_dump(mode="json")
        data["created_at"] = created.isoformat() if created else data["created_at"]
        with db.session() as s:
            sub = s.get(Submission, sub_id)
            if sub is None:
                return
            sub.status, sub.score, sub.max_score = result.status, result.score, result.max_score
            sub.result = data
            sub.regraded_at = utcnow()
            s.commit()
        if abs(result.score - old_score) > 1e-9:
            job.changed += 1
            if result.score > old_score:
                job.up += 1
            else:
                job.down += 1
            job.changes.append({"submission_id": sub_id, "student_id": student_id,
                                "old": old_score, "new": result.score})
        else:
            job.unchanged += 1
