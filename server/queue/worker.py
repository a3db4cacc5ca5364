"""``lecture grade-worker``: take grading jobs from the shared queue and grade them in this
process's own warm sandbox zygote (SPEC §11). Any number of workers on any machine may share
one database; each takes one job per grading thread, beats a heartbeat while it grades, and
puts back (or fails cleanly) the jobs of workers that stopped beating."""
from __future__ import annotations

import logging
import os
import secrets
import socket
import threading
import time
from typing import Any

from ..db import Database
from ..labs.driver import grade
from ..labs.models import LabResult, TestResult
from ..labs.registry import Registry, registry
from . import jobs
from .listen import Listener
from .models import GradeJob
from .shared import beat_node, drop_node

log = logging.getLogger("lecture.worker")
#: how long an idle grading thread waits for a NOTIFY before it looks at the table anyway
IDLE_POLL_SECONDS = 0.5


def failed_result(labs: Registry, job: GradeJob, message: str = jobs.GAVE_UP) -> dict[str, Any]:
    """The stored result of a job that could not be graded: every test 0, with the reason."""
    lab = labs.get(job.lab_id)
    tests = [TestResult(name=t.name, score=0, max_score=t.max_score, output=message,
                        visibility=t.visibility) for t in (lab.tests if lab else [])]
    return LabResult(id=job.submission_id, lab_id=job.lab_id, student_id=job.student_id,
                     status="error", score=0.0, max_score=lab.max_score if lab else 0.0,
                     tests=tests, execution_time=0.0, created_at=job.created_at,
                     message=message).model_dump(mode="json")


class Worker:
    def __init__(self, db: Database, runner, *, name: str | None = None, threads: int = 4,
                 labs: Registry | None = None):
        self.db = db
        self.runner = runner
        self.name = name or f"worker-{socket.gethostname()}-{os.getpid()}"
        self.threads = max(1, int(threads))
        self.labs = labs or registry()
        self.stopped = threading.Event()
        self._beat_stop = threading.Event()
        self._wake = threading.Condition()
        self._listener: Listener | None = None
        self.graded = 0

    # ---- life ---------------------------------------------------------------------------

    def start(self) -> list[threading.Thread]:
        beat_node(self.db, self.name, "worker")
        if self.db.engine.dialect.name == "postgresql":
            self._listener = Listener(self.db.engine.url, [jobs.JOBS_CHANNEL], self._woken)
            self._listener.start()
        self._beater = threading.Thread(target=self._beat, name="worker-beat", daemon=True)
        self._loops = [threading.Thread(target=self._loop, name=f"worker-{i}", daemon=True)
                       for i in range(self.threads)]
        for t in (self._beater, *self._loops):
            t.start()
        return [self._beater, *self._loops]

    def stop(self, timeout: float = 15.0) -> None:
        """Take no new job, finish the ones in hand (beating meanwhile), then leave."""
        self.stopped.set()
        with self._wake:
            self._wake.notify_all()
        deadline = time.monotonic() + timeout
        for t in getattr(self, "_loops", []):
            t.join(max(0.0, deadline - time.monotonic()))
        self._beat_stop.set()
        if self._listener is not None:
            self._listener.stop()
        try:
            drop_node(self.db, self.name)
        except Exception:  # noqa: BLE001 - the database may be gone already
            log.debug("could not remove the worker's heartbeat row", exc_info=True)

    def _woken(self, channel: str, payload: str) -> None:
        with self._wake:
            self._wake.notify()

    # ---- the loops ----------------------------------------------------------------------

    def _beat(self) -> None:
        last_recover = 0.0
        while not self._beat_stop.wait(jobs.HEARTBEAT_SECONDS):
            try:
                jobs.heartbeat(self.db, self.name)
                beat_node(self.db, self.name, "worker")
                if time.monotonic() - last_recover >= jobs.HEARTBEAT_SECONDS * 2:
                    last_recover = time.monotonic()
                    if jobs.recover(self.db, lambda job: failed_result(self.labs, job)):
                        with self._wake:
                            self._wake.notify_all()
            except Exception:  # noqa: BLE001 - the database restarting: keep beating
                log.exception("heartbeat failed")

    def _loop(self) -> None:
        while not self.stopped.is_set():
            try:
                job = jobs.claim(self.db, self.name)
            except Exception:  # noqa: BLE001
                log.exception("claiming a job failed")
                self.stopped.wait(1.0)
                continue
            if job is None:
                with self._wake:
                    self._wake.wait(IDLE_POLL_SECONDS)
                continue
            self._grade(job)

    def _grade(self, job: GradeJob) -> None:
        from ..grader import SandboxUnavailable
        started = time.perf_counter()
        lab = self.labs.get(job.lab_id)
        seed = job.seed if job.seed is not None else secrets.randbits(63)
        try:
            if lab is None:
                result = failed_result(self.labs, job, f"The lab {job.lab_id!r} no longer exists "
                                                       f"on this server; nothing was graded.")
            else:
                result = grade(lab, job.code, self.runner, submission_id=job.submission_id,
                               student_id=job.student_id, seed=seed).model_dump(mode="json")
        except SandboxUnavailable as e:
            # this worker's sandbox is broken, not the job: hand it back, uncounted, and pause
            log.error("the sandbox is unavailable (%s); job %s handed back", e, job.id)
            self._hand_back(job)
            self.stopped.wait(5.0)
            return
        except Exception as e:  # noqa: BLE001 - a bug in trusted code: fail this job cleanly
            log.exception("grading job %s failed", job.id)
            result = failed_result(self.labs, job, "The grader hit an internal problem with "
                                                   f"this submission ({type(e).__name__}); "
                                                   "please tell the instructor.")
        if jobs.finish(self.db, job, self.name, result, seconds=time.perf_counter() - started,
                       seed=seed):
            self.graded += 1
        else:
            log.warning("job %s was taken back before it finished; result dropped", job.id)

    def _hand_back(self, job: GradeJob) -> None:
        from sqlalchemy import update
        with self.db.session() as s:
            s.execute(update(GradeJob).where(GradeJob.id == job.id, GradeJob.worker == self.name)
                      .values(state=jobs.QUEUED, attempts=GradeJob.attempts - 1,
                              heartbeat_at=None))
            s.commit()


def run(database_url: str, *, threads: int = 4, name: str | None = None,
        dev_grader: bool = False) -> int:
    """The ``grade-worker`` command: start the zygote, take jobs until SIGTERM or Ctrl-C."""
    import signal

    from ..grader import Grader, Limits
    db = Database(database_url)
    db.init()
    grader = Grader(limits=Limits(), dev_mode=dev_grader)
    grader.start()
    status = grader.status()
    if not status.get("available"):
        log.error("the sandbox is unavailable on this machine: %s", status.get("reason"))
        grader.stop()
        return 1
    worker = Worker(db, grader, name=name, threads=threads)
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    worker.start()
    print(f"Grade worker {worker.name}: {worker.threads} grading thread(s), waiting for jobs",
          flush=True)
    done.wait()
    worker.stop()
    grader.stop()
    print(f"Grade worker {worker.name} stopped after {worker.graded} job(s)", flush=True)
    return 0
