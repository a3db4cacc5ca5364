"""Fixtures for the labs' tests: the registry, the in-process fake runner, a real grader."""
from __future__ import annotations

import threading
from contextlib import contextmanager
from pathlib import Path

import pytest

from tests.labs.fake_runner import FakeRunner

LABS = Path(__file__).resolve().parents[2] / "labs"


def source(lab_id: str, name: str) -> str:
    return (LABS / lab_id / name).read_text()


def slow_reference() -> str:
    """``mean-vs-mode``'s reference, right, but every call first sleeps 0.25 s: a grade that
    is certainly mid-run when a fault comes."""
    return source("mean-vs-mode", "reference.py") + """
import time as _time

def _slowly(fn):
    def wrapped(*args):
        _time.sleep(0.25)
        return fn(*args)
    return wrapped

mean_action, miss_distance = _slowly(mean_action), _slowly(miss_distance)
"""


@pytest.fixture(scope="session")
def labs():
    from server.labs.registry import Registry
    reg = Registry()
    reg.load_all()
    return reg


@pytest.fixture
def fake():
    return FakeRunner()


class FakeGrader(FakeRunner):
    """Looks like server.grader.Grader to the router: status() and session(code).

    ``gate`` (a threading.Event), when set on the instance, holds every session open until
    it is set — to keep one submission in flight."""

    def __init__(self, available: bool = True):
        super().__init__()
        self.is_available = available
        self.gate: threading.Event | None = None
        self.entered = threading.Event()

    def stop(self) -> None:
        pass

    def status(self) -> dict:
        return {"available": self.is_available, "layers": {}, "dev_mode": False,
                "reason": None if self.is_available else "sandbox layers missing: seccomp"}

    @contextmanager
    def session(self, code: str):
        self.entered.set()
        if self.gate is not None:
            self.gate.wait(10)
        with super().session(code) as child:
            yield child


@pytest.fixture(scope="session")
def real_grader():
    """The real sandboxed grader (skips where this host cannot provide the sandbox)."""
    from server.grader import Grader, Limits
    grader = Grader(limits=Limits(), dev_mode=False)
    grader.start()
    if not grader.status()["available"]:
        reason = grader.status()["reason"]
        grader.stop()
        pytest.skip(f"sandbox unavailable here: {reason}")
    yield grader
    grader.stop()
