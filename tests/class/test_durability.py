"""Durability (SPEC §8, §10): a burst of lab submissions while a real ``lecture serve`` is
killed with SIGKILL. After a restart every submission that got a 201 is there with its
result, and SQLite's integrity check passes."""
from __future__ import annotations

import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from tests.labs.conftest import source

ROOT = Path(__file__).resolve().parents[2]
REF = source("mean-vs-mode", "reference.py")
STUDENTS = 8


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve(data: Path, port: int, log: Path) -> subprocess.Popen:
    env = {**os.environ, "LECTURE_INSTRUCTOR_TOKEN": "durability-instructor",
           "PYTHONUNBUFFERED": "1"}
    # --dev-grader: grade on hosts without every sandbox layer too (this test is about storage)
    cmd = [sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--data-dir", str(data),
           "--no-train", "--no-viser", "--dev-grader"]
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log.open("ab"), stderr=subprocess.STDOUT,
                            start_new_session=True)      # its own group: the grader's children die too


def wait_up(base: str, proc: subprocess.Popen, log: Path, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"the server exited: {log.read_text()[-2000:]}")
        try:
            if httpx.get(f"{base}/healthz", timeout=2).json()["grader"].get("available"):
                return
        except (httpx.HTTPError, ValueError, KeyError):
            pass
        time.sleep(0.2)
    pytest.fail(f"the server did not come up: {log.read_text()[-2000:]}")


def kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait(10)


@pytest.mark.timeout(300)
def test_acknowledged_submissions_survive_sigkill(tmp_path):
    data, log = tmp_path / "data", tmp_path / "server.log"
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    proc = serve(data, port, log)
    acked: dict[str, tuple[str, float]] = {}          # submission id -> (token, score)
    errors: list[str] = []
    try:
        wait_up(base, proc, log)
        tokens = [httpx.post(f"{base}/api/students", json={"name": f"D{i}"}).json()["token"]
                  for i in range(STUDENTS)]
        killed = threading.Event()
        lock = threading.Lock()

        def burst(token: str) -> None:
            with httpx.Client(base_url=base, timeout=30,
                              headers={"Authorization": f"Bearer {token}"}) as c:
                while not killed.is_set():
                    try:
                        r = c.post("/api/labs/mean-vs-mode/submissions", json={"code": REF})
                    except httpx.HTTPError:
                        continue                          # cut off by the kill: not acknowledged
                    if r.status_code == 201:
                        with lock:
                            acked[r.json()["id"]] = (token, r.json()["score"])
                    elif r.status_code != 429:
                        errors.append(f"{r.status_code}: {r.text[:200]}")

        threads = [threading.Thread(target=burst, args=(t,)) for t in tokens]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 20
        while len(acked) < 40 and time.monotonic() < deadline:
            time.sleep(0.01)
        kill_group(proc)                              # mid-burst: requests are in flight
        killed.set()
        for t in threads:
            t.join(30)
    finally:
        kill_group(proc)
    assert not errors, errors[:3]
    assert len(acked) >= 20, f"only {len(acked)} submissions were acknowledged before the kill"

    with sqlite3.connect(data / "lecture.db") as db:
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    proc = serve(data, port, log)
    try:
        wait_up(base, proc, log)
        missing, wrong = [], []
        with httpx.Client(base_url=base, timeout=30) as c:
            for sub_id, (token, score) in acked.items():
                r = c.get(f"/api/submissions/{sub_id}", headers={"Authorization": f"Bearer {token}"})
                if r.status_code != 200:
                    missing.append(sub_id)
                elif r.json()["score"] != score or r.json()["code"] != REF or not r.json()["tests"]:
                    wrong.append(sub_id)
        assert missing == [] and wrong == [], (len(missing), len(wrong), len(acked))
    finally:
        kill_group(proc)
    with sqlite3.connect(data / "lecture.db") as db:
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
