"""Property-based fuzzing of every sim's socket (SPEC §5): streams of random and malformed
messages — junk text, JSON of every shape, messages of the right type with wrong fields,
params out of range or of the wrong type, unknown commands and arguments — never raise in
the server, every reply is a documented protocol message (every error one of the documented
codes), the socket stays usable (a reset afterwards gets its frame), and memory stays flat.

``make test`` runs a bounded number of cases per sim; ``LECTURE_FUZZ_EXAMPLES`` raises it
(``make bench`` runs more)."""
from __future__ import annotations

import gc
import json
import os
import time
import tracemalloc

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from websockets.sync.client import connect

import sims
from server import protocol as P
from tests.livesrv import live_app

EXAMPLES = int(os.environ.get("LECTURE_FUZZ_EXAMPLES", "8"))
SIM_IDS = list(sims.SIMS)

json_scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70),
                         st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=20))
json_values = st.recursive(json_scalars, lambda kids: st.one_of(
    st.lists(kids, max_size=4), st.dictionaries(st.text(max_size=8), kids, max_size=4)),
    max_leaves=12)
# numbers JSON cannot carry, as a careless client would still write them
odd_numbers = st.sampled_from(["NaN", "Infinity", "-Infinity", "1e999", "-0", "1e-400"])


def messages(sim_cls) -> st.SearchStrategy[str]:
    """One client text frame: valid, nearly valid or junk."""
    names = list(sim_cls.params)
    param_key = st.one_of(st.sampled_from(names), st.text(max_size=10)) if names else st.text(max_size=10)
    params = st.dictionaries(param_key, json_values, max_size=3)
    # commands: the sim's own with junk arguments (unknown names, so nothing long runs), or
    # made-up names; evaluate only with arguments it must refuse
    command = st.builds(lambda n, a: {"type": "command", "name": n, "args": a},
                        st.one_of(st.sampled_from(sim_cls.command_names()), st.text(max_size=70)),
                        st.dictionaries(st.text(min_size=1, max_size=6).map(lambda s: "zz" + s),
                                        json_values, min_size=1, max_size=2))
    structured = st.one_of(
        st.builds(lambda p, s: {"type": "reset", "params": p, "seed": s}, params,
                  st.one_of(st.none(), st.integers(-5, 2**33), st.text(max_size=3))),
        st.builds(lambda f: {"type": "run", "fps": f},
                  st.one_of(st.floats(-10, 500, allow_nan=False), st.text(max_size=3))),
        st.just({"type": "pause"}), st.just({"type": "step"}),
        st.builds(lambda p: {"type": "set", "params": p}, params),
        command,
        st.dictionaries(st.sampled_from(["type", "params", "name", "args", "fps", "seed"]),
                        json_values, max_size=4),
    ).map(json.dumps)
    junk = st.one_of(
        st.text(max_size=60),
        json_values.map(json.dumps),
        st.builds(lambda n: f'{{"type": "set", "params": {{"{names[0] if names else "x"}": {n}}}}}',
                  odd_numbers),
        st.binary(max_size=40).map(lambda b: b.decode("latin-1")),
    )
    return st.one_of(structured, structured, junk)


def drain(ws, quiet: float = 0.25, limit: float = 20.0) -> list[dict]:
    """Every message until the socket is quiet for ``quiet`` seconds."""
    out, end = [], time.monotonic() + limit
    while time.monotonic() < end:
        try:
            text = ws.recv(timeout=quiet)
        except TimeoutError:
            return out
        out.append(json.loads(text))
    raise AssertionError("the socket never went quiet")


def check_replies(replies: list[dict]) -> None:
    for msg in replies:
        P.server_adapter.validate_python(msg)          # a documented message, field by field
        if msg["type"] == "error":
            assert msg["code"] in P.ERROR_CODES and msg["message"]
            assert msg["code"] not in ("rate_limited", "too_large"), msg


def still_usable(ws) -> None:
    ws.send(json.dumps({"type": "pause"}))
    drain(ws)
    ws.send(json.dumps({"type": "reset", "seed": 7}))
    end = time.monotonic() + 20
    while time.monotonic() < end:
        msg = json.loads(ws.recv(timeout=20))
        if msg["type"] == "frame" and msg["step"] == 0:
            return
        check_replies([msg])
    raise AssertionError("no frame after reset")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with live_app(tmp_path_factory.mktemp("fuzz-data")) as running:
        yield running


@pytest.mark.parametrize("sim_id", SIM_IDS)
def test_random_and_malformed_message_streams_get_documented_replies(server, sim_id):
    app, host, errors = server
    sim_cls = sims.load(sim_id)

    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(st.lists(messages(sim_cls), min_size=1, max_size=12))
    def stream(texts):
        with connect(f"ws://{host}/ws/sims/{sim_id}?frames=delta", max_size=2**22,
                     open_timeout=60) as ws:
            assert json.loads(ws.recv(timeout=180))["type"] == "ready"
            for text in texts:
                ws.send(text)
            check_replies(drain(ws))
            still_usable(ws)

    stream()
    assert errors.texts() == []


def test_memory_stays_flat_over_many_junk_sockets(server):
    app, host, errors = server
    junk = ["{", "[]", '{"type": 3}', '{"type": "set", "params": {"epsilon": "x"}}',
            '{"type": "command", "name": "nope"}', '{"type": "reset", "seed": -1}', "\u0000"]

    def one_round():
        with connect(f"ws://{host}/ws/sims/road?frames=delta", open_timeout=60) as ws:
            ws.recv(timeout=60)
            for text in junk:
                ws.send(text)
            replies = [json.loads(ws.recv(timeout=10)) for _ in junk]
            assert {r["code"] for r in replies} <= {"bad_message", "bad_params", "unknown_command"}

    for _ in range(20):                                  # warm caches and pools
        one_round()
    gc.collect()
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for _ in range(150):
        one_round()
    time.sleep(0.3)
    gc.collect()
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, "filename"))
    assert grown < 1_500_000, f"{grown} bytes kept after 150 junk sockets"
    assert app.state.live_sessions == {}
    assert errors.texts() == []
