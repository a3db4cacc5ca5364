"""An in-process stand-in for the sandboxed grader, for the labs' *logic* tests only.

It runs student code with ``exec`` in this process (no isolation at all), but values cross
the same JSON protocol as the real child, so what the hidden tests see is what they would
see from the sandbox. Integration tests use the real ``server.grader.Grader``.
"""
from __future__ import annotations

import copy
import time
import traceback
from contextlib import contextmanager

from server.grader.protocol import ProtocolError, decode_value, encode_value
from server.labs.driver import StudentCodeError


class FakeChild:
    def __init__(self, namespace: dict):
        self._ns = namespace
        self.started = time.perf_counter()
        self.calls: list[str] = []

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.started

    def call(self, name: str, *args):
        self.calls.append(name)
        fn = self._ns.get(name)
        if not callable(fn):
            raise StudentCodeError("missing_function", f"no function named {name!r}")
        args = decode_value(encode_value(tuple(copy.deepcopy(a) for a in args)))
        try:
            value = fn(*args)
        except Exception as e:  # noqa: BLE001 - the student's exception
            tb = traceback.format_exception_only(type(e), e)[-1].strip()
            raise StudentCodeError("exception", tb) from None
        try:
            return decode_value(encode_value(value, cap=1 << 20))
        except ProtocolError as e:
            raise StudentCodeError("bad_output", str(e)) from None


class FakeRunner:
    def __init__(self):
        self.sessions = 0
        self.last_child: FakeChild | None = None

    @contextmanager
    def session(self, code: str):
        self.sessions += 1
        namespace: dict = {"__name__": "submission"}
        try:
            compiled = compile(code, "submission.py", "exec")
        except SyntaxError as e:
            raise StudentCodeError("syntax", f"line {e.lineno}: {e.msg}") from None
        try:
            exec(compiled, namespace)
        except Exception as e:  # noqa: BLE001
            raise StudentCodeError("exception", f"{type(e).__name__}: {e}") from None
        self.last_child = FakeChild(namespace)
        yield self.last_child
