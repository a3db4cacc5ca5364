"""Admission and fair execution of lab submissions for the HTTP API.

Grading blocks (on the grading process, or on a sandboxed child up to its wall-clock limit),
so it runs on a few grading threads, never on the event loop. What keeps one client
from starving the others:

* one submission in flight per student, and at most ``per_address`` per source address
  (settings ``grading_per_address``; the default fits a class of 300 behind one NAT address,
  so the per-student limits are the main guard; lower it where students have addresses of
  their own, and set ``lecture serve --forwarded-allow-ips`` behind a load balancer so the
  address is the client's, not the balancer's);
* budgets over a sliding minute, per student and per address: a number of submissions, and
  the *wall-clock seconds* their grading took (a submission that sleeps to the wall clock
  costs its full five seconds, however little CPU it burns);
* a fair queue: waiting submissions are taken round-robin across source addresses, and the
  queue is never longer than what the threads clear in ``max_wait_seconds``, judged by how
  long recent jobs took (a moving average that starts at, and a floor sized by, the worst
  case ``job_seconds``); past that the answer is 429 with Retry-After, at once. A job that
  still waited longer than ``max_wait_seconds`` (the jobs ahead of it turned slow) is answered
  429 without running, so the worst wait stays bounded.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict, deque
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Callable

from server.grader import SandboxUnavailable
from server.labs.driver import Runner, grade
from server.labs.host import GradingHost
from server.labs.models import Graded, LabResult
from server.labs.registry import Lab

#: grading threads; each mostly waits on its child, and the machine has two cores
WORKERS = 4
WINDOW_SECONDS = 60.0
#: the longest a submission may wait for a grading thread
MAX_WAIT_SECONDS = 10.0
#: how long one submission may hold a thread: the sandbox's wall clock plus the parent's work
JOB_SECONDS = 6.0
#: submissions in flight (running or waiting) per source address (a class behind one address)
PER_ADDRESS = 300
#: the most waiting places however quick recent jobs were
MAX_QUEUE = 512
#: weight of the newest job in the moving average of job durations
JOB_AVERAGE_WEIGHT = 0.2
#: wall-clock seconds of grading per sliding minute
STUDENT_SECONDS_PER_MINUTE = 20.0
ADDRESS_SECONDS_PER_MINUTE = 300 * STUDENT_SECONDS_PER_MINUTE


log = logging.getLogger(__name__)


def _sandbox_back(runner: object, wait: float = 3.0) -> bool:
    """Whether the runner's sandbox is (again) available: a dead zygote is replaced by the
    grader at most once a second, so this waits up to ``wait`` seconds for that."""
    restart = getattr(runner, "restart_if_dead", None)
    deadline = time.monotonic() + wait
    while True:
        if callable(restart):
            restart()
        status = getattr(runner, "status", None)
        if callable(status) and status().get("available"):
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.1)


def grade_in_process(lab: Lab, code: str, runner: Runner, student_id: str,
                     submission_id: str, seed: int | None = None) -> LabResult:
    """Grade here, the hidden tests in this process (hidden inputs drawn from ``seed``: store
    it, and a regrade sees the same inputs); when the sandbox itself failed under it (the
    zygote killed or restarted mid-run: not the student's doing), retry once on the
    restarted grader. A second failure propagates (SandboxUnavailable: the router's 503,
    nothing stored)."""
    try:
        return grade(lab, code, runner, submission_id=submission_id, student_id=student_id,
                     seed=seed)
    except SandboxUnavailable:
        if not _sandbox_back(runner):
            raise
        log.warning("grader failed during submission %s; retrying it once", submission_id)
        return grade(lab, code, runner, submission_id=submission_id, student_id=student_id,
                     seed=seed)


def grade_submission(lab: Lab, code: str, runner: Runner, student_id: str,
                     submission_id: str, seed: int | None = None) -> LabResult:
    """Grade one submission: on the grading process when ``runner`` is the app's
    :class:`~server.labs.host.GradingHost` (the trusted tests run there, off the web
    process), else here (:func:`grade_in_process`: the dev tools, a worker, the tests'
    fakes). Either way a sandbox failure is retried once, and a second one raises
    SandboxUnavailable."""
    if isinstance(runner, GradingHost):
        return runner.grade(lab, code, student_id=student_id, submission_id=submission_id,
                            seed=seed)
    return grade_in_process(lab, code, runner, student_id, submission_id, seed)


def graded_submission(lab: Lab, code: str, runner: Runner, student_id: str,
                      submission_id: str, seed: int | None = None) -> Graded:
    """:func:`grade_submission`, the result as its JSON (as the grading process sent it)."""
    if isinstance(runner, GradingHost):
        return runner.grade_json(lab, code, student_id=student_id, submission_id=submission_id,
                                 seed=seed)
    return Graded.of(grade_in_process(lab, code, runner, student_id, submission_id, seed))


class Refused(Exception):
    """A submission not admitted: the router answers 429 with Retry-After."""

    def __init__(self, detail: str, retry_after: float):
        super().__init__(detail)
        self.detail = detail
        self.retry_after = max(1, math.ceil(retry_after))


@dataclass
class Admission:
    """A reserved place: release it once the submission's answer is out."""
    service: "LabService"
    student_id: str
    address: str
    released: bool = False

    def release(self) -> None:
        if not self.released:
            self.released = True
            self.service._release(self)


@dataclass
class _Window:
    """Events (time, amount) over the last WINDOW_SECONDS."""
    events: deque = field(default_factory=deque)

    def total(self, now: float) -> float:
        while self.events and self.events[0][0] <= now - WINDOW_SECONDS:
            self.events.popleft()
        return sum(amount for _, amount in self.events)

    def count(self, now: float) -> int:
        self.total(now)
        return len(self.events)

    def retry_after(self, now: float) -> float:
        return self.events[0][0] + WINDOW_SECONDS - now if self.events else 1.0


class LabService:
    def __init__(self, rate_limit_per_minute: int = 30, workers: int = WORKERS, *,
                 max_wait_seconds: float = MAX_WAIT_SECONDS, job_seconds: float = JOB_SECONDS,
                 max_waiting: int | None = None, per_address: int = PER_ADDRESS,
                 student_seconds: float = STUDENT_SECONDS_PER_MINUTE,
                 address_seconds: float = ADDRESS_SECONDS_PER_MINUTE):
        self.rate_limit = rate_limit_per_minute
        self.workers = max(1, int(workers))
        self.per_address = per_address
        self.student_seconds = student_seconds
        self.address_seconds = address_seconds
        #: waiting places at worst (every job its full job_seconds): the floor of the queue
        self.max_waiting = max(1, int(self.workers * max_wait_seconds // job_seconds)
                               if max_waiting is None else int(max_waiting))
        self._adaptive = max_waiting is None
        self.max_wait_seconds = max_wait_seconds
        self._job_average = job_seconds   # seconds a recent job took, moving average
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._in_flight: set[str] = set()
        self._per_address: dict[str, int] = {}
        self._submits: dict[str, _Window] = {}
        self._seconds: dict[str, _Window] = {}
        self._queues: OrderedDict[str, deque] = OrderedDict()   # address → waiting jobs
        self._pending = 0                       # admitted, not yet released: running + waiting
        self._threads: list[threading.Thread] = []
        self._stopped = False

    # ---- admission ---------------------------------------------------------------------

    def admit(self, student_id: str, address: str = "local") -> Admission:
        """Reserve a place for this student's submission, or raise :class:`Refused`."""
        now = time.monotonic()
        with self._lock:
            if student_id in self._in_flight:
                raise Refused("Your previous submission is still being graded; wait for its "
                              "result, then submit again.", 1)
            if self._per_address.get(address, 0) >= self.per_address:
                raise Refused(f"{self.per_address} submissions from your network address are "
                              f"already being graded; wait for their results.", 2)
            submits = self._submits.setdefault(student_id, _Window())
            if submits.count(now) >= self.rate_limit:
                wait = submits.retry_after(now)
                raise Refused(f"You have submitted {submits.count(now)} times in the last minute "
                              f"(the limit is {self.rate_limit}); try again in "
                              f"{math.ceil(wait)} s.", wait)
            for key, budget, whose in ((f"s:{student_id}", self.student_seconds, "Your"),
                                       (f"a:{address}", self.address_seconds,
                                        "Your network address's")):
                window = self._seconds.get(key)
                if window is not None and window.total(now) >= budget:
                    wait = window.retry_after(now)
                    raise Refused(f"{whose} submissions took {window.total(now):.0f} s of grading "
                                  f"in the last minute (the limit is {budget:g} s); try again in "
                                  f"{math.ceil(wait)} s.", wait)
            if self._pending >= self.workers + self.waiting_places():
                raise Refused("The grader is busy with other students' submissions; try again "
                              "in a few seconds.", 2)
            submits.events.append((now, 1))
            self._in_flight.add(student_id)
            self._per_address[address] = self._per_address.get(address, 0) + 1
            self._pending += 1
        return Admission(self, student_id, address)

    def waiting_places(self) -> int:
        """How many may wait now: what the threads clear in max_wait_seconds at the pace of
        recent jobs (never fewer than the worst-case floor, never more than MAX_QUEUE)."""
        if not self._adaptive:
            return self.max_waiting
        fit = int(self.workers * self.max_wait_seconds / max(self._job_average, 1e-3))
        return max(self.max_waiting, min(MAX_QUEUE, fit))

    def _release(self, admission: Admission) -> None:
        with self._lock:
            self._pending -= 1
            self._in_flight.discard(admission.student_id)
            n = self._per_address.get(admission.address, 0) - 1
            if n > 0:
                self._per_address[admission.address] = n
            else:
                self._per_address.pop(admission.address, None)

    # ---- fair execution ----------------------------------------------------------------

    def submit(self, admission: Admission, fn: Callable[..., Any], *args: Any) -> Future:
        """Queue ``fn(*args)`` for a grading thread; returns its Future. Waiting submissions
        are served round-robin across source addresses; the wall-clock seconds the job takes
        are charged to the student and to the address."""
        future: Future = Future()
        with self._lock:
            self._ensure_threads()
            self._queues.setdefault(admission.address, deque()).append(
                (admission, fn, args, future, time.monotonic()))
            self._wake.notify()
        return future

    def _ensure_threads(self) -> None:
        while len(self._threads) < self.workers:
            t = threading.Thread(target=self._work, name=f"grade-{len(self._threads)}", daemon=True)
            self._threads.append(t)
            t.start()

    def _next(self):
        """The next job, round-robin over addresses (lock held)."""
        address, queue = next(iter(self._queues.items()))
        job = queue.popleft()
        del self._queues[address]
        if queue:
            self._queues[address] = queue  # to the back of the rotation
        return job

    def _work(self) -> None:
        while True:
            with self._lock:
                while not self._queues and not self._stopped:
                    self._wake.wait()
                if self._stopped:
                    return
                admission, fn, args, future, queued = self._next()
            started = time.monotonic()
            if started - queued > self.max_wait_seconds:
                if future.set_running_or_notify_cancel():
                    future.set_exception(Refused(
                        "The grader is busy with other students' submissions (yours waited "
                        f"{started - queued:.0f} s and was not run); try again in a few "
                        "seconds.", 2))
                continue
            try:
                if future.set_running_or_notify_cancel():
                    try:
                        future.set_result(fn(*args))
                    except BaseException as e:  # noqa: BLE001 - handed to the awaiting request
                        future.set_exception(e)
            finally:
                took = time.monotonic() - started
                now = time.monotonic()
                with self._lock:
                    self._job_average += JOB_AVERAGE_WEIGHT * (took - self._job_average)
                    for key in (f"s:{admission.student_id}", f"a:{admission.address}"):
                        self._seconds.setdefault(key, _Window()).events.append((now, took))

    def cancel(self, admission: Admission) -> None:
        """Admitted but never submitted: give the place back."""
        admission.release()

    # ---- grading -----------------------------------------------------------------------

    def grade(self, lab: Lab, code: str, runner: Runner, student_id: str,
              submission_id: str, seed: int | None = None) -> LabResult:
        """Grade on ``runner`` (see :func:`grade_submission`)."""
        return grade_submission(lab, code, runner, student_id, submission_id, seed)

    def grade_json(self, lab: Lab, code: str, runner: Runner, student_id: str,
                   submission_id: str, seed: int | None = None) -> Graded:
        """Grade on ``runner`` (see :func:`graded_submission`)."""
        return graded_submission(lab, code, runner, student_id, submission_id, seed)

    def shutdown(self) -> None:
        with self._lock:
            self._stopped = True
            for queue in self._queues.values():
                for _, _, _, future, _ in queue:
                    future.cancel()
            self._queues.clear()
            self._wake.notify_all()
