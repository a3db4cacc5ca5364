"""The child's half: confine itself (see layers.py), then load the submission and serve calls.

Everything here runs in the forked child, first as our code and then, once the submission is
exec'd, side by side with hostile code that can rewrite any of it. So nothing it reports is
believed by the parent except the returned values, which the parent re-validates anyway.
"""

from __future__ import annotations

import builtins
import io
import linecache
import os
import sys
import time
import traceback

from . import layers, protocol
from .limits import Limits

FILENAME = "<submission>"
#: how much of a student's own exception message is quoted back (its first line only): enough
#: to recognise the error, too little to carry the hidden inputs out
EXCEPTION_CHARS = 160
#: reply kinds after which the parent ends the session (the rest of a batch is not run)
FATAL_REPLIES = ("output_too_large", "memory")


class OutputTooLarge(BaseException):
    """Raised inside the child when the submission prints more than the cap."""


class _CappedStdout(io.TextIOBase):
    """In-memory stdout: nothing the student prints ever reaches a real fd."""

    def __init__(self, cap: int):
        self.cap = cap
        self.total = 0
        self.parts: list[str] = []

    def writable(self) -> bool:
        return True

    def write(self, s) -> int:
        if not isinstance(s, str):
            raise TypeError(f"write() argument must be str, not {type(s).__name__}")
        self.total += len(s)
        if self.total > self.cap:
            raise OutputTooLarge()
        self.parts.append(s)
        return len(s)

    def take(self, limit: int) -> str:
        text = "".join(self.parts)
        self.parts = []
        return text[:limit]


class _OnlyPreloaded:
    """Meta-path finder: the child has no files, so any module not already loaded is refused."""

    @staticmethod
    def find_spec(name, path=None, target=None):
        raise ModuleNotFoundError(f"module {name!r} is not available in the grader", name=name)


def _cpu() -> float:
    """This process's CPU time so far, to the microsecond. Not ``process_time``: once RLIMIT_CPU
    is set the kernel accounts the process clock in scheduler ticks (4 ms steps here); the
    thread clock stays exact, and the child has one thread (it can start no other)."""
    return time.thread_time()


def _student_traceback(exc: BaseException, limit_chars: int) -> str:
    frames = [f for f in traceback.extract_tb(exc.__traceback__) if f.filename == FILENAME][-5:]
    lines = []
    if frames:
        lines.append("Traceback (your code, most recent call last):")
        for f in frames:
            lines.append(f"  line {f.lineno}, in {f.name}")
            if f.line:
                lines.append(f"    {f.line.strip()[:200]}")
    try:
        text = str(exc)
    except BaseException:
        text = "<unprintable>"
    first = text.strip().split("\n", 1)[0]
    if len(first) > EXCEPTION_CHARS or first != text.strip():
        first = first[:EXCEPTION_CHARS] + " …"
    try:
        kind = str(type(exc).__name__)[:80]
    except BaseException:
        kind = "Exception"
    lines.append(f"{kind}: {first}" if text else kind)
    return "\n".join(lines)[:limit_chars]


REHEARSAL = """
import math
import numpy as np

def f(values, x=0.5, *rest, **options):
    a = np.asarray(values, dtype=float)
    total = 0.0
    for i, v in enumerate(a.tolist()):
        if v > x and i % 2 == 0:
            total += math.sqrt(abs(v))
    near = float(a[np.argmin(np.abs(a - x))])
    return float(np.mean(a)), float(np.min(np.abs(a - x))), near, f"{total:.3f}", [i for i in range(3)]
"""


def rehearse() -> None:
    """Run in the zygote before any fork: walk the path every child takes (decode a request,
    compile and run code, call it, encode and decode values) on our own sample code, so that
    the interpreter's lazily built state -- the compiler's tables, the type attribute cache,
    numpy's dispatch caches -- exists before the fork and is shared, rather than written page
    by page (a copy-on-write fault each) in every child. Nothing of it is kept."""
    import numpy as np

    msg = protocol.loads(protocol.dumps({"op": "load", "code": REHEARSAL}))
    namespace: dict = {"__name__": "submission", "__builtins__": builtins}
    exec(compile(msg["code"], FILENAME, "exec", dont_inherit=True), namespace)
    for args in ([np.linspace(-1.0, 1.0, 40)], [[0.1, 0.7, 0.9], 0.2], [np.ones((3, 2)), np.arange(3)]):
        request = protocol.loads(protocol.dumps({
            "op": "calls", "calls": [{"op": "call", "name": "f", "args": protocol.to_tree(args),
                                      "kwargs": {}, "reply_bytes": 1 << 14}]}))
        call = request["calls"][0]
        try:
            value = namespace["f"](*protocol.from_tree(call["args"]),
                                   **protocol.from_tree(call["kwargs"]))
        except Exception:  # noqa: BLE001 - the sample fails on some inputs, as student code may
            value = (np.arange(4.0), [1, 2])
        reply = protocol.dumps({"ok": True, "value": protocol.to_tree(value, max_items=1 << 13),
                                "stdout": _CappedStdout(1 << 10).take(10), "cpu": _cpu()})
        protocol.from_tree(protocol.loads(reply).get("value"), 1 << 16, 1 << 10)


def run(req_fd: int, resp_fd: int, limits: dict, empty_root: str, vm_size: int) -> None:
    """Entry point in the freshly forked child (``vm_size``: its address space). Never returns."""
    try:
        applied, errors = layers.apply(req_fd, resp_fd, limits, empty_root, vm_size)
        _serve(applied, errors, limits)
    except BaseException:
        pass
    os._exit(0)


def _send(msg: dict, cap: int | None = None) -> None:
    protocol.write_frame(layers.RESP_FD, protocol.dumps(msg, cap))


def _recv() -> dict | None:
    """The next request (None once the parent closed the pipe)."""
    try:
        return protocol.loads(protocol.read_frame(layers.REQ_FD, 1 << 30))
    except protocol.Closed:
        return None


def _serve(applied: dict, errors: dict, limits_dict: dict) -> None:
    limits = Limits.from_dict(limits_dict)  # the same object the parent checks against
    out_cap = limits.output_bytes
    reply_stdout = limits.stdout_reply_bytes
    msg_chars = limits.message_chars
    _send({"op": "hello", "layers": applied, "errors": errors, "pid": os.getpid(), "cpu": _cpu()})

    stdout = _CappedStdout(out_cap)
    sys.stdout = sys.stderr = stdout
    sys.stdin = io.StringIO("")
    sys.meta_path.insert(0, _OnlyPreloaded)
    sys.path_hooks.clear()
    sys.path_importer_cache.clear()

    def fail(kind: str, exc: BaseException | None = None, message: str | None = None) -> dict:
        if message is None:
            assert exc is not None  # every caller passes the exception or the message
            text = _student_traceback(exc, msg_chars)
        else:
            text = message
        return {"ok": False, "kind": kind, "message": text[:msg_chars], "stdout": stdout.take(reply_stdout),
                "cpu": _cpu()}

    def guarded(fn):
        try:
            return fn()
        except OutputTooLarge:
            return fail("output_too_large", message=f"Your code printed more than {out_cap} bytes.")
        except MemoryError as e:
            return fail("memory", e, "Your code ran out of memory (MemoryError).")
        except BaseException as e:
            return fail("exception", e)

    namespace: dict = {"__name__": "submission", "__builtins__": builtins}
    functions: list[str] = []

    msg = _recv()
    if msg is None or msg.get("op") != "load":
        return
    code = msg["code"]

    def load():
        try:
            compiled = compile(code, FILENAME, "exec", dont_inherit=True)
        except (SyntaxError, ValueError) as e:
            line = getattr(e, "lineno", None)
            where = f" (line {line})" if line else ""
            return fail("syntax", message=f"{type(e).__name__}: {getattr(e, 'msg', e)}{where}")
        linecache.cache[FILENAME] = (len(code), None, code.splitlines(True), FILENAME)
        exec(compiled, namespace)
        functions.extend(k for k, v in namespace.items() if callable(v) and isinstance(k, str))
        return {"ok": True, "functions": functions[:1000], "stdout": stdout.take(reply_stdout),
                "cpu": _cpu()}

    _send(guarded(load), None)

    def answer(msg: dict) -> tuple[bytes, bool]:
        """One call's reply frame, and whether the parent ends the session on it."""
        name = msg.get("name")
        fn = namespace.get(name) if isinstance(name, str) else None
        if not callable(fn):
            return protocol.dumps(fail("missing_function", message=f"Your code does not define a "
                                                                   f"function named {name!r}.")), False
        args = protocol.from_tree(msg.get("args", []))
        kwargs = protocol.from_tree(msg.get("kwargs", {}))
        value_cap = msg.get("reply_bytes")
        value_cap = value_cap if type(value_cap) is int and 0 < value_cap <= out_cap else out_cap

        def call():
            value = fn(*args, **kwargs)
            try:
                tree = protocol.to_tree(value, max_items=value_cap // 2)
            except protocol.FrameTooLarge:
                return fail("output_too_large", message=f"The value returned by {name}() is larger than "
                                                        f"{value_cap} bytes.")
            except (protocol.ProtocolError, RecursionError) as e:
                return fail("bad_output", message=f"The value returned by {name}() cannot be graded: {e}")
            return {"ok": True, "value": tree, "stdout": stdout.take(reply_stdout), "cpu": _cpu()}

        reply = guarded(call)
        try:
            data = protocol.dumps(reply)
        except protocol.ProtocolError as e:
            reply = fail("bad_output", message=f"The value returned by {name}() cannot be graded: {e}")
            data = protocol.dumps(reply)
        if len(data) > value_cap + limits.frame_overhead:
            reply = fail("output_too_large", message=f"The value returned by {name}() is {len(data)} "
                                                     f"bytes; the limit is {value_cap}.")
            data = protocol.dumps(reply)
        return data, reply.get("kind") in FATAL_REPLIES

    while True:
        msg = _recv()
        if msg is None:
            return
        # {"op": "calls", "calls": [call, ...]}: several calls in one message, answered one
        # frame each as soon as each returns (so what ran before a crash still counts)
        batch = msg.get("calls") if msg.get("op") == "calls" else [msg]
        for entry in batch if isinstance(batch, list) else ():
            data, fatal = answer(entry if isinstance(entry, dict) else {})
            protocol.write_frame(layers.RESP_FD, data)
            if fatal:
                break
