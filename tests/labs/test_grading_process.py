"""The grading process (``server.labs.host``): the app's sandboxed grader and the labs'
trusted hidden tests run in a child process of the app, not in the web process; a grading
process that dies is replaced, its in-flight submissions retried once on the new one, and a
second loss is a clean 503 with nothing stored."""
from __future__ import annotations

import os
import signal
import threading
import time

import pytest

from server.grader import SandboxUnavailable
from tests.labs.conftest import slow_reference, source

REF = source("mean-vs-mode", "reference.py")
SLOW = slow_reference()


def parent_of(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        return int(f.read().rsplit(")", 1)[1].split()[1])


def gone(pid: int, within: float = 10.0) -> bool:
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] == "Z":
                    return True
        except FileNotFoundError:
            return True
        time.sleep(0.05)
    return False


def replaced(host, old: int, within: float = 60.0) -> int:
    """The pid of the grading process that replaced ``old``, once it is ready."""
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        if host.pid not in (None, old) and host.available:
            return host.pid
        time.sleep(0.05)
    pytest.fail(f"no grading process replaced {old}: {host.status()}")


@pytest.fixture(scope="module")
def host():
    from server.labs.host import GradingHost
    h = GradingHost()
    h.start()
    if not h.available:
        reason = h.status()["reason"]
        h.stop()
        pytest.skip(f"sandbox unavailable here: {reason}")
    yield h
    h.stop()


@pytest.fixture
def app_client(app_factory):
    from fastapi.testclient import TestClient
    app = app_factory(start_grader=True)
    with TestClient(app) as c:
        if not app.state.grader.available:
            pytest.skip(app.state.grader.status()["reason"])
        token = c.post("/api/students", json={"name": "G"}).json()["token"]
        c.headers["Authorization"] = f"Bearer {token}"
        yield c


def test_the_hidden_tests_run_in_the_grading_process_not_in_the_web_process(app_client,
                                                                             monkeypatch):
    from server.labs import driver
    from server.labs.host import GradingHost
    host = app_client.app.state.grader
    assert isinstance(host, GradingHost)
    assert host.pid != os.getpid() and parent_of(host.pid) == os.getpid()
    assert parent_of(host.zygote_info["pid"]) == host.pid     # it owns the zygote
    ran_here: list[str] = []
    real_run_one = driver._run_one
    monkeypatch.setattr(driver, "_run_one",
                        lambda test, *a: ran_here.append(test.name) or real_run_one(test, *a))
    for lab_id in ("gail-reward", "dagger-aggregate", "mean-vs-mode"):
        r = app_client.post(f"/api/labs/{lab_id}/submissions",
                            json={"code": source(lab_id, "reference.py")})
        assert r.status_code == 201, r.text
        assert r.json()["status"] == "graded" and r.json()["score"] == r.json()["max_score"]
    assert ran_here == []            # full marks, and not one hidden test ran in this process
    health = app_client.get("/healthz").json()["grader"]   # the grading process's own status
    assert health["available"] and health["layers"]["seccomp"] and health["process"]["pid"] == host.pid


def test_a_regrade_runs_on_the_grading_process_too(app_client, monkeypatch):
    from server.labs import driver
    instructor = {"Authorization": "Bearer instructor-secret-for-tests"}
    first = app_client.post("/api/labs/mean-vs-mode/submissions", json={"code": REF}).json()
    ran_here: list[str] = []
    real_run_one = driver._run_one
    monkeypatch.setattr(driver, "_run_one",
                        lambda test, *a: ran_here.append(test.name) or real_run_one(test, *a))
    job = app_client.post("/api/instructor/labs/mean-vs-mode/regrade", headers=instructor)
    assert job.status_code == 202, job.text
    deadline = time.monotonic() + 60
    while (done := app_client.get(f"/api/instructor/regrades/{job.json()['id']}",
                                  headers=instructor).json())["state"] == "running":
        assert time.monotonic() < deadline, done
        time.sleep(0.05)
    assert done["state"] == "done" and done["total"] == 1 and done["unchanged"] == 1, done
    assert ran_here == []
    again = app_client.get(f"/api/submissions/{first['id']}").json()
    assert again["score"] == first["max_score"]


def test_a_grading_process_killed_mid_run_is_replaced_and_the_grade_retried_once(host):
    from server.labs.registry import registry
    lab = registry().get("mean-vs-mode")
    old, zygote, restarts = host.pid, host.zygote_info["pid"], host.status()["process"]["restarts"]
    killer = threading.Timer(0.5, os.kill, (old, signal.SIGKILL))
    killer.start()
    result = host.grade(lab, SLOW, student_id="s1", submission_id="sub-1", seed=7)
    killer.join()
    assert result.status == "graded" and result.score == result.max_score, result
    assert host.pid != old and host.status()["process"]["restarts"] == restarts + 1
    assert gone(old) and gone(zygote)         # the old process took its zygote with it
    assert host.grade(lab, REF, student_id="s1", submission_id="sub-2").score == result.max_score


def test_a_grading_process_lost_twice_fails_the_grade_cleanly(host):
    from server.labs.registry import registry
    lab = registry().get("mean-vs-mode")
    first = host.pid

    def kill_twice() -> None:
        os.kill(first, signal.SIGKILL)
        second = replaced(host, first)
        time.sleep(0.5)                      # the retried grade is running there
        os.kill(second, signal.SIGKILL)

    killer = threading.Timer(0.5, kill_twice)
    killer.start()
    with pytest.raises(SandboxUnavailable, match="grading process ended"):
        host.grade(lab, SLOW, student_id="s1", submission_id="sub-1")
    killer.join()
    replaced(host, first)


def test_a_submission_whose_grading_process_dies_twice_is_a_503_and_nothing_is_stored(
        app_client):
    host = app_client.app.state.grader
    first = host.pid

    def kill_twice() -> None:
        os.kill(first, signal.SIGKILL)
        second = replaced(host, first)
        time.sleep(0.5)
        os.kill(second, signal.SIGKILL)

    killer = threading.Timer(0.5, kill_twice)
    killer.start()
    r = app_client.post("/api/labs/mean-vs-mode/submissions", json={"code": SLOW})
    killer.join()
    assert r.status_code == 503, r.text
    assert "not stored" in r.json()["detail"] and "grading process" in r.json()["detail"]
    assert app_client.get("/api/labs/mean-vs-mode/submissions").json() == []
    replaced(host, first)
    r = app_client.post("/api/labs/mean-vs-mode/submissions", json={"code": REF})
    assert r.status_code == 201 and r.json()["score"] == r.json()["max_score"]


def test_the_grading_process_ends_when_the_app_closes_its_pipe():
    from server.labs.host import spawn
    from server.grader import Limits
    proc = spawn(Limits(), dev_mode=True, workers=1)
    zygote = proc.zygote.get("pid")
    proc.close()                             # what the app's exit, however it ends, does
    assert proc.popen.wait(20) == 0
    assert zygote is None or gone(zygote)
