"""The trusted parent: starts the zygote, runs the self-test, hands out one child per submission.

Only this side decides anything. It enforces the wall clock (poll deadlines, then SIGKILL
through a pidfd), the output cap (from the frame header, before reading the body), and it
re-checks the key layers of every child from outside through /proc before sending it code.
"""

from __future__ import annotations

import collections
import logging
import os
import signal
import threading
import time
from typing import Any

from . import protocol, selftest
from .control import Forked, SandboxUnavailable, ZygoteClient, is_running, kill_and_close
from .limits import Limits
from .outcomes import KINDS, Elapsed, StudentCodeError, exit_error
from .procview import REQUIRED_LAYERS, cpu_seconds, lost_layers

log = logging.getLogger("server.grader")

#: how long the zygote's notice of a child's end may take (its reaper thread competes for the
#: CPU on a busy machine; without the notice the end cannot be classified as a timeout)
NOTICE_SECONDS = 10.0


class Session:
    """One child serving one submission. Use through ``with grader.session(code) as child``.

    ``vet=False`` (the start-up self-test only, through ``Grader.unvetted_session``) skips the
    per-child /proc check and the warm pool, since the self-test is what establishes which
    layers the check expects."""

    def __init__(self, grader: "Grader", code: str, *, vet: bool = True):
        self._grader = grader
        self._limits = grader.limits
        self._dead: StudentCodeError | None = None
        self._forked: Forked | None = None
        self._killed_for_wall = False
        self._cpu = 0.0
        self.stdout = ""
        self.functions: list[str] = []
        self.layers: dict[str, bool] = {}
        self.layer_errors: dict[str, str] = {}
        self._vet = vet
        self.decode_seconds = 0.0
        """parent CPU time spent decoding this submission's replies (charged to it)"""
        if not isinstance(code, str):
            raise TypeError("code must be a str")
        problem = self._limits.code_problem(code)
        if problem:
            raise StudentCodeError("syntax", problem[0].upper() + problem[1:])
        self._code = code

    # ---------------------------------------------------------------- lifecycle

    def __enter__(self) -> "Session":
        if not self._grader._slots.acquire(timeout=self._limits.wall_seconds):
            raise SandboxUnavailable("the grader is busy: too many submissions at once")
        self._slot_held = True
        self._start = time.monotonic()
        self._deadline = self._start + self._limits.wall_seconds
        try:
            ready = self._grader._take_warm() if self._vet else None
            if ready is None:
                ready = self._grader._ready_child(self._deadline, vet=self._vet)
        except BaseException:
            self._release_slot()
            raise
        self._forked, hello = ready
        self._reader = protocol.FrameReader(self._forked.resp_r)  # nothing follows the hello unasked
        try:
            self.layers = {k: bool(v) for k, v in dict(hello.get("layers", {})).items()}
            self.layer_errors = dict(hello.get("errors", {}))
            self._send_bytes(protocol.dumps({"op": "load", "code": self._code}))
            reply = self._reply("loading your code", self._limits.reply_min_bytes)
            self.functions = [f for f in reply.get("functions", []) if isinstance(f, str)][:1000]
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _release_slot(self) -> None:
        if getattr(self, "_slot_held", False):
            self._slot_held = False
            self._grader._slots.release()

    def close(self) -> None:
        self._release_slot()
        if self._forked is not None:
            # no /proc read here: the zygote's exit notice brings the exact CPU time (elapsed)
            self._exit = self._forked.exit
            kill_and_close(self._forked)
            self._wall_end = time.monotonic()
            self._forked = None
            if self._dead is None:
                self._dead = StudentCodeError("crashed", "This grading session is closed.")

    @property
    def pid(self) -> int | None:
        return self._forked.pid if self._forked else None

    @property
    def elapsed(self) -> Elapsed:
        end = getattr(self, "_wall_end", None) or time.monotonic()
        self._cpu = max(self._cpu, self._read_cpu())
        return Elapsed(round(self._cpu, 4), round(end - getattr(self, "_start", end), 4))

    def _read_cpu(self) -> float:
        if self._forked is None:  # closed: what the zygote's exit notice said, once it came
            slot = getattr(self, "_exit", None)
            return self._cpu if slot is None or slot.cpu is None else slot.cpu
        cpu = cpu_seconds(self._forked.pid)
        return self._cpu if cpu is None else cpu

    # ---------------------------------------------------------------- calls

    def call(self, name: str, *args: Any, **kwargs: Any) -> Any:
        """Call the student's function ``name``; returns the decoded value or raises StudentCodeError."""
        self._check_live()
        if name not in self.functions:
            raise StudentCodeError("missing_function", f"Your code does not define a function named {name!r}.")
        request, value_cap = self._request(name, args, kwargs)
        self._send_bytes(request)
        return self._value(name, self._reply(f"{name}()", value_cap))

    def call_many(self, calls: list[tuple[str, tuple, dict]]) -> list[tuple[bool, Any]]:
        """Make several calls ``(name, args, kwargs)`` in one message: the child runs them in
        this order, exactly as one ``call`` after another would, and answers each as soon as
        it returns. One outcome per call: ``(True, value)``, or ``(False, StudentCodeError)``
        -- after an error that ends the session, every later call gets that same error."""
        self._check_live()
        outcomes: list[tuple[bool, Any] | None] = [None] * len(calls)
        sent: list[tuple[int, str, int]] = []
        parts = []
        for i, (name, args, kwargs) in enumerate(calls):
            if name not in self.functions:   # never sent, as with call()
                outcomes[i] = (False, StudentCodeError(
                    "missing_function", f"Your code does not define a function named {name!r}."))
                continue
            request, value_cap = self._request(name, args, kwargs)
            parts.append(request)
            sent.append((i, name, value_cap))
        if parts:
            self._send_bytes(b'{"op":"calls","calls":[' + b",".join(parts) + b"]}")
        for i, name, value_cap in sent:
            if self._dead is not None:
                outcomes[i] = (False, self._dead)
                continue
            try:
                outcomes[i] = (True, self._value(name, self._reply(f"{name}()", value_cap)))
            except StudentCodeError as e:
                outcomes[i] = (False, e)
        return [o if o is not None else (False, self._dead) for o in outcomes]

    def _check_live(self) -> None:
        if self._dead is not None or self._forked is None:
            raise self._dead or RuntimeError("use the session as a context manager: with grader.session(code) as child")

    def _request(self, name: str, args: tuple, kwargs: dict) -> tuple[bytes, int]:
        """One call's request, and the size its reply may have (as large as the call warrants;
        the child is told so)."""
        request = protocol.dumps({"op": "call", "name": name, "args": protocol.to_tree(list(args)),
                                  "kwargs": protocol.to_tree(kwargs)})
        value_cap = self._limits.reply_bytes(len(request))
        return request[:-1] + b',"reply_bytes":' + str(value_cap).encode() + b"}", value_cap

    def _value(self, name: str, reply: dict) -> Any:
        started = time.thread_time()
        try:
            return protocol.from_tree(reply.get("value"), self._limits.reply_values,
                                      self._limits.reply_containers)
        except protocol.TooComplex as e:
            self._die(StudentCodeError(
                "output_too_large", f"The value returned by {name}() is too complex to grade: {e} "
                                    f"(the limit for one call is {self._limits.reply_values} values "
                                    f"and {self._limits.reply_containers} containers)."))
        except protocol.ProtocolError as e:
            raise StudentCodeError("bad_output", f"The value returned by {name}() cannot be graded: {e}") from None
        finally:
            self._charge_decoding(started)

    def _charge_decoding(self, started: float) -> None:
        """Decoding runs in the trusted parent: its CPU time is the submission's to pay."""
        self.decode_seconds += time.thread_time() - started
        if self.decode_seconds > self._limits.decode_seconds and self._dead is None:
            self._die(StudentCodeError(
                "output_too_large", f"Reading the values your code returned took the grader more "
                                    f"than {self._limits.decode_seconds:g} s; return plain arrays."))

    def _send_bytes(self, data: bytes) -> None:
        assert self._forked is not None  # call() checked it; a dead session raised before
        try:
            protocol.write_frame(self._forked.req_w, data, self._deadline)
        except protocol.Timeout:
            self._die(StudentCodeError(
                "timeout", f"Your code ran for more than {self._limits.wall_seconds:g} s (wall clock)."))
        except OSError:  # BrokenPipeError: the child is gone
            self._die_unavailable_or(self._classify_exit)

    def _reply(self, what: str, value_cap: int) -> dict:
        reply = self._read(value_cap)
        if not isinstance(reply, dict):
            self._die(StudentCodeError("bad_output", "The grader received a malformed reply."))
        cpu = reply.get("cpu")
        if isinstance(cpu, (int, float)) and 0 <= cpu <= self._limits.cpu_seconds + 1:
            self._cpu = max(self._cpu, float(cpu))
        stdout = reply.get("stdout")
        if isinstance(stdout, str):
            self.stdout = (self.stdout + protocol.clean_text(stdout))[-self._limits.stdout_reply_bytes:]
        if reply.get("ok") is True:
            return reply
        kind = reply.get("kind")
        message = reply.get("message")
        if kind not in KINDS or kind in ("timeout", "crashed"):
            kind = "bad_output"
        if not isinstance(message, str):
            message = f"Your code failed while {what}."
        error = StudentCodeError(kind, protocol.safe_text(message[: self._limits.message_chars]))
        if kind in ("syntax", "output_too_large", "memory") or what == "loading your code":
            self._die(error)
        raise error

    def _read(self, value_cap: int) -> Any:
        assert self._forked is not None  # only after a request went to the live child
        try:
            data = self._reader.read_frame(value_cap + self._limits.frame_overhead, self._deadline)
        except protocol.Timeout:
            self._killed_for_wall = True
            self._die(StudentCodeError(
                "timeout", f"Your code ran for more than {self._limits.wall_seconds:g} s (wall clock)."))
        except protocol.FrameTooLarge as e:
            self._die(StudentCodeError(
                "output_too_large", f"Your code produced {e.size} bytes of output; the limit for "
                                    f"this call is {value_cap}."))
        except (protocol.Closed, OSError):
            self._die_unavailable_or(self._classify_exit)
        started = time.thread_time()
        try:
            return protocol.loads(data)
        except protocol.ProtocolError as e:
            self._die(StudentCodeError("bad_output", f"The grader received a malformed reply ({e})."))
        finally:
            self._charge_decoding(started)

    def _die_unavailable_or(self, classify) -> None:
        try:
            self._die(classify())
        except SandboxUnavailable:
            self._die(StudentCodeError("crashed", "The grader stopped during this submission."), quiet=True)
            raise

    def _die(self, error: StudentCodeError, quiet: bool = False) -> None:
        self._dead = error
        self._release_slot()
        if self._forked is not None:
            self._cpu = max(self._cpu, self._read_cpu())
            kill_and_close(self._forked)
            self._wall_end = time.monotonic()
            slot = self._forked.exit
            self._forked = None
            if slot.cpu is not None:
                self._cpu = max(self._cpu, slot.cpu)
        if not quiet:
            raise error

    def _classify_exit(self) -> StudentCodeError:
        """The result pipe closed: find out from the zygote how the child ended."""
        forked = self._forked
        assert forked is not None  # only while the child's pipes are open
        slot = forked.exit
        we_killed = False
        if not slot.event.wait(0.2):
            # alive but its pipe is closed (or the notice is slow): end it ourselves
            we_killed = True
            try:
                signal.pidfd_send_signal(forked.pidfd, signal.SIGKILL)
            except OSError:
                we_killed = False
            slot.event.wait(NOTICE_SECONDS)
        status, cpu = slot.status, slot.cpu or 0.0
        self._cpu = max(self._cpu, cpu)
        if status is None:
            if self._grader._zygote is None or not self._grader._zygote.alive():
                # not the student's doing: the app answers 503 and the submission can be retried
                raise SandboxUnavailable("the grader stopped or restarted during this submission")
            return StudentCodeError("crashed", "Your code's process ended without a report.")
        return exit_error(status, cpu, self._limits.cpu_seconds, we_killed)


class Grader:
    """Owns the zygote. Thread-safe: many sessions may run at once."""

    def __init__(self, limits: Limits | None = None, dev_mode: bool = False, *, warm_children: int = 2,
                 max_sessions: int = 32,
                 _test_skip_layers: tuple[str, ...] = (), _test_zygote_uid: int | None = None):
        self.limits = limits or Limits()
        self.dev_mode = dev_mode
        # Pristine, already confined children waiting for code: fork and confinement (~5 ms)
        # then happen off the critical path whenever the machine has a moment to spare. Each
        # submission still gets its own child; none is ever reused.
        self.warm_children = max(0, int(warm_children))
        # Children alive at once, whatever the caller does (each may use its memory budget).
        self._slots = threading.BoundedSemaphore(max(1, int(max_sessions)))
        self._warm: collections.deque = collections.deque()
        self._warm_wakeup = threading.Event()
        self._warm_stop = threading.Event()
        self._warm_thread: threading.Thread | None = None
        # Tests only: make the child skip some layers, to prove that the grader then fails
        # closed (or, for optional layers, falls back). Never set by the app.
        self._skip_layers = tuple(_test_skip_layers)
        self._zygote_uid = _test_zygote_uid  # tests only: an unprivileged zygote
        if self._skip_layers:
            log.warning("grader started with layers switched off for a test: %s", ", ".join(self._skip_layers))
        self._restart_lock = threading.Lock()
        self._lock = threading.Lock()
        self._zygote: ZygoteClient | None = None
        self._layers: dict[str, bool] = {}
        self._reason: str | None = "not started"
        self._available = False
        self._report: dict = {}
        self._last_restart = 0.0

    # ---------------------------------------------------------------- start / stop / status

    def start(self) -> None:
        """Start the zygote and run the self-test. Never raises; see status()."""
        with self._lock:
            self._stop_locked()
            try:
                self._zygote = ZygoteClient(self.limits, self._skip_layers, self._zygote_uid)
                self._available = True  # provisional, so that the self-test can run sessions
                self._reason = None
                report = selftest.run(self)
                self._report = report
                self._layers = report["layers"]
                missing = [name for name in REQUIRED_LAYERS if not self._layers.get(name)]
                if report.get("failures"):
                    missing += [f"probe:{p}" for p in report["failures"]]
                if missing:
                    self._reason = "sandbox layers missing or not holding: " + ", ".join(missing)
                    if self.dev_mode:
                        log.warning("!" * 72)
                        log.warning("GRADER DEV MODE: grading WITHOUT a complete sandbox (%s). Never do this "
                                    "on a server students can reach.", self._reason)
                        log.warning("!" * 72)
                    else:
                        self._available = False
                        log.error("grader unavailable: %s", self._reason)
                else:
                    log.info("grader ready: layers %s", ", ".join(k for k, v in self._layers.items() if v))
                if self._available and self.warm_children:
                    self._warm_stop.clear()
                    self._warm_thread = threading.Thread(target=self._keep_warm, args=(self._zygote,),
                                                         name="grader-warm", daemon=True)
                    self._warm_thread.start()
            except Exception as e:  # fail closed, never raise to the app
                self._available = False
                self._reason = f"grader start-up failed: {type(e).__name__}: {e}"
                log.exception("grader start-up failed")

    def stop(self) -> None:
        with self._lock:
            self._stop_locked()
            self._available = False
            self._reason = "stopped"

    def _stop_locked(self) -> None:
        self._warm_stop.set()
        self._warm_wakeup.set()
        if self._warm_thread is not None:
            self._warm_thread.join(15)
            self._warm_thread = None
        while self._warm:
            kill_and_close(self._warm.popleft()[1][0])
        if self._zygote is not None:
            self._zygote.stop()
            self._zygote = None

    @property
    def available(self) -> bool:
        return self._available and self._zygote is not None and self._zygote.alive()

    def status(self) -> dict:
        reason = self._reason
        if self._available and self._zygote is not None and not self._zygote.alive():
            reason = self._zygote.death_reason or "the zygote exited"
        return {"available": self.available, "layers": dict(self._layers), "reason": reason,
                "dev_mode": self.dev_mode,
                "landlock_abi": (self._zygote.info.get("landlock_abi") if self._zygote else None)}

    # ---------------------------------------------------------------- sessions

    @property
    def zygote_info(self) -> dict:
        """What the zygote reported at start-up (pid, threads, Landlock ABI, ...)."""
        return dict(self._zygote.info) if self._zygote is not None else {}

    def session(self, code: str) -> Session:
        self.restart_if_dead()
        if not self.available:
            raise SandboxUnavailable(self.status()["reason"] or "the grader is not available")
        return Session(self, code)

    def unvetted_session(self, code: str) -> Session:
        """A session whose child is not checked against the expected layers: only for the
        start-up self-test, which is what establishes those layers. Never for student code."""
        if self._zygote is None:
            raise SandboxUnavailable("the grader is not started")
        return Session(self, code, vet=False)

    def restart_if_dead(self) -> None:
        """A dead zygote (killed by an operator, OOM, ...) is replaced, at most once a second."""
        zygote = self._zygote
        if not self._available or zygote is None or zygote.alive():
            return
        if not self._restart_lock.acquire(blocking=False):
            return  # another thread is restarting it
        try:
            if self._zygote is not zygote or time.monotonic() - self._last_restart < 1.0:
                return
            self._last_restart = time.monotonic()
            log.warning("grader zygote died (%s); restarting", zygote.death_reason)
            self.start()
        finally:
            self._restart_lock.release()

    def _ready_child(self, deadline: float, vet: bool = True) -> tuple[Forked, dict]:
        """Fork a child and wait until it is confined and has said hello (our code only)."""
        forked = self._zygote_fork()
        try:
            os.set_blocking(forked.req_w, False)
            os.set_blocking(forked.resp_r, False)   # every read has a deadline (FrameReader)
            try:
                hello = protocol.loads(protocol.FrameReader(forked.resp_r).read_frame(self.limits.frame_bytes, deadline))
            except protocol.Timeout:
                raise SandboxUnavailable("the sandboxed child did not start in time") from None
            except (protocol.ProtocolError, protocol.Closed, OSError):
                forked.exit.event.wait(1.0)
                raise SandboxUnavailable(f"the sandboxed child did not start (wait status {forked.exit.status})") from None
            if not isinstance(hello, dict) or hello.get("op") != "hello":
                raise SandboxUnavailable("the child did not start properly")
            if vet:
                self._vet_child(forked.pid, dict(hello.get("layers", {})), dict(hello.get("errors", {})))
        except BaseException:
            kill_and_close(forked)
            raise
        return forked, hello

    def _take_warm(self) -> tuple[Forked, dict] | None:
        zygote = self._zygote
        while True:
            try:
                owner, ready = self._warm.popleft()
            except IndexError:
                ready = None
                break
            if owner is zygote and not ready[0].exit.event.is_set() and is_running(ready[0].pidfd):
                break
            kill_and_close(ready[0])  # from a zygote that is gone, or died waiting (killed
            # from outside: its exit notice may not have come yet, its pidfd already says so)
        self._warm_wakeup.set()
        return ready

    def _keep_warm(self, zygote: ZygoteClient) -> None:
        while not self._warm_stop.is_set():
            if len(self._warm) < self.warm_children and zygote is self._zygote and zygote.alive():
                try:
                    ready = self._ready_child(time.monotonic() + 10)
                except Exception:  # noqa: BLE001 - sessions fork on demand meanwhile
                    self._warm_stop.wait(0.5)
                    continue
                if self._warm_stop.is_set():
                    kill_and_close(ready[0])
                    return
                self._warm.append((zygote, ready))
            else:
                self._warm_wakeup.wait(1.0)
                self._warm_wakeup.clear()

    def _zygote_fork(self) -> Forked:
        zygote = self._zygote
        if zygote is None or not self.available:
            raise SandboxUnavailable(self.status()["reason"] or "the grader is not available")
        return zygote.fork()

    def _vet_child(self, pid: int, layers: dict, errors: dict) -> None:
        """Fail closed per child: the layers that held at self-test must hold now, seen from outside."""
        expected = self._layers or {name: True for name in REQUIRED_LAYERS}
        lost = lost_layers(pid, expected, layers)
        if lost and not self.dev_mode:
            raise SandboxUnavailable("a sandbox layer did not hold for this child: " + ", ".join(
                f"{n} ({errors.get(n, '')})" if errors.get(n) else n for n in lost))
