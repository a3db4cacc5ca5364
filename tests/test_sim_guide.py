"""docs/SIM_GUIDE.md's example is all it takes to add a sim: its one file is found as a sim,
and once registered it is in GET /api/sims and in `ready`, its buttons and evaluate declared,
its frames valid against its State model."""
from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from guide_example import load_sim, unload
from helpers import recv
from sims import _declared


@pytest.fixture
def hold(tmp_path):
    path, cls = load_sim(tmp_path)
    yield path, cls
    unload()


def test_the_guides_file_is_found_as_a_sim(hold):
    path, _ = hold
    assert _declared(path) == [(0, "hold", "HoldSim")]


def test_the_guides_sim_is_served_from_its_declaration_alone(hold, app_factory, tmp_path):
    _, cls = hold
    app = app_factory(models_dir=tmp_path / "models")
    app.state.runtime.sims["hold"] = cls
    with TestClient(app) as c:
        listed = {s["id"]: s for s in c.get("/api/sims").json()}["hold"]
        assert list(listed["commands"]) == ["evaluate", "kick"]
        assert listed["commands"]["kick"]["returns_state"] is True
        assert listed["evaluate"]["label"] == "Run 50 episodes"
        assert listed["labels"] == {"expert": "Expert", "fit": "Fitted gain"}
        assert listed["state"]["properties"]["x"]["description"] == "offset from the line (m)"
        with c.websocket_connect("/ws/sims/hold") as ws:
            ready = recv(ws)
            while ready["type"] == "progress":
                ready = recv(ws)
            assert ready["type"] == "ready" and ready["manifest"] == listed
            ws.send_json({"type": "reset", "seed": 2, "params": {"method": "expert"}})
            cls.State.model_validate(recv(ws)["state"])
            ws.send_json({"type": "command", "name": "kick"})
            assert recv(ws)["data"] == {"x": 1.0}
            assert recv(ws)["state"]["x"] == 1.0
            ws.send_json({"type": "command", "name": "evaluate", "args": {"episodes": 20}})
            msg = recv(ws)
            while msg["type"] == "progress":
                msg = recv(ws)
            methods = msg["data"]["methods"]
            # the fitted gain is the expert's: least squares on noise-free demonstrations
            assert methods["fit"] == pytest.approx(methods["expert"], abs=1e-6)
            ws.send_json({"type": "set", "params": {"noise": 2}})
            assert recv(ws)["code"] == "bad_params"
