"""Faults of the sandboxed grader under a lab submission (SPEC §7, §10): a child killed from
outside mid-run (the OOM killer, an operator), and the zygote itself killed mid-run. The
first gets a clear result that says the process ended; the second is retried once on the
restarted zygote (the student gets their real grade), and when the sandbox stays down the
submission fails cleanly (the router's 503, nothing stored) — never lost or half-graded."""
from __future__ import annotations

import os
import signal
import threading
import time

import pytest

from server.grader import Grader, SandboxUnavailable
from tests.labs.conftest import slow_reference, source

REF = source("mean-vs-mode", "reference.py")
SLOW = slow_reference()


@pytest.fixture
def lab():
    from server.labs.registry import Registry
    reg = Registry()
    reg.load_all()
    return reg.get("mean-vs-mode")


@pytest.fixture
def grader():
    g = Grader()
    g.start()
    assert g.available, g.status()
    yield g
    g.stop()


def children_of(pid: int) -> list[int]:
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        found.append(int(entry))
            except (OSError, ValueError, IndexError):
                pass
    return found


def later(seconds: float, fn) -> threading.Thread:
    t = threading.Timer(seconds, fn)
    t.start()
    return t


def test_a_child_killed_mid_run_gets_a_clear_result_and_the_next_grade_is_whole(grader, lab):
    from server.labs.service import LabService
    assert "def mean_action" in REF
    service = LabService()
    zygote = grader.zygote_info["pid"]
    # every child of the zygote (the running one and the warm ones) is killed mid-run
    killed: list[int] = []

    def kill_all():
        killed.extend(children_of(zygote))
        for pid in killed:
            os.kill(pid, signal.SIGKILL)

    killer = later(0.5, kill_all)
    result = service.grade(lab, SLOW, grader, "s1", "sub-1")
    killer.join()
    deadline = time.monotonic() + 5              # the killed warm children finish exiting
    while any(os.path.exists(f"/proc/{pid}") for pid in killed) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert result.status == "graded" and result.score < result.max_score
    hit = [t for t in result.tests if "killed by SIGKILL" in t.output or "ended" in t.output]
    assert hit, [t.output for t in result.tests]
    again = service.grade(lab, REF, grader, "s1", "sub-2")
    assert again.score == again.max_score and grader.zygote_info["pid"] == zygote


def test_the_zygote_killed_mid_run_is_restarted_and_the_submission_retried_once(grader, lab):
    from server.labs.service import LabService
    service = LabService()
    old = grader.zygote_info["pid"]
    killer = later(0.5, lambda: os.kill(old, signal.SIGKILL))
    started = time.monotonic()
    result = service.grade(lab, SLOW, grader, "s1", "sub-1")
    killer.join()
    assert result.status == "graded" and result.score == result.max_score, [t.output for t in result.tests]
    assert grader.available and grader.zygote_info["pid"] != old
    assert time.monotonic() - started < 20


def test_a_zygote_that_stays_down_fails_the_submission_cleanly(grader, lab, monkeypatch):
    from server.labs import service as service_module
    from server.labs.service import LabService
    service = LabService()
    monkeypatch.setattr(service_module, "_sandbox_back", lambda runner, wait=3.0: False)
    killer = later(0.5, lambda: os.kill(grader.zygote_info["pid"], signal.SIGKILL))
    with pytest.raises(SandboxUnavailable):       # the router's 503: "not stored, try again"
        service.grade(lab, SLOW, grader, "s1", "sub-1")
    killer.join()


def test_a_zygote_killed_mid_run_is_answered_through_the_api_once_graded(app_factory, tmp_path):
    from fastapi.testclient import TestClient
    app = app_factory(start_grader=True)
    with TestClient(app) as c:
        grader = app.state.grader
        assert grader.available, grader.status()
        token = c.post("/api/students", json={"name": "Z"}).json()["token"]
        killer = later(0.5, lambda: os.kill(grader.zygote_info["pid"], signal.SIGKILL))
        r = c.post("/api/labs/mean-vs-mode/submissions", json={"code": SLOW},
                   headers={"Authorization": f"Bearer {token}"})
        killer.join()
        assert r.status_code == 201, r.text
        assert r.json()["score"] == r.json()["max_score"]
        listed = c.get("/api/labs/mean-vs-mode/submissions",
                       headers={"Authorization": f"Bearer {token}"}).json()
        assert [s["id"] for s in listed] == [r.json()["id"]]   # stored once, not twice
