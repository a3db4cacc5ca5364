"""How a graded child's run can end, as the student is told it, and the time it took."""

from __future__ import annotations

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
