"""The session runner speaks protocol v1 (SPEC §5) — checked with a tiny counter sim."""
from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from helpers import CounterSim, recv
from server import protocol as P


def frames_until_done(ws) -> tuple[list[dict], dict]:
    frames = []
    while True:
        msg = recv(ws)
        if msg["type"] == "done":
            return frames, msg
        assert msg["type"] == "frame", msg
        frames.append(msg)


def test_ready_comes_first_with_schema_and_scene(ws_client):
    with ws_client.websocket_connect("/ws/sims/counter") as ws:
        ready = recv(ws)
    assert ready["type"] == "ready" and ready["protocol"] == 1 and ready["sim"] == "counter"
    assert ready["schema"]["drift"] == {"type": "float", "default": 0.0, "min": -1.0, "max": 1.0}
    assert ready["params"] == {"drift": 0.0, "horizon": 20, "mode": "a"}
    assert ready["commands"] == ["evaluate", "bump", "rewind"]
    assert ready["scene"] == {"width": 1}
    manifest = ready["manifest"]
    assert manifest == ws_client.get("/api/sims").json()[-1]
    assert list(manifest["commands"]) == ready["commands"]
    assert manifest["commands"]["bump"]["returns_state"] is True
    assert manifest["commands"]["evaluate"]["returns_state"] is False
    assert manifest["evaluate"]["label"] == "Run 100 episodes"
    assert manifest["state"]["properties"]["t"]["description"] == "steps taken"


def test_reset_run_streams_frames_then_done(ws_client):
    with ws_client.websocket_connect("/ws/sims/counter") as ws:
        recv(ws)
        ws.send_json({"type": "reset", "seed": 3, "params": {"horizon": 5}})
        first = recv(ws)
        assert first == {"type": "frame", "step": 0, "state": {"x": 0.0, "t": 0, "drift": 0.0}}
        ws.send_json({"type": "run", "fps": 0})
        frames, done = frames_until_done(ws)
    assert [f["step"] for f in frames] == [1, 2, 3, 4, 5]
    assert done["summary"]["steps"] == 5


def test_same_seed_gives_same_frames(ws_client):
    runs = []
    for _ in range(2):
        with ws_client.websocket_connect("/ws/sims/counter") as ws:
            recv(ws)
            ws.send_json({"type": "reset", "seed": 42})
            recv(ws)
            ws.send_json({"type": "run", "fps": 0})
            runs.append(frames_until_done(ws))
    assert runs[0] == runs[1]


@pytest.mark.parametrize("text, code", [
    ("{not json", "bad_message"),
    ('{"type": "teleport"}', "bad_message"),
    ('{"no_type": 1}', "bad_message"),
    ('{"type": "run", "fps": -1}', "bad_message"),
    ('{"type": "run", "fps": 1000}', "bad_message"),
    ('{"type": "set", "params": {"drift": NaN}}', "bad_params"),
    ('{"type": "set", "params": {"drift": Infinity}}', "bad_params"),
    ('{"type": "set", "params": {"drift": 5}}', "bad_params"),
    ('{"type": "set", "params": {"drift": "fast"}}', "bad_params"),
    ('{"type": "set", "params": {"horizon": 2.5}}', "bad_params"),
    ('{"type": "set", "params": {"mode": "c"}}', "bad_params"),
    ('{"type": "set", "params": {"gravity": 1}}', "bad_params"),
    ('{"type": "reset", "params": {"drift": true}}', "bad_params"),
    ('{"type": "command", "name": "fly"}', "unknown_command"),
    ('{"type": "command", "name": "evaluate", "args": {"episodes": -3}}', "bad_params"),
])
def test_bad_messages_get_an_error_and_the_socket_keeps_working(ws_client, text, code):
    with ws_client.websocket_connect("/ws/sims/counter") as ws:
        recv(ws)
        ws.send_text(text)
        err = recv(ws)
        assert err["type"] == "error" and err["code"] == code and err["message"]
        ws.send_json({"type": "reset", "seed": 1})
        assert recv(ws)["type"] == "frame"


def test_rejected_params_change_nothing(ws_client):
    with ws_client.websocket_connect("/ws/sims/counter") as ws:
        recv(ws)
        ws.send_json({"type": "reset", "seed": 1, "params": {"drift": 0.5}})
        recv(ws)
        ws.send_json({"type": "set", "params": {"drift": 0.25, "horizon": -4}})
        assert recv(ws)["code"] == "bad_params"
        ws.send_json({"type": "step"})
        assert recv(ws)["state"]["drift"] == 0.5


def test_set_takes_effect_on_the_running_episode(ws_client):
    with ws_client.websocket_connect("/ws/sims/counter") as ws:
        recv(ws)
        ws.send_json({"type": "reset", "seed": 1, "params": {"horizon": 10000}})
        recv(ws)
        ws.send_json({"type": "run", "fps": 240})
        assert recv(ws)["state"]["drift"] == 0.0
        ws.send_json({"type": "set", "params": {"drift": 0.75}})
        drifts = [recv(ws)["state"]["drift"] for _ in range(20)]
        assert drifts[-1] == 0.75
        ws.send_json({"type": "pause"})


def test_pause_stops_frames_and_step_advances_one(ws_client):
    with ws_client.websocket_connect("/ws/sims/counter") as ws:
        recv(ws)
        ws.send_json({"type": "reset", "seed": 1, "params": {"horizon": 10000}})
        recv(ws)
        ws.send_json({"type": "run", "fps": 120})
        recv(ws)
        ws.send_json({"type": "pause"})
        ws.send_json({"type": "command", "name": "evaluate", "args": {"episodes": 2}})
        # frames already in flight may arrive; after the pause only the command's messages come
        msgs = []
        while True:
            m = recv(ws)
            msgs.append(m)
            if m["type"] == "result":
                break
        ws.send_json({"type": "step"})
        after = recv(ws)
        frames = [m for m in msgs if m["type"] == "frame"]
        last = frames[-1]["step"] if frames else 1
        assert after["type"] == "frame" and after["step"] == last + 1


def test_evaluate_reports_progress_then_result(ws_client):
    with ws_client.websocket_connect("/ws/sims/counter") as ws:
        recv(ws)
        ws.send_json({"type": "command", "name": "evaluate",
                      "args": {"episodes": 3, "seed": 7, "drift": 1.0}})
        msgs = []
        while not msgs or msgs[-1]["type"] != "result":
            msgs.append(recv(ws))
    assert [m["done"] for m in msgs if m["type"] == "progress"] == [1, 2, 3]
    assert {(m["kind"], m["command"]) for m in msgs if m["type"] == "progress"} == {
        ("command", "evaluate")}
    assert msgs[-1]["name"] == "evaluate" and msgs[-1]["data"]["episodes"] == 3


def test_state_command_answers_result_and_a_fresh_frame(ws_client):
    with ws_client.websocket_connect("/ws/sims/counter") as ws:
        recv(ws)
        ws.send_json({"type": "reset", "seed": 1})
        recv(ws)
        ws.send_json({"type": "command", "name": "bump"})
        assert recv(ws)["type"] == "result"
        assert recv(ws)["state"]["x"] == 100.0


def test_run_after_done_asks_for_reset(ws_client):
    with ws_client.websocket_connect("/ws/sims/counter") as ws:
        recv(ws)
        ws.send_json({"type": "reset", "seed": 1, "params": {"horizon": 1}})
        recv(ws)
        ws.send_json({"type": "step"})
        assert recv(ws)["type"] == "frame"
        assert recv(ws)["type"] == "done"
        ws.send_json({"type": "run"})
        err = recv(ws)
        assert err["type"] == "error" and err["code"] == "episode_over"
        assert "reset" in err["message"]   # a v1 client that reads the text still understands
        ws.send_json({"type": "step"})
        assert recv(ws)["code"] == "episode_over"


def test_oversize_message_closes_with_1009(ws_client):
    with ws_client.websocket_connect("/ws/sims/counter") as ws:
        recv(ws)
        ws.send_text(json.dumps({"type": "set", "params": {"x": "a" * (100 * 1024)}}))
        assert recv(ws)["code"] == "too_large"
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
    assert closed.value.code == 1009


def test_flood_gets_rate_limited_then_1008(ws_client):
    with ws_client.websocket_connect("/ws/sims/counter") as ws:
        recv(ws)
        for _ in range(P.MAX_MESSAGES_PER_SECOND + 5):
            ws.send_json({"type": "pause"})
        with pytest.raises(WebSocketDisconnect) as closed:
            while True:
                msg = ws.receive_json()
                if msg["type"] == "error":
                    assert msg["code"] == "rate_limited"
    assert closed.value.code == 1008


def test_unknown_sim_is_refused_clearly(ws_client):
    with ws_client.websocket_connect("/ws/sims/nope") as ws:
        msg = ws.receive_json()
        assert msg["type"] == "error" and "unknown simulation" in msg["message"]


def test_disconnect_mid_run_cleans_up(ws_client):
    app = ws_client.app
    with ws_client.websocket_connect("/ws/sims/counter") as ws:
        recv(ws)
        ws.send_json({"type": "reset", "params": {"horizon": 10000}})
        recv(ws)
        ws.send_json({"type": "run", "fps": 60})
        recv(ws)
        assert len(app.state.live_sessions) == 1
    # the server notices the close and drops the session
    import time
    for _ in range(100):
        if not app.state.live_sessions:
            break
        time.sleep(0.02)
    assert app.state.live_sessions == {}


def test_training_never_blocks_the_server(app_factory, tmp_path):
    from helpers import SlowTrainingSim
    app = app_factory(models_dir=tmp_path / "models")
    app.state.runtime.sims["slow"] = SlowTrainingSim
    SlowTrainingSim.release.clear()
    with TestClient(app) as c:
        with c.websocket_connect("/ws/sims/slow") as ws:
            first = recv(ws)
            assert first["type"] == "progress" and first["kind"] == "training"
            # while it trains, the HTTP side answers and the socket refuses work politely
            assert c.get("/healthz").json()["models"]["slow"] in ("training", "queued")
            ws.send_json({"type": "reset"})
            msgs = [recv(ws)]
            while msgs[-1]["type"] == "progress":
                msgs.append(recv(ws))
            assert msgs[-1]["type"] == "error" and msgs[-1]["code"] == "busy"
            SlowTrainingSim.release.set()
            msg = recv(ws)
            while msg["type"] == "progress":
                msg = recv(ws)
            assert msg["type"] == "ready"
        assert c.get("/healthz").json()["models"]["slow"] == "ready"


def test_a_state_command_that_restarts_the_episode_allows_run_again(ws_client):
    with ws_client.websocket_connect("/ws/sims/counter") as ws:
        recv(ws)
        ws.send_json({"type": "reset", "seed": 1, "params": {"horizon": 2}})
        recv(ws)
        ws.send_json({"type": "run", "fps": 0})
        frames_until_done(ws)
        ws.send_json({"type": "command", "name": "rewind"})
        assert recv(ws)["type"] == "result"
        assert recv(ws)["state"]["t"] == 0
        ws.send_json({"type": "run", "fps": 0})
        frames, done = frames_until_done(ws)
        assert len(frames) == 2 and done["summary"]["steps"] == 2


def test_a_visitor_leaving_never_cancels_queued_training(app_factory, tmp_path):
    from helpers import QueuedSim, SlowTrainingSim
    app = app_factory(models_dir=tmp_path / "models")
    app.state.runtime.sims.update(slow=SlowTrainingSim, queued=QueuedSim)
    SlowTrainingSim.release.clear()
    with TestClient(app) as c:
        with c.websocket_connect("/ws/sims/slow") as ws:
            assert recv(ws)["type"] == "progress"        # the slow sim holds the trainer
        with c.websocket_connect("/ws/sims/queued") as ws:
            assert recv(ws)["type"] == "progress"        # queued behind it; the tab closes
        SlowTrainingSim.release.set()
        with c.websocket_connect("/ws/sims/queued") as ws:
            msg = recv(ws)
            while msg["type"] == "progress":
                msg = recv(ws)
            assert msg["type"] == "ready"
        assert c.get("/healthz").json()["models"]["queued"] == "ready"


def test_command_arguments_are_validated_by_their_schema(ws_client):
    with ws_client.websocket_connect("/ws/sims/counter") as ws:
        recv(ws)
        ws.send_json({"type": "command", "name": "bump", "args": {"height": 3}})
        err = recv(ws)
        assert err["code"] == "bad_params" and "height" in err["message"]
        ws.send_json({"type": "command", "name": "evaluate", "args": {"episodes": 0}})
        err = recv(ws)
        assert err["code"] == "bad_params" and "episodes" in err["message"]


class Recorder:
    def __init__(self):
        self.calls = []

    def on_reset(self, sim):
        self.calls.append(("reset", sim.p["horizon"]))

    def on_frame(self, sim, step, state):
        self.calls.append(("frame", step))

    def on_params(self, params):
        self.calls.append(("params", params))

    def on_phase(self, phase):
        self.calls.append(("phase", phase.value))

    def on_close(self):
        self.calls.append(("close",))


def test_observers_see_resets_frames_params_phases_and_close(ws_client):
    rec = Recorder()
    runtime = ws_client.app.state.runtime
    runtime.add_observer("counter", lambda session: rec)
    with ws_client.websocket_connect("/ws/sims/counter") as ws:
        recv(ws)
        ws.send_json({"type": "reset", "seed": 1, "params": {"horizon": 2}})
        recv(ws)
        ws.send_json({"type": "set", "params": {"drift": 0.5}})
        ws.send_json({"type": "run", "fps": 0})
        frames_until_done(ws)
    while ("close",) not in rec.calls:
        pass
    assert rec.calls == [("reset", 20), ("reset", 2), ("frame", 0), ("params", {"drift": 0.5}),
                         ("phase", "running"), ("frame", 1), ("frame", 2), ("phase", "done"),
                         ("close",)]


def test_a_failing_observer_is_dropped_and_the_session_goes_on(ws_client):
    class Broken:
        def on_frame(self, sim, step, state):
            raise RuntimeError("boom")

    ws_client.app.state.runtime.add_observer("counter", lambda session: Broken())
    with ws_client.websocket_connect("/ws/sims/counter") as ws:
        recv(ws)
        ws.send_json({"type": "reset", "seed": 1, "params": {"horizon": 2}})
        assert recv(ws)["type"] == "frame"
        ws.send_json({"type": "run", "fps": 0})
        frames, _ = frames_until_done(ws)
    assert len(frames) == 2


def test_a_server_command_is_published_and_answered(ws_client):
    from server.sessions import ServerCommand
    from sims.base import CommandError

    async def view(session, args):
        if args.get("bad"):
            raise CommandError("no such view")
        return {"url": f"/views/{session.sim_cls.id}/{session.step_no}"}

    runtime = ws_client.app.state.runtime
    runtime.register_command("counter", "view3d", ServerCommand("3-D view", view))
    with pytest.raises(ValueError):
        runtime.register_command("counter", "bump", ServerCommand("clash", view))
    assert ws_client.get("/api/sims").json()[-1]["commands"]["view3d"]["server"] is True
    with ws_client.websocket_connect("/ws/sims/counter") as ws:
        ready = recv(ws)
        assert "view3d" in ready["commands"] and ready["manifest"]["commands"]["view3d"]["server"]
        ws.send_json({"type": "command", "name": "view3d"})
        assert recv(ws) == {"type": "result", "name": "view3d", "data": {"url": "/views/counter/0"}}
        ws.send_json({"type": "command", "name": "view3d", "args": {"bad": True}})
        assert recv(ws)["code"] == "bad_params"


def test_live_sessions_say_since_and_whether_running(ws_client):
    import time as _time
    live = ws_client.app.state.live_sessions
    with ws_client.websocket_connect("/ws/sims/counter") as ws:
        recv(ws)
        (entry,) = live.values()
        assert entry["sim"] == "counter" and entry["student"] is None
        assert abs(entry["since"] - _time.time()) < 60 and entry["running"] is False
        ws.send_json({"type": "reset", "seed": 1, "params": {"horizon": 10_000}})
        recv(ws)
        ws.send_json({"type": "run", "fps": 30})
        recv(ws)
        assert entry["running"] is True
        ws.send_json({"type": "pause"})
        ws.send_json({"type": "step"})   # answered after the pause took effect
        while recv(ws)["step"] <= 1:
            pass
        assert entry["running"] is False


# ---- frames that carry only what changed ----------------------------------------------------

def _stepped(ws_client, url: str, seed: int, steps: int) -> list[dict]:
    with ws_client.websocket_connect(url) as ws:
        assert recv(ws)["type"] == "ready"
        ws.send_json({"type": "reset", "seed": seed})
        out = [recv(ws)]
        for _ in range(steps):
            ws.send_json({"type": "step"})
            out.append(recv(ws))
    return out


def test_delta_frames_rebuild_the_full_frames_and_send_a_trail_a_point_at_a_time(ws_client):
    full = _stepped(ws_client, "/ws/sims/bench?frames=full", 5, 40)
    delta = _stepped(ws_client, "/ws/sims/bench?frames=delta", 5, 40)
    assert all("state" in f for f in full)
    assert "state" in delta[0] and all("state" not in f for f in delta[1:])
    state = None
    for f, d in zip(full, delta):
        assert d["step"] == f["step"]
        state = P.apply_frame(state, d)
        assert state == f["state"]
    grew = [d for d in delta[1:] if "trail" in d.get("append", {})]
    assert grew and all(len(d["append"]["trail"]) <= 2 for d in grew)
    assert all("trail" not in d.get("changes", {}) for d in delta[1:])
    assert sum(map(len, map(json.dumps, delta))) < sum(map(len, map(json.dumps, full))) / 2


def test_a_delta_socket_gets_a_full_frame_after_reset_and_after_a_state_command(ws_client):
    with ws_client.websocket_connect("/ws/sims/counter?frames=delta") as ws:
        recv(ws)
        ws.send_json({"type": "reset", "seed": 1})
        assert recv(ws)["state"]["t"] == 0
        ws.send_json({"type": "step"})
        step = recv(ws)
        assert "state" not in step and step["changes"]["t"] == 1 and "drift" not in step["changes"]
        ws.send_json({"type": "command", "name": "bump"})
        assert recv(ws)["type"] == "result"
        assert "state" in recv(ws)
        ws.send_json({"type": "reset", "seed": 1})
        assert recv(ws)["state"] == {"x": 0.0, "t": 0, "drift": 0.0}


def test_delta_encoding_of_lists():
    prev = {"trail": [[0, 0]], "xs": [1, 2, 3], "n": 1, "gone": True}
    assert P.frame_delta(None, prev) is None
    assert P.frame_delta(prev, {"trail": [[0, 0]]}) is None          # a key left: full
    d = P.frame_delta(prev, {"trail": [[0, 0], [1, 1]], "xs": [2, 3], "n": 1, "gone": True})
    assert d == {"changes": {"xs": [2, 3]}, "append": {"trail": [[1, 1]]}}
    assert P.apply_frame(prev, d) == {"trail": [[0, 0], [1, 1]], "xs": [2, 3], "n": 1,
                                      "gone": True}
    with pytest.raises(P.BadMessage):
        P.apply_frame(None, d)


def test_an_unknown_frame_encoding_is_refused_clearly(ws_client):
    with ws_client.websocket_connect("/ws/sims/counter?frames=zip") as ws:
        msg = recv(ws)
        assert msg["type"] == "error" and "frames=delta" in msg["message"]
        with pytest.raises(WebSocketDisconnect) as e:
            ws.receive_text()
    assert e.value.code == 1008


# ---- progress off the way to the first frame -------------------------------------------------

def test_runs_are_recorded_in_batches_off_the_way_to_the_first_frame(ws_client):
    import time
    body = ws_client.post("/api/students", json={"name": "Grace"}).json()
    headers = {"Authorization": f"Bearer {body['token']}"}
    with ws_client.websocket_connect(f"/ws/sims/counter?token={body['token']}") as ws:
        recv(ws)
        for _ in range(3):
            ws.send_json({"type": "reset", "seed": 1, "params": {"horizon": 2}})
            recv(ws)
            ws.send_json({"type": "run", "fps": 0})
            frames_until_done(ws)
    end = time.monotonic() + 10
    while time.monotonic() < end:
        runs = ws_client.get("/api/me", headers=headers).json()["progress"]["sim_runs"]
        if runs:
            break
        time.sleep(0.1)
    assert runs == {"counter": 3}


@pytest.mark.parametrize("state, delta", [
    ({"x": 0.25, "t": 3, "trail": [[1.5, 2e-07], [1e300, -0.0]], "none": None, "s": "é"}, {}),
    (None, {"changes": {"x": 1e-05, "gone": None}, "append": {"trail": [[0, 1]]}}),
    (None, {"changes": {}, "append": {}}),
])
def test_the_fast_frame_text_is_the_frame_models_text(state, delta):
    assert P.frame_text(7, state, **delta) == P.dump(P.Frame(step=7, state=state, **delta))
    P.server_adapter.validate_json(P.frame_text(7, state, **delta))


@pytest.mark.parametrize("sim_id", ["counter", *__import__("sims").SIMS])
def test_the_fast_ready_text_is_the_ready_models_text(make_sim, sim_id):
    from server.sessions import manifest_with
    sim = CounterSim({}) if sim_id == "counter" else make_sim(sim_id)
    sim.reset(None, 3)
    m = manifest_with(type(sim), None)
    args = (sim.id, dict(sim.p), m["params"], sim.command_names(), sim.scene(), m)
    wire = P.wire_manifest(m)
    fast = P.ready_text(args[0], args[1], wire["params"], *args[3:5], wire)
    assert fast == P.dump(P.Ready(sim=args[0], params=args[1], schema=args[2], commands=args[3],
                                  scene=args[4], manifest=args[5]))
    P.server_adapter.validate_json(fast)
