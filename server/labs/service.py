"""Admission and execution of lab submissions for the HTTP API.

One submission in flight per student, a per-student rate limit over a sliding minute, and a
bounded queue in front of a small thread pool — so grading (which blocks on the sandboxed
child and does numpy work in the parent) never runs on the event loop and a burst of
submissions is answered with 429 instead of piling up.
"""
from __future__ import annotations

import math
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

from server.labs.driver import Runner, grade
from server.labs.models import LabResult
from server.labs.registry import Lab

#: grading threads; each mostly waits on its child, and the machine has two cores
WORKERS = 4
#: submissions allowed to wait for a free thread before new ones get 429
MAX_WAITING = 32
WINDOW_SECONDS = 60.0


class Refused(Exception):
    """A submission not admitted: the router answers 429 with Retry-After."""

    def __init__(self, detail: str, retry_after: int):
        super().__init__(detail)
        self.detail = detail
        self.retry_after = max(1, int(retry_after))


@dataclass
class Admission:
    service: "LabService"
    student_id: str

    def release(self) -> None:
        self.service._release(self.student_id)


class LabService:
    def __init__(self, rate_limit_per_minute: int = 30, workers: int = WORKERS,
                 max_waiting: int = MAX_WAITING):
        self.rate_limit = rate_limit_per_minute
        self.workers = workers
        self.max_waiting = max_waiting
        self.executor = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="grade")
        self._lock = threading.Lock()
        self._in_flight: set[str] = set()
        self._recent: dict[str, deque[float]] = {}
        self._pending = 0                       # running + waiting

    def admit(self, student_id: str) -> Admission:
        """Reserve a grading slot for this student, or raise :class:`Refused`."""
        now = time.monotonic()
        with self._lock:
            if student_id in self._in_flight:
                raise Refused("Your previous submission is still being graded; wait for its "
                              "result, then submit again.", 1)
            recent = self._recent.setdefault(student_id, deque())
            while recent and recent[0] <= now - WINDOW_SECONDS:
                recent.popleft()
            if len(recent) >= self.rate_limit:
                wait = math.ceil(recent[0] + WINDOW_SECONDS - now)
                raise Refused(f"You have submitted {len(recent)} times in the last minute (the "
                              f"limit is {self.rate_limit}); try again in {wait} s.", wait)
            if self._pending >= self.workers + self.max_waiting:
                raise Refused("The grader is busy with other students' submissions; try again "
                              "in a few seconds.", 2)
            recent.append(now)
            self._in_flight.add(student_id)
            self._pending += 1
        return Admission(self, student_id)

    def _release(self, student_id: str) -> None:
        with self._lock:
            self._in_flight.discard(student_id)
            self._pending -= 1

    def grade(self, lab: Lab, code: str, runner: Runner, student_id: str,
              submission_id: str) -> LabResult:
        return grade(lab, code, runner, submission_id=submission_id, student_id=student_id)

    def shutdown(self) -> None:
        self.executor.shutdown(wait=False, cancel_futures=True)
