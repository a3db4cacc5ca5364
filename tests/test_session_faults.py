"""Session faults (SPEC §5, issue: faults): a client that stops reading its socket, and a
client that vanishes in the middle of an evaluation. Against a real server (uvicorn on
loopback, in this process) with real TCP sockets."""
from __future__ import annotations

import base64
import json
import os
import socket
import struct
import threading
import time

import pytest
from websockets.sync.client import connect

from helpers import CounterSim
from server import sessions
from tests.livesrv import live_app


class ChattySim(CounterSim):
    """A counter that never ends and sends 8 KB frames: a fast producer of bytes."""
    id = "chatty"
    State = None

    def state(self):
        return {"t": self.t, "pad": "x" * 8000}

    @property
    def done(self):
        return False


class EndlessEvaluateSim(CounterSim):
    """A counter whose evaluate runs until told otherwise, reporting progress every 10 ms."""
    id = "endless"
    inside = 0
    started = threading.Event()
    finished = threading.Event()

    def evaluate(self, *, progress=None, **_):
        cls = type(self)
        cls.inside += 1
        cls.started.set()
        try:
            for i in range(3000):      # 30 s if nobody stops it
                time.sleep(0.01)
                progress("evaluate", i, 3000)
            return {"episodes": 3000}
        finally:
            cls.inside -= 1
            cls.finished.set()


@pytest.fixture
def server(tmp_path, monkeypatch):
    monkeypatch.setattr(sessions, "SEND_TIMEOUT_S", 1.0)
    with live_app(tmp_path / "data") as (app, host, errors):
        app.state.runtime.sims.update(chatty=ChattySim, endless=EndlessEvaluateSim)
        yield app, host, errors


def _raw_websocket(host: str, path: str) -> socket.socket:
    """A WebSocket opened by hand on a socket with a tiny receive buffer, so that a client
    that never reads fills its side quickly."""
    h, port = host.split(":")
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect((h, int(port)))
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f"GET {path} HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\n"
               f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
               "Sec-WebSocket-Version: 13\r\n\r\n").encode())
    head = b""
    while b"\r\n\r\n" not in head:
        head += s.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head
    return s


def _send_text(s: socket.socket, text: str) -> None:
    data, mask = text.encode(), os.urandom(4)
    assert len(data) < 126
    s.sendall(bytes([0x81, 0x80 | len(data)]) + mask +
              bytes(b ^ mask[i % 4] for i, b in enumerate(data)))


def _recv_text(s: socket.socket) -> str:
    def exactly(n: int) -> bytes:
        out = b""
        while len(out) < n:
            chunk = s.recv(n - len(out))
            assert chunk, "closed"
            out += chunk
        return out
    b0, b1 = exactly(2)
    n = b1 & 0x7F
    if n == 126:
        n = struct.unpack(">H", exactly(2))[0]
    elif n == 127:
        n = struct.unpack(">Q", exactly(8))[0]
    return exactly(n).decode()


@pytest.mark.parametrize("fps", [0, 240], ids=["as-fast-as-possible", "paced"])
def test_a_client_that_stops_reading_is_dropped_after_a_bound(server, fps):
    app, host, errors = server
    s = _raw_websocket(host, "/ws/sims/chatty")
    try:
        s.settimeout(60)
        assert json.loads(_recv_text(s))["type"] == "ready"
        # fps 0: frames as fast as possible from a run task; 240: from the loop's pacer
        _send_text(s, json.dumps({"type": "run", "fps": fps}))
        deadline = time.monotonic() + 30
        seen_running = False
        while time.monotonic() < deadline:
            entries = list(app.state.live_sessions.values())
            seen_running |= any(e["running"] for e in entries)
            if seen_running and not entries:
                break
            time.sleep(0.1)
        assert seen_running, "the session never ran"
        assert app.state.live_sessions == {}, "a client that reads nothing was kept"
    finally:
        s.close()
    # the rest of the server is unharmed: another socket works
    with connect(f"ws://{host}/ws/sims/chatty", open_timeout=30) as ws:
        assert json.loads(ws.recv(timeout=30))["type"] == "ready"
    assert errors.texts() == []


def test_a_client_that_vanishes_mid_evaluate_cancels_the_work(server):
    app, host, errors = server
    EndlessEvaluateSim.started.clear()
    EndlessEvaluateSim.finished.clear()
    threads_before = threading.active_count()
    ws = connect(f"ws://{host}/ws/sims/endless", open_timeout=30)
    assert json.loads(ws.recv(timeout=30))["type"] == "ready"
    ws.send(json.dumps({"type": "command", "name": "evaluate", "args": {}}))
    assert EndlessEvaluateSim.started.wait(10)
    assert json.loads(ws.recv(timeout=10))["type"] == "progress"
    ws.socket.shutdown(socket.SHUT_RDWR)                        # gone, without a goodbye
    ws.socket.close()
    assert EndlessEvaluateSim.finished.wait(5), "the evaluation ran on for nobody"
    assert EndlessEvaluateSim.inside == 0
    deadline = time.monotonic() + 5
    while app.state.live_sessions and time.monotonic() < deadline:
        time.sleep(0.05)
    assert app.state.live_sessions == {}
    # no thread left behind: the command pool keeps at most its own two workers
    assert threading.active_count() <= threads_before + 2
    assert errors.texts() == []


def test_a_queued_evaluate_of_a_closed_session_never_starts(server):
    app, host, errors = server
    EndlessEvaluateSim.inside = 0
    socks = []
    for _ in range(3):            # the pool has two workers: the third evaluate queues
        ws = connect(f"ws://{host}/ws/sims/endless", open_timeout=30)
        assert json.loads(ws.recv(timeout=30))["type"] == "ready"
        ws.send(json.dumps({"type": "command", "name": "evaluate", "args": {}}))
        socks.append(ws)
    deadline = time.monotonic() + 10
    while EndlessEvaluateSim.inside < 2 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert EndlessEvaluateSim.inside == 2
    for ws in socks:
        ws.close()
    deadline = time.monotonic() + 5
    while EndlessEvaluateSim.inside and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.2)               # the queued one would start now, if it were going to
    assert EndlessEvaluateSim.inside == 0
    assert errors.texts() == []
