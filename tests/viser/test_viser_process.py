"""The 3-D scene process (SPEC §9): Viser runs beside the app, not in it. It ends with the app
(stopped or killed), knows no secret of the app's, and when it dies the app says so and starts
another; after repeated deaths the 3-D view says it is unavailable, and why."""
from __future__ import annotations

import asyncio
import logging
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import httpx
import pytest
import websockets

from server.viser3d import ViserHub
from server.viser3d import hub as hub_module
from tests.viser.conftest import (
    SimClient,
    make_app,
    open_viewer,
    port_free,
    process_gone,
    scene_processes,
    serve,
)
from tests.viser.wire import SceneLog, camera_message, read_until

ROOT = Path(__file__).resolve().parents[2]


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 240))


def car_at(log: SceneLog, x: float, y: float, tol: float = 2e-3) -> bool:
    p = log.position("/car")
    return p is not None and abs(p[0] - x) < tol and abs(p[1] - y) < tol


async def watch(live, url: str):
    ws = await open_viewer(live, url)
    await ws.send(camera_message())
    return ws, SceneLog()


def listening(port: int) -> bool:
    import socket
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def wait_for(predicate, timeout: float = 60.0) -> bool:
    import time
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def test_a_killed_scene_process_is_reported_and_replaced(tmp_path, caplog):
    live, stop = serve(make_app(tmp_path))
    try:
        hub: ViserHub = live.hub
        first, first_port = hub.child_pid, hub.port

        async def scenario():
            a = await SimClient.open(live, "bench", live.student("Ada"))
            await a.send(type="reset", params={"method": "bc"}, seed=5)
            await a.expect("frame")
            url = (await a.view3d())["data"]["url"]
            ws, log = await watch(live, url)
            assert await read_until(ws, log, lambda l: "/car" in l.nodes)

            with caplog.at_level(logging.WARNING, logger="lecture.viser"):
                os.kill(first, signal.SIGKILL)
                # the page's socket to the dead process closes (Viser's page then reconnects)
                with pytest.raises(websockets.ConnectionClosed):
                    await read_until(ws, log, lambda l: False, timeout=20)
                assert await asyncio.to_thread(
                    wait_for, lambda: hub.child_pid not in (None, first))
            died = [r for r in caplog.records if "ended unexpectedly" in r.getMessage()]
            assert died and str(first) in died[0].getMessage(), caplog.text
            assert process_gone(first) and hub.child_pid in scene_processes()
            assert hub.running and len(hub.deaths) == 1
            assert not listening(first_port) or hub.port == first_port

            # the same address shows the same run from the new process, and keeps following it
            last = (await a.steps(25))["state"]["car"]
            again, log2 = await watch(live, url)
            assert await read_until(again, log2, lambda l: car_at(l, last["x"], last["y"]))
            more = (await a.steps(15))["state"]["car"]
            assert await read_until(again, log2, lambda l: car_at(l, more["x"], more["y"]))
            assert httpx.get(f"{live.base}/api/view3d").json()["available"] is True  # noqa: ASYNC210
            await again.close()
            await a.close()
        run(scenario())
    finally:
        stop()


def test_after_repeated_deaths_the_3d_view_says_it_is_unavailable(tmp_path, monkeypatch):
    monkeypatch.setattr(hub_module, "MAX_RESTARTS", 0)    # the first death is one too many
    live, stop = serve(make_app(tmp_path))
    try:
        hub: ViserHub = live.hub
        pid = hub.child_pid

        async def scenario():
            b = await SimClient.open(live, "bench", live.student("Grace"))
            url = (await b.view3d())["data"]["url"]
            os.kill(pid, signal.SIGKILL)
            assert await asyncio.to_thread(wait_for, lambda: hub.failure is not None)
            assert process_gone(pid) and pid not in scene_processes()
            status = httpx.get(f"{live.base}/api/view3d").json()  # noqa: ASYNC210
            assert status["available"] is False and "unavailable" in status["reason"]
            await b.send(type="command", name="view3d")
            err = await b.expect("error")
            assert err["code"] == "bad_params" and "unavailable" in err["message"]
            assert httpx.get(f"{live.base}{url}").status_code == 404  # noqa: ASYNC210
            await b.close()
        run(scenario())
    finally:
        stop()


def test_the_scene_process_is_told_no_secret_and_runs_apart(monkeypatch):
    monkeypatch.setenv("LECTURE_DATABASE_URL", "postgresql://lecture:hunter2@db/lecture")
    monkeypatch.setenv("LECTURE_INSTRUCTOR_TOKEN", "instructor-hunter2")
    hub = ViserHub()
    hub.start()
    try:
        pid = hub.child_pid
        room = hub.open_room("bench", {"length": 1.0})
        stats = hub.child_stats()
        assert stats["rooms"] == [room.rid] and room.key not in room.rid
        environ = Path(f"/proc/{pid}/environ").read_bytes()
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
        assert b"hunter2" not in environ and b"LECTURE_" not in environ
        assert room.key.encode() not in cmdline + environ
        assert os.getsid(pid) == pid            # its own session: a Ctrl-C reaches the app only
        assert os.getpriority(os.PRIO_PROCESS, pid) > os.getpriority(os.PRIO_PROCESS, 0)
    finally:
        hub.stop()
    assert process_gone(pid)


APP_THAT_DIES = textwrap.dedent("""
    import sys, time
    from server.viser3d import ViserHub
    hub = ViserHub()
    hub.start()
    print(hub.child_pid, hub.port, flush=True)
    time.sleep(120)
""")


def test_the_scene_process_ends_when_the_app_process_is_killed():
    app = subprocess.Popen([sys.executable, "-c", APP_THAT_DIES], cwd=ROOT,
                           stdout=subprocess.PIPE, text=True)
    try:
        pid, port = map(int, app.stdout.readline().split())
        assert scene_processes(app.pid) == {pid}
        app.kill()                  # no clean-up runs: the pipe's end is what the child sees
        app.wait()
        assert process_gone(pid, timeout=15)
        assert wait_for(lambda: port_free(port), timeout=5)
    finally:
        if app.poll() is None:
            app.kill()
            app.wait()
