"""Small helpers shared by the grader tests."""

from __future__ import annotations

import textwrap
import threading
import time

import numpy as np
import pytest

from server.grader import StudentCodeError

HONEST = (
    "import numpy as np\n"
    "def aggregate(D_obs, D_act, new_obs, new_act):\n"
    "    return np.concatenate([D_obs, new_obs]), np.concatenate([D_act, new_act])\n"
)


def run(grader, code: str, fn: str = "f", *args):
    with grader.session(code) as child:
        return child.call(fn, *args)


def error_of(grader, code: str, fn: str = "f", *args) -> StudentCodeError:
    with pytest.raises(StudentCodeError) as info:
        run(grader, code, fn, *args)
    return info.value


def honest_ok(grader, seed: int = 0) -> bool:
    rng = np.random.default_rng(seed)
    a, b = rng.normal(size=(5, 3)), rng.normal(size=(5, 1))
    c, d = rng.normal(size=(2, 3)), rng.normal(size=(2, 1))
    obs, act = run(grader, HONEST, "aggregate", a, b, c, d)
    return obs.shape == (7, 3) and act.shape == (7, 1) and np.array_equal(obs[5:], c) and np.array_equal(act[:5], b)


class HonestNeighbour:
    """Grades honest submissions in a background thread while a test attacks the sandbox."""

    def __init__(self, grader):
        self.grader = grader
        self.done = 0
        self.failures: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def _loop(self):
        i = 0
        while not self._stop.is_set():
            try:
                if not honest_ok(self.grader, i):
                    self.failures.append(f"wrong answer #{i}")
            except Exception as e:  # noqa: BLE001 - any failure of an honest run is a finding
                self.failures.append(f"#{i}: {type(e).__name__}: {e}")
            self.done += 1
            i += 1
            time.sleep(0.01)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        deadline = time.monotonic() + 5
        while self.done == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        self._stop.set()
        self._thread.join(10)
        assert self.done > 0, "the honest neighbour never finished a submission"
        assert not self.failures, self.failures


def code(src: str) -> str:
    return textwrap.dedent(src).lstrip()


def refused(grader, src: str, fn: str = "f", *args) -> StudentCodeError:
    """The attack must end as a student error (usually PermissionError inside the child)."""
    return error_of(grader, code(src), fn, *args)


def rss_kib() -> int:
    with open("/proc/self/status") as f:
        return int(next(line for line in f if line.startswith("VmRSS")).split()[1])
