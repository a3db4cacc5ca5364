"""How a graded child's run can end, as the student is told it, and the time it took."""

from __future__ import annotations

import os
import signal
from typing import NamedTuple

#: the kinds of failure a student is told about
KINDS = ("syntax", "exception", "missing_function", "timeout", "memory", "output_too_large",
         "crashed", "bad_output")


class StudentCodeError(Exception):
    """The submission failed in a way the student should be told about."""

    def __init__(self, kind: str, message: str):
        assert kind in KINDS, kind
        super().__init__(f"{kind}: {message}")
        self.kind = kind
        self.message = message


class Elapsed(NamedTuple):
    cpu: float
    wall: float


def exit_error(status: int, cpu: float, cpu_limit: int, we_killed: bool) -> StudentCodeError:
    """What a child's wait status means for the student (``we_killed``: the parent sent the
    SIGKILL because the child closed its result pipe)."""
    if os.WIFSIGNALED(status):
        sig = os.WTERMSIG(status)
        # RLIMIT_CPU has soft = hard, so the kernel sends SIGKILL; the rusage it reports
        # can be a few ticks short of the limit
        if sig in (signal.SIGKILL, signal.SIGXCPU) and cpu >= 0.8 * cpu_limit:
            return StudentCodeError("timeout", f"Your code used more than {cpu_limit} s of CPU time.")
        if sig == signal.SIGKILL and we_killed:
            return StudentCodeError("crashed", "Your code closed the grader's result pipe.")
        if sig == signal.SIGSYS:
            return StudentCodeError("crashed", "Your code made a forbidden system call and was stopped.")
        try:
            name = signal.Signals(sig).name
        except ValueError:
            name = f"signal {sig}"
        return StudentCodeError("crashed", f"Your code's process was killed by {name}.")
    code = os.WEXITSTATUS(status)
    return StudentCodeError("crashed", f"Your code ended its process (exit status {code}) before returning.")
