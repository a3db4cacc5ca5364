"""``lecture serve --grading queue``: the serving process stores the submission as a job,
enqueues it in the same commit, and waits for a grade worker's result (SPEC §11).

The answer is the same as with local grading — 201 with the graded result, within the request
when a worker is free. Limits are read from the shared table, so they hold across processes:
one submission in the queue per student (a partial unique index), submissions and grading
seconds per student over the last minute, a bounded queue. If no worker has beaten its
heartbeat recently the answer is 503 and nothing is stored. A result that takes longer than
``WAIT_SECONDS`` is answered 202: the submission is stored and will be graded; its result
appears at ``GET /api/submissions/{id}``.
"""
from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from datetime import timedelta
from typing import Any

from fastapi import HTTPException, Request
from fastapi.responses import JSONResponse
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from starlette.concurrency import run_in_threadpool

from ..db import Database, utcnow
from ..labs.driver import new_id
from ..labs.models import LabResult
from . import jobs
from .listen import Listener
from .models import DONE, FAILED, QUEUED, GradeJob
from .shared import live_nodes

log = logging.getLogger("lecture.queue")

#: the longest a request waits for its result before it answers 202 (stored, still queued)
WAIT_SECONDS = 60.0
#: how often a waiting request looks at its job when no NOTIFY came
POLL_SECONDS = 1.0
#: jobs waiting for a worker before new submissions are refused with 429
MAX_QUEUED = 200
#: how long this process trusts its last look at the workers' heartbeats and the queue length
CACHE_SECONDS = 1.0
#: wall-clock seconds of grading per student per sliding minute (as local grading)
STUDENT_SECONDS_PER_MINUTE = 20.0


class QueueGrading:
    """The serving process's side of the queue: ``await submit(...)`` → a LabResult or a
    202 response."""

    def __init__(self, db: Database, settings: Any):
        self.db = db
        self.rate_limit = int(getattr(settings, "rate_limit_per_minute", 30))
        self._waiters: dict[int, tuple[asyncio.AbstractEventLoop, asyncio.Event]] = {}
        self._lock = threading.Lock()
        self._listener: Listener | None = None
        self._cache: dict[str, tuple[float, Any]] = {}

    def start(self) -> None:
        self._listener = Listener(self.db.engine.url, [jobs.DONE_CHANNEL], self._done)
        self._listener.start()

    def stop(self) -> None:
        if self._listener is not None:
            self._listener.stop()

    def _done(self, channel: str, payload: str) -> None:
        try:
            job_id = int(payload)
        except ValueError:
            return
        with self._lock:
            waiter = self._waiters.get(job_id)
        if waiter is not None:
            loop, event = waiter
            loop.call_soon_threadsafe(event.set)

    # ---- admission and enqueue (on a thread) ---------------------------------------------

    def _cached(self, name: str, fn):
        """``fn()``, looked up at most once a second (worker liveness, the queue's length)."""
        now = time.monotonic()
        hit = self._cache.get(name)
        if hit is None or now - hit[0] > CACHE_SECONDS:
            hit = (now, fn())
            self._cache[name] = hit
        return hit[1]

    def _queued(self) -> int:
        with self.db.session() as s:
            queued = s.scalar(select(func.count()).where(GradeJob.state == QUEUED))
            assert queued is not None  # COUNT(*) always returns one row
            return queued

    def _enqueue(self, lab_id: str, code: str, student_id: str, address: str) -> tuple[int, str]:
        if not self._cached("workers", lambda: live_nodes(self.db, "worker")):
            raise HTTPException(503, "Grading is unavailable: no grade worker is running "
                                     "(the host starts them with `lecture grade-worker`). Your "
                                     "code was not stored; keep your draft and try again later.")
        since = utcnow() - timedelta(seconds=60)
        with self.db.session() as s:
            recent = s.execute(select(func.count(), func.min(GradeJob.created_at),
                                      func.coalesce(func.sum(GradeJob.seconds), 0.0))
                               .where(GradeJob.student_id == student_id, GradeJob.kind == "grade",
                                      GradeJob.created_at > since)).one()
            count, oldest, seconds = recent
            if count >= self.rate_limit:
                wait = _until(oldest, 60)
                raise HTTPException(429, f"You have submitted {count} times in the last minute "
                                         f"(the limit is {self.rate_limit}); try again in "
                                         f"{wait} s.", headers={"Retry-After": str(wait)})
            if seconds >= STUDENT_SECONDS_PER_MINUTE:
                raise HTTPException(429, f"Your submissions took {seconds:.0f} s of grading in "
                                         f"the last minute (the limit is "
                                         f"{STUDENT_SECONDS_PER_MINUTE:g} s); try again in a "
                                         f"minute.", headers={"Retry-After": "60"})
            if self._cached("queued", self._queued) >= MAX_QUEUED:
                raise HTTPException(429, "The graders are busy with other students' "
                                         "submissions; try again in a few seconds.",
                                    headers={"Retry-After": "5"})
            submission_id = new_id()
            try:
                job = jobs.enqueue(s, submission_id=submission_id, lab_id=lab_id,
                                   student_id=student_id, code=code, address=address)
                s.commit()
            except IntegrityError:
                s.rollback()
                raise HTTPException(429, "Your previous submission is still being graded; wait "
                                         "for its result, then submit again.",
                                    headers={"Retry-After": "1"}) from None
            return job.id, submission_id

    # ---- the request ---------------------------------------------------------------------

    async def submit(self, request: Request, lab, code: str, student_id: str):
        address = request.client.host if request.client else "unknown"
        job_id, submission_id = await run_in_threadpool(self._enqueue, lab.id, code,
                                                        student_id, address)
        loop = asyncio.get_running_loop()
        event = asyncio.Event()
        with self._lock:
            self._waiters[job_id] = (loop, event)
        try:
            deadline = loop.time() + WAIT_SECONDS
            while True:
                event.clear()          # before the look: a NOTIFY during it is not lost
                state = await run_in_threadpool(jobs.state_of, self.db, job_id)
                if state is not None and state[0] in (DONE, FAILED) and state[1]:
                    return LabResult(**state[1])
                left = deadline - loop.time()
                if left <= 0:
                    break
                try:
                    await asyncio.wait_for(event.wait(), min(POLL_SECONDS, left))
                except asyncio.TimeoutError:
                    pass
        finally:
            with self._lock:
                self._waiters.pop(job_id, None)
        return JSONResponse(status_code=202, content={
            "id": submission_id, "status": "queued",
            "detail": f"Your submission is stored and waiting for a grader; it will be graded. "
                      f"Its result will appear at GET /api/submissions/{submission_id} and in "
                      f"your list of submissions."})


def _until(oldest, window: float) -> int:
    if oldest is None:
        return 1
    if oldest.tzinfo is None:
        from datetime import timezone
        oldest = oldest.replace(tzinfo=timezone.utc)
    return max(1, math.ceil((oldest + timedelta(seconds=window) - utcnow()).total_seconds()))
