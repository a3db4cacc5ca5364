"""Fixtures for the 3-D scene tests: the real app (with Viser) served by uvicorn on a free
loopback port, students, and sim sockets spoken to with the ``websockets`` client."""
from __future__ import annotations

import asyncio
import json
import os
import socket
import threading
import time
from pathlib import Path

import httpx
import pytest

from tests.conftest import MODELS_DIR


def port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def _stat(pid: int) -> list[str] | None:
    """The fields of ``/proc/<pid>/stat`` after the command name, or None if there is none."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError):
        return None


def process_gone(pid: int, timeout: float = 10.0) -> bool:
    """True once ``pid`` is no longer running (gone, or a zombie nobody reaped yet)."""
    deadline = time.monotonic() + timeout
    while True:
        fields = _stat(pid)
        if fields is None or fields[0] in ("Z", "X"):
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)


def scene_processes(parent: int | None = None) -> set[int]:
    """The running 3-D scene processes whose parent is ``parent`` (this process by default)."""
    parent = os.getpid() if parent is None else parent
    found = set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        fields = _stat(int(entry.name))
        if fields is None or fields[0] in ("Z", "X") or int(fields[1]) != parent:
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"server.viser3d.child" in cmd:
            found.add(int(entry.name))
    return found


def subprotocol() -> str:
    import viser
    return f"viser-v{viser.__version__}"


class LiveApp:
    """The app on a loopback port: ``base`` (http), ``ws`` (ws) and the app object."""

    def __init__(self, app, port: int):
        self.app, self.port = app, port
        self.base = f"http://127.0.0.1:{port}"
        self.ws = f"ws://127.0.0.1:{port}"
        self.origin = self.base

    def student(self, name: str) -> str:
        r = httpx.post(f"{self.base}/api/students", json={"name": name})
        assert r.status_code == 201, r.text
        return r.json()["token"]

    @property
    def hub(self):
        return self.app.state.viser


def serve(app):
    """Run ``app`` under uvicorn in a thread; returns (LiveApp, stop)."""
    import uvicorn

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", ws_max_size=1024 * 1024,
                                           lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True,
                              name="viser-test-server")
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("the test server did not start")
        time.sleep(0.05)

    def stop() -> None:
        server.should_exit = True
        thread.join(timeout=15)
        sock.close()
    return LiveApp(app, port), stop


def make_app(tmp_path, **overrides):
    from server.app import create_app
    from server.settings import Settings

    opts = {"data_dir": tmp_path, "models_dir": MODELS_DIR, "train_on_startup": False,
            "start_grader": False, "instructor_token": "instructor-secret-for-viser-tests"}
    opts.update(overrides)
    return create_app(Settings(**opts))


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    live, stop = serve(make_app(tmp_path_factory.mktemp("viser-data")))
    yield live
    stop()


class SimClient:
    """One sim socket (protocol v1) on the live app."""

    def __init__(self, ws):
        self.ws = ws
        self.frames: list[dict] = []

    @classmethod
    async def open(cls, live: LiveApp, sim_id: str, token: str | None = None) -> SimClient:
        import websockets
        query = f"?token={token}" if token else ""
        ws = await websockets.connect(f"{live.ws}/ws/sims/{sim_id}{query}", max_size=None)
        client = cls(ws)
        client.ready = await client.expect("ready", timeout=120)
        return client

    async def send(self, **msg) -> None:
        await self.ws.send(json.dumps(msg))

    async def expect(self, kind: str, timeout: float = 20.0, name: str | None = None) -> dict:
        end = time.monotonic() + timeout
        while True:
            msg = json.loads(await asyncio.wait_for(self.ws.recv(), end - time.monotonic()))
            if msg["type"] == "frame":
                self.frames.append(msg)
            if msg["type"] == kind and (name is None or msg.get("name") == name):
                return msg
            if msg["type"] == "error" and kind in ("result", "ready"):
                return msg

    async def view3d(self) -> dict:
        await self.send(type="command", name="view3d")
        return await self.expect("result", name="view3d")

    async def steps(self, n: int) -> dict:
        """Take ``n`` single steps; returns the last frame."""
        for _ in range(n):
            await self.send(type="step")
            frame = await self.expect("frame")
        return frame

    async def close(self) -> None:
        await self.ws.close()


async def open_viewer(live: LiveApp, url: str, origin: str | None = "same", protocols=None):
    """Connect to a 3-D page's websocket the way Viser's page does (through the proxy)."""
    import websockets
    return await websockets.connect(
        f"{live.ws}{url.rstrip('/')}", subprotocols=protocols or [subprotocol()],
        origin=live.origin if origin == "same" else origin, max_size=None, open_timeout=10)
