"""Fault: SIGTERM while grades are in flight (SPEC §10). A real ``lecture serve`` is sent
SIGTERM to every process it started — what systemd (a control-group kill) or a container
runtime does: the server, the grader's zygote and the sandboxed children — while several
submissions are being graded: every one of them is answered 201 with a real result and is
stored, new connections are refused, and the server exits cleanly."""
from __future__ import annotations

import os
import signal
import sqlite3
import threading
import time

import httpx
import pytest

from tests.labs.conftest import source
from tests.labs.live_server import LiveServer

REF = source("mean-vs-mode", "reference.py")
# slow to load (the sleep runs when the child loads the code), then right
SLOW = "import time\ntime.sleep(3)\n" + REF
WARM = 2                                  # the grader's confined children kept waiting
IN_FLIGHT = 4


@pytest.mark.timeout(240)
def test_sigterm_drains_in_flight_grades_before_exit(tmp_path):
    server = LiveServer(tmp_path).wait_up()
    try:
        students = [server.student(f"T{i}") for i in range(IN_FLIGHT)]
        answers: list[httpx.Response | BaseException] = []
        lock = threading.Lock()

        def submit(headers: dict) -> None:
            try:
                r = httpx.post(f"{server.base}/api/labs/mean-vs-mode/submissions",
                               json={"code": SLOW}, headers=headers, timeout=60)
            except BaseException as e:  # noqa: BLE001 - reported below
                r = e
            with lock:
                answers.append(r)

        threads = [threading.Thread(target=submit, args=(h,)) for h in students]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 2.5     # until every submission sleeps in its sandbox
        while len(family := descendants(server.proc.pid)) < 2 + IN_FLIGHT + WARM:
            if time.monotonic() > deadline:
                break
            time.sleep(0.05)
        assert len(family) >= 2 + IN_FLIGHT    # server, zygote, one child per grade at least
        for pid in family:
            os.kill(pid, signal.SIGTERM)
        time.sleep(0.3)
        with pytest.raises(httpx.TransportError):  # no new work is taken on meanwhile
            httpx.get(f"{server.base}/healthz", timeout=2)
        for t in threads:
            t.join(60)
        # uvicorn re-raises the signal once drained: killed by SIGTERM, after a clean shutdown
        assert server.proc.wait(60) in (0, -signal.SIGTERM)
    finally:
        server.stop()
    assert len(answers) == IN_FLIGHT
    for r in answers:
        assert isinstance(r, httpx.Response), f"{r!r}\n{server.text()[-3000:]}"
        assert r.status_code == 201, r.text
        body = r.json()
        assert body["status"] == "graded" and body["score"] == body["max_score"], body
    db = sqlite3.connect(server.data / "lecture.db")
    stored = {row[0]: row[1] for row in db.execute("SELECT id, score FROM submissions")}
    assert stored == {r.json()["id"]: r.json()["score"] for r in answers}
    log = server.text()
    assert "Traceback" not in log and "Application shutdown complete" in log


def descendants(root: int) -> list[int]:
    """``root`` and every process below it (from /proc)."""
    parents: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            parents.setdefault(ppid, []).append(int(entry))
    found, todo = [], [root]
    while todo:
        pid = todo.pop()
        found.append(pid)
        todo.extend(parents.get(pid, []))
    return found
