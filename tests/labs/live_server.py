"""A real ``lecture serve`` subprocess for the tests that need the whole server (signals,
proxy headers): started on a free port in its own process group, stopped by the test."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[2]
INSTRUCTOR = "live-instructor"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveServer:
    def __init__(self, tmp: Path, *args: str, env: dict | None = None):
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.log = tmp / f"server-{self.port}.log"
        self.data = tmp / f"data-{self.port}"
        env = {**os.environ, "LECTURE_INSTRUCTOR_TOKEN": INSTRUCTOR, "PYTHONUNBUFFERED": "1",
               **(env or {})}
        # --dev-grader: grade on hosts without every sandbox layer too (these tests are about
        # the server around the grader)
        cmd = [sys.executable, "-m", "server.cli", "serve", "--port", str(self.port),
               "--data-dir", str(self.data), "--no-train", "--no-viser",
               "--dev-grader", *args]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=self.log.open("ab"),
                                     stderr=subprocess.STDOUT, start_new_session=True)

    def wait_up(self, timeout: float = 120) -> "LiveServer":
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                pytest.fail(f"the server exited: {self.text()[-2000:]}")
            try:
                if httpx.get(f"{self.base}/healthz", timeout=2).json()["grader"].get("available"):
                    return self
            except (httpx.HTTPError, ValueError, KeyError):
                pass
            time.sleep(0.2)
        pytest.fail(f"the server did not come up: {self.text()[-2000:]}")

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def student(self, name: str = "S", **headers: str) -> dict:
        r = httpx.post(f"{self.base}/api/students", json={"name": name}, headers=headers)
        assert r.status_code == 201, r.text
        return {"Authorization": f"Bearer {r.json()['token']}"}

    def stop(self) -> None:
        """SIGKILL the whole group (the grader's zygote and children too)."""
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait(10)
