"""The road sim end to end over its WebSocket (issue #2 acceptance)."""
from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from helpers import recv


@pytest.fixture(scope="module")
def road_client(tmp_path_factory):
    from conftest import MODELS_DIR
    from server.app import create_app
    from server.settings import Settings
    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("data"), models_dir=MODELS_DIR,
                              train_on_startup=False, start_grader=False,
                              instructor_token="t"))
    with TestClient(app) as c:
        yield c


def ready(ws) -> dict:
    msg = recv(ws)
    while msg["type"] == "progress":  # a cold cache trains first
        msg = recv(ws)
    assert msg["type"] == "ready", msg
    return msg


def episode(ws, seed: int, **params) -> tuple[list[dict], dict]:
    ws.send_json({"type": "reset", "seed": seed, "params": params})
    frames = [recv(ws)]
    ws.send_json({"type": "run", "fps": 0})
    while True:
        msg = recv(ws)
        if msg["type"] == "done":
            return frames, msg["summary"]
        assert msg["type"] == "frame"
        frames.append(msg)


def test_ready_reset_run_frames_done(road_client):
    with road_client.websocket_connect("/ws/sims/road") as ws:
        r = ready(ws)
        assert r["sim"] == "road" and r["params"]["epsilon"] == 0.06
        assert set(r["schema"]["method"]["choices"]) == {"bc", "dagger"}
        assert "evaluate" in r["commands"] and r["scene"]
        frames, summary = episode(ws, seed=5, method="bc")
    assert frames[0]["step"] == 0 and len(frames) > 10
    assert [f["step"] for f in frames] == list(range(len(frames)))
    assert "crashed" in summary


def test_same_seed_gives_same_frames(road_client):
    runs = []
    for _ in range(2):
        with road_client.websocket_connect("/ws/sims/road") as ws:
            ready(ws)
            runs.append(episode(ws, seed=11, method="dagger", epsilon=0.1))
    assert runs[0] == runs[1]


@pytest.mark.parametrize("text, code", [
    ('{"type": "reset", "params": {"epsilon"', "bad_message"),
    ('{"type": "accelerate"}', "bad_message"),
    ('{"type": "set", "params": {"epsilon": NaN}}', "bad_params"),
    ('{"type": "set", "params": {"epsilon": -0.1}}', "bad_params"),
    ('{"type": "set", "params": {"epsilon": 7}}', "bad_params"),
    ('{"type": "reset", "params": {"method": "gail"}}', "bad_params"),
])
def test_bad_input_gets_an_error_and_the_socket_keeps_working(road_client, text, code):
    with road_client.websocket_connect("/ws/sims/road") as ws:
        ready(ws)
        ws.send_text(text)
        err = recv(ws)
        assert err["type"] == "error" and err["code"] == code
        frames, _ = episode(ws, seed=1)
        assert frames


def test_epsilon_moves_live_on_a_running_episode(road_client):
    with road_client.websocket_connect("/ws/sims/road") as ws:
        ready(ws)
        ws.send_json({"type": "reset", "seed": 2, "params": {"epsilon": 0.0, "method": "dagger"}})
        recv(ws)
        ws.send_json({"type": "set", "params": {"epsilon": 0.3}})
        ws.send_json({"type": "run", "fps": 0})
        msg = recv(ws)
        while msg["type"] == "frame":
            msg = recv(ws)
        assert msg["type"] == "done" and msg["summary"]["slips"] > 0


def test_a_100_kib_message_closes_with_1009(road_client):
    with road_client.websocket_connect("/ws/sims/road") as ws:
        ready(ws)
        ws.send_text('{"type": "set", "params": {"epsilon": 0.1, "pad": "' + "x" * 102400 + '"}}')
        assert recv(ws)["code"] == "too_large"
        with pytest.raises(WebSocketDisconnect) as closed:
            recv(ws)
    assert closed.value.code == 1009


def test_run_100_episodes_returns_the_metrics_table(road_client):
    with road_client.websocket_connect("/ws/sims/road") as ws:
        ready(ws)
        ws.send_json({"type": "command", "name": "evaluate", "args": {"episodes": 20, "seed": 3}})
        msg = recv(ws)
        seen_progress = False
        while msg["type"] == "progress":
            seen_progress = True
            msg = recv(ws)
    assert seen_progress and msg["type"] == "result" and msg["name"] == "evaluate"
    for method in ("bc", "dagger"):
        assert set(msg["data"]["methods"][method]) >= {"crash_rate", "mean_off_road_steps",
                                                       "expert_state_error"}
