"""What a lab's hidden tests (``labs/<id>/tests.py``) are written with.

Hidden tests are trusted code that runs in the server process. They never see the student's
code: they get ``call(name, *args)``, which runs one of the student's functions in the
sandboxed child and returns the decoded value. Expected answers come from the lab's
reference module, computed here in the parent — they never enter the child.

A test is a function ``(call, ctx) -> Verdict``. Raising :class:`Wrong` is a shortcut for
"no points, and here is why"; a :class:`~server.grader.StudentCodeError` raised by ``call``
is caught by the driver and explained there.
"""
from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any, Callable, Literal, Protocol

import numpy as np

Visibility = Literal["visible", "hidden", "after_due_date", "after_published"]  # Gradescope's


class Call(Protocol):
    def __call__(self, name: str, *args: Any) -> Any: ...


def prefetch(call: Call, *calls: tuple[Any, ...]) -> None:
    """Announce the next calls ``(name, *args)`` a test will make, in their order, so the
    grader sends them to the child in one message instead of one round trip each. Only for
    calls whose arguments do not depend on what earlier ones returned; the test then makes
    them with ``call`` as usual and gets the same values and errors, at the same points.
    (A ``call`` without the ability, as in some logic tests, ignores it.)"""
    ahead = getattr(call, "prefetch", None)
    if callable(ahead):
        ahead(list(calls))


@dataclass(frozen=True)
class Verdict:
    """The points a test awards and the feedback the student reads."""
    score: float
    output: str


class Wrong(Exception):
    """Raised inside a test: zero points, with ``message`` as the feedback."""

    def __init__(self, message: str, score: float = 0.0):
        super().__init__(message)
        self.message = message
        self.score = score


@dataclass
class Context:
    """Shared by the tests of one submission, in order."""
    ref: ModuleType
    """the lab's reference solution (trusted; parent only)"""
    outcome: dict[str, Any] | None = None
    """data for the result panel's plot, set by whichever test produces it"""
    cache: dict[str | tuple[str, str], Any] = field(default_factory=dict)
    """results one test computes and a later one reuses (e.g. a whole DAgger run)"""
    seed: int = 0
    """this submission's server-side secret seed; hidden inputs come from :meth:`rng`"""

    def rng(self, name: str) -> np.random.Generator:
        """A generator for the inputs called ``name``, drawn afresh for every submission (from
        its seed) and independent of which other tests ran: the same name gives the same
        numbers within one submission, never predictably across submissions."""
        return np.random.default_rng([self.seed, zlib.crc32(name.encode())])

    def inputs(self, name: str, make: Callable[[np.random.Generator], Any]) -> Any:
        """``make(self.rng(name))``, computed once per submission and shared by the tests."""
        key = ("inputs", name)
        if key not in self.cache:
            self.cache[key] = make(self.rng(name))
        return self.cache[key]


TestFn = Callable[[Call, Context], Verdict]


@dataclass(frozen=True)
class HiddenTest:
    name: str
    max_score: float
    fn: TestFn
    visibility: Visibility = "visible"


class Suite:
    """The ordered hidden tests of one lab, collected with ``@suite.test(name, points)``."""

    def __init__(self) -> None:
        self.tests: list[HiddenTest] = []

    def test(self, name: str, max_score: float, visibility: Visibility = "visible"):
        def register(fn: TestFn) -> TestFn:
            self.tests.append(HiddenTest(name, float(max_score), fn, visibility))
            return fn
        return register

    @property
    def max_score(self) -> float:
        return sum(t.max_score for t in self.tests)


# ---- reading what the child returned -------------------------------------------------------
# Only the decoded value counts, and it may be anything JSON can carry. These helpers turn it
# into the type the test expects, or raise Wrong with a sentence the student can act on.

def describe(value: Any) -> str:
    """A short, safe description of a returned value (never a wall of numbers)."""
    if isinstance(value, np.ndarray):
        return f"an array of shape {tuple(value.shape)}"
    if isinstance(value, (list, tuple)):
        kind = "a tuple" if isinstance(value, tuple) else "a list"
        return f"{kind} of length {len(value)}"
    if isinstance(value, bool):
        return f"the boolean {value}"
    if isinstance(value, (int, float)):
        return f"the number {fmt(value)}"
    if value is None:
        return "None"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, dict):
        return "a dict"
    return f"a value of type {type(value).__name__}"


def fmt(x: Any, digits: int = 4) -> str:
    """A number as a student would write it: 0.3, -0.5981, inf, nan."""
    try:
        x = float(x)
    except (TypeError, ValueError):
        return str(x)
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    text = f"{x:.{digits}g}" if abs(x) >= 1e-4 or x == 0 else f"{x:.2e}"
    return text


def as_float(value: Any, what: str) -> float:
    """A scalar result: a Python number, or an array/list holding exactly one number."""
    if isinstance(value, bool):
        raise Wrong(f"{what} returned a boolean; it should return a number.")
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, (list, tuple, np.ndarray)):
        arr = _numeric_array(value, what)
        if arr.size == 1:
            return float(arr.reshape(()))
        raise Wrong(f"{what} returned {describe(value)}; it should return a single number "
                    f"(a float), not one value per input.")
    raise Wrong(f"{what} returned {describe(value)}; it should return a number (a float).")


def as_array(value: Any, what: str) -> np.ndarray:
    """A float array from whatever numeric structure came back."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return np.asarray(float(value))
    if isinstance(value, (list, tuple, np.ndarray)):
        return _numeric_array(value, what)
    raise Wrong(f"{what} returned {describe(value)}; it should return a numpy array.")


def _numeric_array(value: Any, what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise Wrong(f"{what} returned {describe(value)} that is not a rectangular array of "
                    f"numbers.") from None
    return arr


def close(a: float, b: float, tol: float = 1e-6) -> bool:
    return bool(np.isfinite(a)) and abs(a - b) <= tol * max(1.0, abs(b))


def allclose(a: np.ndarray, b: np.ndarray, tol: float = 1e-6) -> bool:
    return a.shape == b.shape and bool(np.all(np.isfinite(a))) and \
        bool(np.allclose(a, b, rtol=tol, atol=tol))
