"""The grading process, seen from the app: start it, hand it submissions, get results back.

The trusted half of grading — the labs' hidden tests, numpy adversarial rounds and DAgger
rollouts, talking to the sandboxed child — costs far more CPU than the rest of a request, and
in the web process it would hold the GIL every other request needs. So it runs in a grading
process of its own (``host_child.py``), one per app process, which owns the sandboxed
grader (the zygote) and grades several submissions at once. The app keeps admission,
budgets, the fair queue and storage; its grading threads only wait here for the answer.

The process is spawned and exec'd (``subprocess``, never a fork of this threaded process) in
its own session with a bare environment (the interpreter's search path, the locale, one BLAS
thread), and runs ``NICE`` lower than the app, so the web process's requests come first. It
gets one end of a socket pair and ends when this process ends, however it ends. If it dies,
it is started again; the submissions it was grading are retried once on the new one, and a
second loss is ``SandboxUnavailable`` (the router's 503, nothing stored).

:class:`GradingHost` looks like :class:`server.grader.Grader` to the rest of the app
(``limits``, ``status()``, ``available``, ``zygote_info``, ``start()``, ``stop()``), with
:meth:`GradingHost.grade` in place of sessions.
"""
from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import os
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import Future, TimeoutError as FutureTimeout
from datetime import datetime
from typing import Any

from server.childproc import PACKAGE_ROOT, Spawned, child_env
from server.grader import Limits, SandboxUnavailable
from server.labs.hostlink import pack, read_messages
from server.labs.models import Graded, LabResult
from server.labs.registry import Lab

log = logging.getLogger(__name__)

#: how much lower the grading process runs than the app: the web requests come first
NICE = 5
#: seconds the grading process has to import numpy, start the zygote and self-test it
START_TIMEOUT = 120.0
#: seconds a write to a grading process that reads nothing may block
SEND_TIMEOUT = 20.0
#: seconds a submission waits for its answer: two sandbox runs (the retry of a failed zygote)
#: and a zygote restart between them fit well inside
REPLY_TIMEOUT = 60.0
#: seconds a submission waits for a restarted grading process before its 503
RESTART_WAIT = 30.0
#: longest pause between attempts to start a grading process that keeps failing
MAX_BACKOFF = 30.0


def _graded(reply: dict) -> Graded:
    """A ``done`` answer: the result's JSON as it came, with the fields sent beside it."""
    body = bytes(reply["result"])
    try:
        return Graded(body, reply["status"], float(reply["score"]), float(reply["max_score"]),
                      datetime.fromisoformat(reply["created_at"]))
    except (KeyError, TypeError, ValueError):   # an answer without them: read them from the JSON
        return Graded.of(LabResult.model_validate_json(body))


class HostLost(Exception):
    """The grading process ended (or stopped answering) before it answered."""




class _Process(Spawned):
    """One running grading process: its ``Popen``, the pipe's two views (timed writes on one,
    blocking reads on the other) and the answers awaited, by job id."""

    def __init__(self, popen: subprocess.Popen, writer: socket.socket, reader: socket.socket,
                 ready: dict):
        self.popen, self.writer, self.reader = popen, writer, reader
        self.pid = int(ready.get("pid") or popen.pid)
        self.status: dict = dict(ready.get("status") or {})
        self.zygote: dict = dict(ready.get("zygote") or {})
        self.lock = threading.Lock()
        self.pending: dict[int, Future] = {}
        self.lost = False

    def request(self, job: int, msg: dict) -> Future:
        future: Future = Future()
        with self.lock:
            if self.lost:
                raise HostLost("the grading process has ended")
            self.pending[job] = future
            try:
                self.writer.sendall(pack(msg))
            except OSError as e:
                self.pending.pop(job, None)
                raise HostLost(f"the grading process took no work ({e})") from None
        return future

    def answer(self, msg: dict) -> None:
        with self.lock:
            future = self.pending.pop(msg.get("id"), None)  # type: ignore[arg-type]
        if future is not None:
            future.set_result(msg)

    def ended(self) -> None:
        """The pipe closed: every awaited answer becomes :class:`HostLost`."""
        with self.lock:
            self.lost = True
            pending, self.pending = self.pending, {}
        for future in pending.values():
            future.set_exception(HostLost("the grading process ended before it answered"))

    def stop(self) -> None:
        """Ask it to stop, close the pipe, wait (kill after 10 s)."""
        self.writer.settimeout(1.0)
        try:
            self.writer.sendall(pack({"t": "stop"}))
            self.writer.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        try:
            self.popen.wait(10)
        except subprocess.TimeoutExpired:
            self.kill()
            self.popen.wait(5)
        self.close()


def spawn(limits: Limits, dev_mode: bool, workers: int, nice: int = NICE) -> _Process:
    """Start a grading process and wait for its ``ready`` (its grader started and
    self-tested, available or not)."""
    ours, theirs = socket.socketpair()
    cmd = [sys.executable, "-m", "server.labs.host_child", "--fd", str(theirs.fileno()),
           "--parent", str(os.getpid()), "--workers", str(workers), "--nice", str(nice),
           "--limits", json.dumps(dataclasses.asdict(limits))]
    try:
        popen = subprocess.Popen(cmd + (["--dev-grader"] if dev_mode else []),
                                 pass_fds=(theirs.fileno(),), env=child_env(), cwd=PACKAGE_ROOT,
                                 stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                 start_new_session=True)
    except BaseException:
        ours.close()
        raise
    finally:
        theirs.close()
    reader = ours.dup()
    ours.settimeout(SEND_TIMEOUT)
    reader.settimeout(START_TIMEOUT)
    ready = next(read_messages(reader), None)
    if ready is None or ready.get("t") != "ready":
        popen.kill()
        code = popen.wait()
        ours.close()
        reader.close()
        raise RuntimeError(f"the grading process did not start (exit code {code}); its error "
                           "is in the server log")
    reader.settimeout(None)
    return _Process(popen, ours, reader, ready)


class GradingHost:
    """The app's grading process: started, restarted when it dies, stopped with the app.
    Thread-safe: the app's grading threads call :meth:`grade` at once."""

    def __init__(self, limits: Limits | None = None, dev_mode: bool = False, *,
                 workers: int = 4, nice: int = NICE):
        self.limits = limits or Limits()
        self.dev_mode = dev_mode
        self.workers = max(1, int(workers))
        self.nice = nice
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._proc: _Process | None = None
        self._reason: str = "not started"
        self._stopping = False
        self._restarts = 0
        self._ids = itertools.count(1)

    # ---- start / stop / status ---------------------------------------------------------

    def start(self) -> None:
        """Start the grading process and wait until its grader is ready. Never raises; a
        process that does not start is tried again in the background (see status())."""
        with self._lock:
            self._stopping = False
        if not self._start_once():
            self._restart_later()

    def _start_once(self) -> bool:
        try:
            proc = spawn(self.limits, self.dev_mode, self.workers, self.nice)
        except Exception as e:  # noqa: BLE001 - reported in status(), retried
            log.error("the grading process did not start: %s", e)
            with self._lock:
                self._reason = f"the grading process did not start: {e}"
            return False
        with self._lock:
            if self._stopping:
                proc.stop()
                return True
            self._proc = proc
            self._changed.notify_all()
        threading.Thread(target=self._read, args=(proc,), name="grading-host-reader",
                         daemon=True).start()
        return True

    def _read(self, proc: _Process) -> None:
        for msg in read_messages(proc.reader):
            kind = msg.get("t")
            if kind == "status":
                proc.status = dict(msg.get("status") or {})
                proc.zygote = dict(msg.get("zygote") or {})
            else:
                proc.answer(msg)
        with self._lock:          # first out of sight: a retry waits for the next one
            if self._proc is proc:
                self._proc = None
            if not self._stopping:
                self._reason = "the grading process ended; it is restarting"
        proc.ended()
        if self._stopping:        # stop() waits for it
            return
        code = proc.popen.poll()
        if code is None:          # it closed the pipe but lives on: it is of no more use
            proc.kill()
            code = proc.popen.wait()
        proc.close()
        with self._lock:
            if self._stopping:
                return
            self._reason = f"the grading process ended (exit code {code}); it is restarting"
            self._changed.notify_all()
        log.warning("the grading process %d ended (exit code %s); starting another", proc.pid,
                    code)
        self._restart_later()

    def _restart_later(self) -> None:
        def again() -> None:
            delay = 0.0
            while True:
                time.sleep(delay)
                with self._lock:
                    if self._stopping or self._proc is not None:
                        return
                if self._start_once():
                    with self._lock:
                        self._restarts += 1
                    return
                delay = min(MAX_BACKOFF, max(0.5, 2 * delay))
        threading.Thread(target=again, name="grading-host-restart", daemon=True).start()

    def stop(self) -> None:
        with self._lock:
            self._stopping = True
            proc, self._proc = self._proc, None
            self._reason = "stopped"
            self._changed.notify_all()
        if proc is not None:
            proc.stop()

    def status(self) -> dict:
        """The grading process's grader status (as it last reported it), or why there is no
        grading process; ``process`` says which one answers and how often it was replaced."""
        proc = self._proc
        if proc is None:
            status: dict[str, Any] = {"available": False, "layers": {}, "reason": self._reason,
                                      "dev_mode": self.dev_mode, "landlock_abi": None}
        else:
            status = dict(proc.status)
        status["process"] = {"pid": proc.pid if proc is not None else None,
                             "restarts": self._restarts}
        return status

    @property
    def available(self) -> bool:
        return bool(self.status().get("available"))

    @property
    def zygote_info(self) -> dict:
        proc = self._proc
        return dict(proc.zygote) if proc is not None else {}

    @property
    def pid(self) -> int | None:
        proc = self._proc
        return proc.pid if proc is not None else None

    # ---- grading -----------------------------------------------------------------------

    def _running(self, wait: float) -> _Process | None:
        deadline = time.monotonic() + wait
        with self._lock:
            while (self._proc is None or self._proc.lost) and not self._stopping:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._changed.wait(left)
            return self._proc if self._proc is not None and not self._proc.lost else None

    def grade(self, lab: Lab, code: str, *, student_id: str, submission_id: str,
              seed: int | None = None) -> LabResult:
        """:meth:`grade_json`'s result as a LabResult."""
        return self.grade_json(lab, code, student_id=student_id, submission_id=submission_id,
                               seed=seed).result()

    def grade_json(self, lab: Lab, code: str, *, student_id: str, submission_id: str,
                   seed: int | None = None) -> Graded:
        """Grade on the grading process (hidden inputs drawn from ``seed``). A grading process
        that ends under the submission is replaced and the submission sent once more; a
        second loss, a sandbox that failed twice there, or no grading process within
        ``RESTART_WAIT`` raise SandboxUnavailable (the router's 503: nothing stored)."""
        msg = {"t": "grade", "lab": lab.id, "code": code, "seed": seed,
               "submission_id": submission_id, "student_id": student_id}
        for attempt in (1, 2):
            proc = self._running(RESTART_WAIT)
            if proc is None:
                raise SandboxUnavailable(f"no grading process is running ({self._reason})")
            job = next(self._ids)
            try:
                reply = self._ask(proc, job, {**msg, "id": job})
            except HostLost as e:
                if attempt == 2 or self._stopping:
                    raise SandboxUnavailable(f"the grading process ended while grading this "
                                             f"submission ({e})") from None
                log.warning("the grading process ended during submission %s; retrying it "
                            "once", submission_id)
                continue
            kind = reply.get("t")
            if kind == "done":
                return _graded(reply)
            if kind == "unavailable":
                raise SandboxUnavailable(str(reply.get("message")))
            raise RuntimeError(f"the grading process could not grade submission "
                               f"{submission_id}: {reply.get('message')}")
        raise AssertionError("unreachable")

    def _ask(self, proc: _Process, job: int, msg: dict) -> dict:
        future = proc.request(job, msg)
        try:
            return future.result(REPLY_TIMEOUT)
        except FutureTimeout:
            # a grading process that holds a submission this long is stuck: replace it (the
            # others it holds are retried on the new one)
            log.error("the grading process %d did not answer in %g s; killing it", proc.pid,
                      REPLY_TIMEOUT)
            proc.kill()
            raise HostLost(f"no answer in {REPLY_TIMEOUT:g} s") from None
