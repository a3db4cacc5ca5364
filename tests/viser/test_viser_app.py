"""SPEC §9 end to end: a student's sim socket asks ``view3d``, the page and its websocket are
reached through the app's proxy, and the scene shows that student's own run — and nobody
else's. Viser is spoken to as its page speaks (tests/viser/wire.py)."""
from __future__ import annotations

import asyncio
import math
import threading
import time

import httpx
import pytest
import websockets

from server.viser3d import ViserHub
from tests.viser.conftest import (
    SimClient,
    make_app,
    open_viewer,
    port_free,
    process_gone,
    scene_processes,
    serve,
    subprotocol,
)
from tests.viser.wire import SceneLog, camera_message, encode, read_until

BENCH_NODES = {"/lane/surface", "/lane/left_edge", "/lane/right_edge", "/rock", "/expert/left",
               "/expert/right", "/car", "/car/body", "/car/heading", "/trail", "/plan/points"}
WIND_NODES = {"/robot", "/teacher", "/centre_line", "/wind/field", "/gauge/true",
              "/gauge/estimate", "/robot_track", "/teacher_track"}


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 240))


def car_at(log: SceneLog, x: float, y: float, tol: float = 2e-3) -> bool:
    p = log.position("/car")
    return p is not None and abs(p[0] - x) < tol and abs(p[1] - y) < tol


async def viewer_log(live, url) -> tuple:
    ws = await open_viewer(live, url)
    await ws.send(camera_message())   # Viser counts a client only after its first camera message
    return ws, SceneLog()


def test_a_students_bench_run_in_3d_through_the_proxy(live):
    async def scenario():
        a = await SimClient.open(live, "bench", live.student("Ada"))
        assert "view3d" in a.ready["commands"]
        await a.send(type="reset", params={"method": "diffusion", "noise": 0.08}, seed=11)
        start = (await a.expect("frame"))["state"]["car"]
        answer = await a.view3d()
        assert answer["type"] == "result", answer
        url = answer["data"]["url"]
        key = url.split("/")[2]
        assert url == f"/viser/{key}/" and len(key) >= 22   # ≥ 128 bits in URL-safe base64

        page = httpx.get(f"{live.base}{url}")  # noqa: ASYNC210 — a test's one-off request
        assert page.status_code == 200 and "<title>Viser</title>" in page.text
        assert page.headers["referrer-policy"] == "no-referrer"      # the key stays in the page
        assert "'wasm-unsafe-eval'" in page.headers["content-security-policy"]

        ws, log = await viewer_log(live, url)
        assert ws.subprotocol == subprotocol()
        assert await read_until(ws, log, lambda l: BENCH_NODES <= set(l.nodes))
        assert await read_until(ws, log, lambda l: car_at(l, start["x"], start["y"]))

        # the car's node follows the episode as it steps
        last = (await a.steps(40))["state"]["car"]
        assert last["x"] > start["x"] + 2.0
        assert await read_until(ws, log, lambda l: car_at(l, last["x"], last["y"])), \
            (log.position("/car"), last)
        heading = [m for m in log.messages if m.get("type") == "SetOrientationMessage"
                   and m["name"] == "/car"][-1]["wxyz"]
        assert math.isclose(2 * math.atan2(heading[3], heading[0]), last["heading"], abs_tol=1e-3)

        # a second student's scene is separate: their own car, untouched by the first run
        b = await SimClient.open(live, "bench", live.student("Grace"))
        await b.send(type="reset", params={"method": "bc"}, seed=99)
        b_start = (await b.expect("frame"))["state"]["car"]
        b_url = (await b.view3d())["data"]["url"]
        assert b_url != url
        wb, logb = await viewer_log(live, b_url)
        assert await read_until(wb, logb, lambda l: car_at(l, b_start["x"], b_start["y"]))
        more = (await a.steps(30))["state"]["car"]
        assert await read_until(ws, log, lambda l: car_at(l, more["x"], more["y"]))
        await read_until(wb, logb, lambda l: False, timeout=0.5)     # let anything stray arrive
        assert all(abs(p[0] - more["x"]) > 1.0 for p in logb.positions["/car"])
        assert car_at(logb, b_start["x"], b_start["y"])

        # asking again on the same socket gives the same scene
        assert (await a.view3d())["data"]["url"] == url

        # the key dies with the session: its viewer is closed and the page is gone
        await a.close()
        with pytest.raises(websockets.ConnectionClosed):
            await read_until(ws, log, lambda l: False, timeout=10)
        assert httpx.get(f"{live.base}{url}").status_code == 404  # noqa: ASYNC210
        await wb.close()
        await b.close()
    run(scenario())


def test_a_wrong_key_or_another_origin_is_refused(live):
    async def scenario():
        a = await SimClient.open(live, "bench", live.student("Alan"))
        url = (await a.view3d())["data"]["url"]
        wrong = "/viser/" + "A" * 32 + "/"
        r = httpx.get(f"{live.base}{wrong}")  # noqa: ASYNC210
        assert r.status_code == 404 and "View in 3-D" in r.json()["detail"]
        for target, origin in ((wrong, "same"), (url, "http://evil.example"), (url, None),
                               (url, f"http://127.0.0.1:{live.port + 1}")):
            with pytest.raises(websockets.InvalidStatus) as refused:
                await open_viewer(live, target, origin=origin)
            assert refused.value.response.status_code == 403, (target, origin)
        # the right key from this origin but without Viser's subprotocol: Viser's own refusal
        ws = await open_viewer(live, url, protocols=["viser-v0.0.1"])
        with pytest.raises(websockets.ConnectionClosed) as closed:
            await ws.recv()
        assert closed.value.rcvd.code == 1002
        await a.close()
    run(scenario())


def test_the_share_link_request_does_nothing(live):
    hub = live.hub

    async def scenario():
        a = await SimClient.open(live, "bench", live.student("Barbara"))
        url = (await a.view3d())["data"]["url"]
        ws, log = await viewer_log(live, url)
        assert await read_until(ws, log, lambda l: "/car" in l.nodes)
        await ws.send(encode("ShareUrlRequest"))
        # and straight at Viser, past the proxy's filter: its own handler is disabled too
        import websockets as wsl
        direct = await wsl.connect(f"ws://127.0.0.1:{hub.port}/", subprotocols=[subprotocol()])
        await direct.send(camera_message())
        await direct.send(encode("ShareUrlRequest"))
        await read_until(ws, log, lambda l: False, timeout=1.5)
        assert "ShareUrlUpdated" not in log.types()
        assert hub.child_stats()["share_tunnel"] is False   # no tunnel was opened
        # a page that reached Viser without a key sees an empty scene: no room is its own
        dlog = SceneLog()
        await read_until(direct, dlog, lambda l: False, timeout=1.0)
        assert not ({"/car", "/lane/surface"} & set(dlog.nodes))
        await direct.close()
        await ws.close()
        await a.close()
    run(scenario())


def test_the_wind_scene_shows_the_wind_and_the_students_estimate(live):
    async def scenario():
        w = await SimClient.open(live, "wind", live.student("Katherine"))
        await w.send(type="reset", params={"wind": 0.8}, seed=4)
        await w.expect("frame")
        url = (await w.view3d())["data"]["url"]
        ws, log = await viewer_log(live, url)
        assert await read_until(ws, log, lambda l: WIND_NODES <= set(l.nodes))
        await w.send(type="set", params={"wind": -1.2})
        state = (await w.steps(60))["state"]

        def arrows(l: SceneLog, name: str):
            """(base y, tip y) of each flat arrow of a node (7 vertices an arrow)."""
            v = l.nodes[name].get("props", {}).get("vertices")
            if v is None:
                return None
            v = v.reshape(-1, 7, 3)
            return v[:, 0, 1], v[:, 6, 1]

        def field_matches(l: SceneLog) -> bool:
            ends = arrows(l, "/wind/field")
            # every field arrow as long as the wind, pointing down (the wind is negative)
            return ends is not None and len(ends[0]) >= 6 and \
                bool(abs((ends[1] - ends[0]) + 1.5 * 1.2).max() < 1e-3)

        assert await read_until(ws, log, field_matches)
        robot = lambda l: (l.position("/robot") or (None,))[0]
        assert await read_until(ws, log, lambda l: robot(l) is not None
                                and abs(robot(l) - state["t"] * 0.05) < 1e-3)

        def beside(l: SceneLog) -> bool:    # the estimate's arrow and the truth's, side by side
            est, true = arrows(l, "/gauge/estimate"), arrows(l, "/gauge/true")
            return est is not None and true is not None and \
                abs((est[1] - est[0])[0] - 1.6 * state["estimate"]) < 1e-3 and \
                abs((true[1] - true[0])[0] + 1.6 * 1.2) < 1e-3
        assert await read_until(ws, log, beside)
        await ws.close()
        await w.close()
    run(scenario())


def test_view3d_only_on_the_bench_and_wind_and_without_arguments(live):
    async def scenario():
        road = await SimClient.open(live, "road", live.student("Edsger"))
        assert "view3d" not in road.ready["commands"]
        await road.send(type="command", name="view3d")
        assert (await road.expect("error"))["code"] == "unknown_command"
        await road.close()
        b = await SimClient.open(live, "bench", live.student("Donald"))
        await b.send(type="command", name="view3d", args={"x": 1})
        err = await b.expect("error")
        assert err["code"] == "bad_params" and "no arguments" in err["message"]
        await b.close()
    run(scenario())


def test_no_viser_starts_cleanly_and_view3d_says_why(tmp_path):
    threads = lambda: sum(t.name in ("viser-feed", "viser-monitor") for t in threading.enumerate())
    before, children = threads(), scene_processes()
    live, stop = serve(make_app(tmp_path, viser=False))
    try:
        assert live.hub is None and threads() == before and scene_processes() == children
        assert httpx.get(f"{live.base}/healthz").status_code == 200
        r = httpx.get(f"{live.base}/viser/whatever/")
        assert r.status_code == 404 and "--no-viser" in r.json()["detail"]

        async def scenario():
            b = await SimClient.open(live, "bench")
            assert "view3d" in b.ready["commands"]
            await b.send(type="command", name="view3d")
            err = await b.expect("error")
            assert err["code"] == "bad_params" and "--no-viser" in err["message"]
            await b.close()
        run(scenario())
    finally:
        stop()


def test_stopping_the_server_ends_the_scene_process_and_frees_visers_port_and_threads(tmp_path):
    before = set(threading.enumerate())
    live, stop = serve(make_app(tmp_path))
    port, pid = live.hub.port, live.hub.child_pid
    assert pid in scene_processes()
    assert not port_free(port)
    assert live.hub.child_stats()["host"] == "127.0.0.1"   # Viser listens on loopback only
    stop()
    assert process_gone(pid) and pid not in scene_processes()
    assert port_free(port)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and set(threading.enumerate()) - before:
        time.sleep(0.05)
    assert not (set(threading.enumerate()) - before), set(threading.enumerate()) - before


def test_at_most_rate_hz_states_reach_the_scene_process_and_each_viewer(live):
    """Frames may come at any rate; the scene process is sent at most ``rate_hz`` states a
    second of a room, and a viewer gets at most ``rate_hz`` scene updates a second."""
    hub: ViserHub = live.hub

    async def scenario():
        b = await SimClient.open(live, "bench", live.student("Frances"))
        url = (await b.view3d())["data"]["url"]
        ws, log = await viewer_log(live, url)
        assert await read_until(ws, log, lambda l: "/car" in l.nodes)
        room = hub.room(url.split("/")[2])
        state = dict(room.state)
        sent, updates, began = hub.sent, hub.child_stats()["updates"], time.monotonic()
        for i in range(3000):              # far faster than any session steps
            room.post(i, {**state, "car": {**state["car"], "x": i / 1000}})
            if i % 50 == 0:
                await asyncio.sleep(0.005)
        elapsed = time.monotonic() - began
        assert 1 <= hub.sent - sent <= hub.rate_hz * elapsed + 2
        assert await read_until(ws, log, lambda l: car_at(l, 2.999, state["car"]["y"]))
        shown = hub.child_stats()["updates"] - updates
        assert 1 <= shown <= hub.rate_hz * (time.monotonic() - began) + 2
        await ws.close()
        await b.close()
    run(scenario())


@pytest.mark.parametrize("raw", [True, False], ids=["frames-as-they-come", "re-sent-messages"])
def test_visers_frames_reach_the_page_through_either_splice(live, monkeypatch, raw):
    """Under uvicorn the proxy writes Viser's frames to the page's transport as they came; on
    a server whose transport it cannot reach it re-sends each message. Both show the run."""
    from server.viser3d import proxy
    found: list = []

    def spy(send):
        transport = real(send) if raw else None
        found.append(transport)
        return transport
    real = proxy.page_transport
    monkeypatch.setattr(proxy, "page_transport", spy)

    async def scenario():
        b = await SimClient.open(live, "bench", live.student("Hedy"))
        await b.send(type="reset", params={"method": "bc"}, seed=21)
        await b.expect("frame")
        url = (await b.view3d())["data"]["url"]
        ws, log = await viewer_log(live, url)
        assert await read_until(ws, log, lambda l: BENCH_NODES <= set(l.nodes))
        last = (await b.steps(20))["state"]["car"]
        assert await read_until(ws, log, lambda l: car_at(l, last["x"], last["y"]))
        await ws.send(camera_message(position=(1.0, -5.0, 4.0)))   # the page's input still flows
        await ws.close()
        await b.close()
    run(scenario())
    assert found and all((t is not None) == raw for t in found), found


def test_in_class_mode_view3d_waits_to_learn_whose_socket_it_is(tmp_path):
    """A class server gives the 3-D view to signed-in students only. Whose socket it is gets
    looked up beside the handshake, so a ``view3d`` sent right after ``ready`` may arrive first:
    it waits for the answer rather than refusing a signed-in student (here the lookup is made
    slow on purpose); a socket without a student's token is refused with the reason."""
    from server.routers.sims import StudentLookup
    live, stop = serve(make_app(tmp_path, class_mode=True))
    try:
        admin = {"Authorization": "Bearer instructor-secret-for-viser-tests"}
        code = httpx.get(f"{live.base}/api/instructor/join-code", headers=admin).json()["join_code"]
        r = httpx.post(f"{live.base}/api/students", json={"name": "Grace", "join_code": code})
        assert r.status_code == 201, r.text
        live.app.state.student_lookup = StudentLookup(live.app.state.db, every=1.0)

        async def scenario():
            signed_in = await SimClient.open(live, "wind", r.json()["token"])
            answer = await signed_in.view3d()
            assert answer["type"] == "result" and answer["data"]["url"].startswith("/viser/")
            await signed_in.close()
            anonymous = await SimClient.open(live, "wind")
            err = await anonymous.view3d()
            assert err["type"] == "error" and "signed-in students" in err["message"]
            await anonymous.close()
        run(scenario())
    finally:
        stop()


def test_the_bench_scene_shows_a_chunk_methods_plan_and_marks_where_the_car_failed(live):
    """The planned chunk is drawn while a chunk method drives and hidden for a steering one;
    the red cross appears where the car failed, and goes with the next episode."""
    async def scenario():
        a = await SimClient.open(live, "bench", live.student("Ada"))
        # this seed leaves the lane at step 42 (checked below, so a changed sim fails here)
        await a.send(type="reset", params={"method": "bc_chunks", "noise": 0.15}, seed=6)
        await a.expect("frame")
        ws, log = await viewer_log(live, (await a.view3d())["data"]["url"])
        state = (await a.steps(10))["state"]
        assert state["plan"] and not state["failure"]
        assert await read_until(ws, log, lambda l: l.shown("/plan/points") and l.shown("/plan/line"))
        assert not log.shown("/failure")
        for _ in range(100):
            state = (await a.steps(1))["state"]
            if state["failure"]:
                break
        assert state["failure"] == "lane_departure", state
        car = state["car"]
        assert await read_until(ws, log, lambda l: l.shown("/failure"))
        x, y, _ = log.position("/failure")
        assert math.isclose(x, car["x"], abs_tol=1e-3) and math.isclose(y, car["y"], abs_tol=1e-3)

        await a.send(type="reset", params={"method": "bc", "noise": 0.0}, seed=1)
        await a.expect("frame")
        state = (await a.steps(5))["state"]
        assert not state["plan"] and not state["failure"]
        assert await read_until(ws, log, lambda l: not l.shown("/failure")
                                and not l.shown("/plan/points") and not l.shown("/plan/line"))
        await ws.close()
        await a.close()
    run(scenario())
