"""Grading one submission: open one sandboxed child, run the lab's hidden tests against it.

The driver only needs something with ``session(code)`` — a context manager yielding a child
with ``call(name, *args)`` — which is exactly :class:`server.grader.Grader`'s interface. Logic
tests substitute an in-process fake with the same shape.
"""
from __future__ import annotations

import logging
import secrets
from collections import deque
import time
import uuid
from contextlib import AbstractContextManager
from datetime import datetime, timezone
from typing import Any, Protocol

import numpy as np

from server.grader import Limits, SandboxUnavailable, StudentCodeError
from server.grader.protocol import safe_text
from server.labs.harness import Context, Verdict, Wrong
from server.labs.models import LabResult, Status, TestResult
from server.labs.registry import Lab

log = logging.getLogger(__name__)

#: after one of these the child is gone; later calls are not attempted
FATAL_KINDS = frozenset({"syntax", "timeout", "memory", "crashed", "output_too_large"})


class Child(Protocol):
    def call(self, name: str, *args: Any) -> Any: ...


class Runner(Protocol):
    def session(self, code: str) -> AbstractContextManager[Child]: ...

    def status(self) -> dict[str, Any]: ...


def limits_of(runner: object) -> Limits:
    """The running grader's limits (a runner without its own, like the tests' fake, gets the
    defaults): the one source for every limit the feedback quotes or a check applies."""
    limits = getattr(runner, "limits", None)
    return limits if isinstance(limits, Limits) else Limits()


def explain(err: StudentCodeError, function: str | None, limits: Limits = Limits()) -> str:
    """A StudentCodeError as a sentence the student can act on (limits quoted from ``Limits``)."""
    fn = f"`{function}`" if function else "Your code"
    detail = safe_text((err.message or "").strip())
    if len(detail) > 400:
        detail = detail[:400] + " …"
    kind = err.kind
    if kind == "syntax":
        return f"Python could not read your code: {detail}. Nothing ran; fix it and resubmit."
    if kind == "missing_function":
        return (f"Your code does not define {fn}. Keep the function names and arguments from the "
                f"starter code.")
    if kind == "exception":
        return f"{fn} raised an exception: {detail}"
    if kind == "timeout":
        return (f"{fn} ran out of time (the whole submission gets {limits.cpu_seconds:g} s of CPU "
                f"and {limits.wall_seconds:g} s of wall clock). An endless loop, or a loop over "
                f"something large?")
    if kind == "memory":
        return f"{fn} used more memory than a submission may. Are you building a huge array?"
    if kind == "output_too_large":
        return (f"{fn} returned (or printed) more than the grader accepts ({detail}). A call may "
                f"return about as much as it is given (at most {limits.output_bytes >> 20} MiB) "
                f"and print at most {limits.stdout_reply_bytes >> 10} KiB; return just the value "
                f"asked for, as plain numpy arrays.")
    if kind == "crashed":
        return (f"The process running {fn} ended before it returned a value (exit(), os._exit, "
                f"or a crash). Return the value instead.")
    if kind == "bad_output":
        return (f"{fn} returned something that cannot be sent back as plain data ({detail}). "
                f"Return numbers and numpy arrays.")
    return f"{fn} failed ({kind}): {detail}"


class _TrackedChild:
    """``call`` for the tests: remembers the last function called and a fatal failure, and
    answers calls announced with :meth:`prefetch` from one round trip to the child."""

    def __init__(self, child: Child):
        self._child = child
        self.last_function: str | None = None
        self.fatal: StudentCodeError | None = None
        self.unavailable: SandboxUnavailable | None = None
        self.calls = 0
        self._ahead: deque[tuple[str, tuple, tuple[bool, Any]]] = deque()

    def __call__(self, name: str, *args: Any) -> Any:
        self.last_function = name
        if self.fatal is not None:
            raise self.fatal
        self.calls += 1
        if self._ahead:
            ahead_name, ahead_args, (ok, value) = self._ahead.popleft()
            if ahead_name == name and _same_args(ahead_args, args):
                if ok:
                    return value
                return self._raise(value)
            self._ahead.clear()   # the tests went another way: from here on, call by call
        try:
            return self._child.call(name, *args)
        except SandboxUnavailable as e:  # the grader failed, not the code: no grade from this run
            self.unavailable = e
            raise
        except StudentCodeError as e:
            return self._raise(e)

    def _raise(self, e: StudentCodeError) -> Any:
        if e.kind in FATAL_KINDS:
            self.fatal = e
        raise e

    def prefetch(self, calls: list[tuple[Any, ...]]) -> None:
        """The next calls the tests will make, ``(name, *args)`` each, in their order: sent to
        the child in one message (a child without ``call_many`` just gets them one by one,
        when they are made). Each later ``call`` that matches the next one announced is
        answered from here; a failure is raised when its call is made, where it would have
        been."""
        many = getattr(self._child, "call_many", None)
        if self.fatal is not None or not calls or not callable(many):
            return
        try:
            outcomes = many([(c[0], tuple(c[1:]), {}) for c in calls])
        except SandboxUnavailable as e:
            self.unavailable = e
            raise
        self._ahead.extend((c[0], tuple(c[1:]), o) for c, o in zip(calls, outcomes))


def _same_args(a: tuple, b: tuple) -> bool:
    """Whether a call's arguments are those announced (the very objects, or equal numbers)."""
    if len(a) != len(b):
        return False
    for x, y in zip(a, b):
        if x is y:
            continue
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not (isinstance(x, np.ndarray) and isinstance(y, np.ndarray) and x.dtype == y.dtype
                    and x.shape == y.shape and np.array_equal(x, y, equal_nan=True)):
                return False
        elif type(x) is not type(y) or not isinstance(x, (int, float, str)):
            return False
        elif x != y and not (x != x and y != y):   # equal, or both NaN
            return False
    return True


def _now() -> datetime:
    return datetime.now(timezone.utc)


def _result(lab: Lab, submission_id: str, student_id: str, status: Status, tests: list[TestResult],
            started: float, outcome: dict | None = None, message: str | None = None) -> LabResult:
    # whatever a test quoted from the student's code is shown escaped: no terminal controls,
    # no bidi overrides, no zero-width characters
    tests = [t.model_copy(update={"output": safe_text(t.output)}) for t in tests]
    message = safe_text(message) if message is not None else None
    return LabResult(
        id=submission_id, lab_id=lab.id, student_id=student_id, status=status,
        score=round(sum(t.score for t in tests), 4), max_score=lab.max_score, tests=tests,
        execution_time=round(time.perf_counter() - started, 4), created_at=_now(),
        outcome=outcome, message=message)


def rejected(lab: Lab, message: str, *, submission_id: str | None = None,
             student_id: str = "local") -> LabResult:
    """A submission refused before running (the tests each get 0 with the reason)."""
    started = time.perf_counter()
    tests = [TestResult(name=t.name, score=0, max_score=t.max_score, output=f"Not run: {message}",
                        visibility=t.visibility) for t in lab.tests]
    return _result(lab, submission_id or new_id(), student_id, "rejected", tests, started,
                   message=message)


def new_id() -> str:
    return uuid.uuid4().hex


def check_code(code: str, runner: object = None) -> str | None:
    """Why this code cannot be graded at all, or None (the running grader's Limits decide)."""
    return limits_of(runner).code_problem(code)


def grade(lab: Lab, code: str, runner: Runner, *, submission_id: str | None = None,
          student_id: str = "local", seed: int | None = None) -> LabResult:
    """Run every hidden test of ``lab`` against ``code`` in one sandboxed child.

    The hidden inputs are drawn from ``seed``: by default a fresh secret one per submission,
    so nothing learned from one result's feedback predicts the next one's inputs (tests pass
    a seed to be reproducible). Raises whatever ``runner.session`` raises when no sandbox can
    be had (``SandboxUnavailable``): that is the caller's 503, not the student's fault.
    """
    submission_id = submission_id or new_id()
    limits = limits_of(runner)
    problem = limits.code_problem(code)
    if problem:
        return rejected(lab, problem, submission_id=submission_id, student_id=student_id)
    started = time.perf_counter()
    ctx = Context(ref=lab.reference, seed=secrets.randbits(63) if seed is None else int(seed))
    tests: list[TestResult] = []
    load_error: StudentCodeError | None = None
    try:
        with runner.session(code) as child:
            call = _TrackedChild(child)
            for test in lab.tests:
                tests.append(_run_one(test, call, ctx, limits))
                if call.unavailable is not None:   # whatever a test made of it: the caller's 503
                    raise call.unavailable
                if call.fatal is not None and call.fatal.kind == "syntax":
                    load_error = call.fatal
    except StudentCodeError as e:          # the code failed before any test could run
        load_error = e
    if load_error is not None and not any(t.score for t in tests):
        message = explain(load_error, None, limits)
        tests = [TestResult(name=t.name, score=0, max_score=t.max_score, output=message,
                            visibility=t.visibility) for t in lab.tests]
        return _result(lab, submission_id, student_id, "error", tests, started,
                       message=message)
    return _result(lab, submission_id, student_id, "graded", tests, started, ctx.outcome)


def _run_one(test, call: _TrackedChild, ctx: Context, limits: Limits) -> TestResult:
    def done(score: float, output: str) -> TestResult:
        score = max(0.0, min(float(score), test.max_score))
        return TestResult(name=test.name, score=round(score, 4), max_score=test.max_score,
                          output=output, visibility=test.visibility)

    if call.fatal is not None:
        return done(0, "Not run: " + explain(call.fatal, call.last_function, limits))
    try:
        verdict: Verdict = test.fn(call, ctx)
        return done(verdict.score, verdict.output)
    except Wrong as w:
        return done(w.score, w.message)
    except StudentCodeError as e:
        return done(0, explain(e, call.last_function, limits))
    except SandboxUnavailable:
        raise
    except OverflowError:  # a number too large for a float reached the test's arithmetic
        fn = f"`{call.last_function}`" if call.last_function else "Your code"
        return done(0, f"{fn} returned a number too large to compute with (beyond the range of "
                       f"a float); return ordinary floats.")
    except Exception:  # a bug in trusted test code: never the student's fault
        log.exception("hidden test %r of lab %s failed internally", test.name, "?")
        return done(0, "The grader hit an internal problem in this test (not caused by your "
                       "code). Please tell the instructor.")
