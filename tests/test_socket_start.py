"""A sim socket's start: answered straight from the security middleware (no route matching, no
parameter solving), with the router's path and query semantics, and a few sockets' starts per
turn of the loop (``server.pacer.Turnstile``)."""
from __future__ import annotations

import asyncio

import pytest
from starlette.websockets import WebSocketDisconnect

from helpers import recv
from server import security
from server.pacer import Turnstile
from server.security import SecurityMiddleware, direct_socket


def test_the_query_is_read_as_the_router_reads_it(ws_client):
    # the last of a repeated name counts; an unknown encoding is refused, as before
    with ws_client.websocket_connect("/ws/sims/counter?frames=full&frames=delta") as ws:
        recv(ws)
        ws.send_json({"type": "reset", "seed": 1})
        recv(ws)
        ws.send_json({"type": "step"})
        second = recv(ws)
    assert second["type"] == "frame" and "state" not in second   # a delta frame
    with ws_client.websocket_connect("/ws/sims/counter?frames=") as ws:
        err = recv(ws)
        assert err["type"] == "error" and err["code"] == "bad_message"
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
    assert closed.value.code == 1008


def test_unknown_sims_and_other_paths_are_refused_as_before(ws_client):
    with ws_client.websocket_connect("/ws/sims/nope") as ws:
        err = recv(ws)
        assert err["code"] == "bad_message" and "nope" in err["message"]
    for path in ("/ws/sims/counter/more", "/ws/sims/", "/ws/simsx/counter"):
        with pytest.raises(WebSocketDisconnect):   # no route: the handshake is refused
            with ws_client.websocket_connect(path) as ws:
                ws.receive_json()


def test_the_security_middleware_answers_a_direct_socket_and_passes_the_rest_on():
    seen: list[tuple[str, object]] = []

    async def inner(scope, receive, send):
        seen.append(("router", scope["path"]))

    async def direct(scope, receive, send):
        seen.append(("direct", scope["path_params"]))

    direct_socket("/ws/test-direct/{name}", direct)
    try:
        mw = SecurityMiddleware(inner)

        def ws(path: str, root: str = "") -> dict:
            return {"type": "websocket", "path": root + path, "root_path": root,
                    "headers": [], "query_string": b""}
        for scope in (ws("/ws/test-direct/a"), ws("/ws/test-direct/b", root="/app"),
                      ws("/ws/test-direct/a/b"), ws("/ws/other"),
                      {"type": "http", "path": "/ws/test-direct/a", "headers": [],
                       "method": "GET"}):
            asyncio.run(mw(scope, None, None))   # type: ignore[arg-type]
    finally:
        del security._DIRECT["/ws/test-direct/"]
    assert seen == [("direct", {"name": "a"}), ("direct", {"name": "b"}),
                    ("router", "/ws/test-direct/a/b"), ("router", "/ws/other"),
                    ("router", "/ws/test-direct/a")]


def test_a_direct_socket_takes_plain_string_parameters_only():
    async def app(scope, receive, send):
        pass
    with pytest.raises(ValueError):
        direct_socket("/ws/test-int/{n:int}", app)
    assert "/ws/test-int/" not in security._DIRECT


def starts_by_turn(gate: Turnstile, n: int, work=None) -> list[tuple[int, int]]:
    """(turn of the loop, caller) in the order ``n`` callers got through ``gate``; ``work(i)``
    runs as each one's start."""
    turns: list[tuple[int, int]] = []
    turn = 0

    async def start(i: int) -> None:
        wait = gate.enter()
        while wait is not None:
            await wait
            wait = gate.enter(woken=True)
        turns.append((turn, i))
        if work is not None:
            work(i)

    async def main() -> None:
        nonlocal turn

        async def clock() -> None:
            nonlocal turn
            while True:
                await asyncio.sleep(0)
                turn += 1
        ticking = asyncio.ensure_future(clock())
        await asyncio.gather(*(start(i) for i in range(n)))
        ticking.cancel()
    gate.loop = asyncio.new_event_loop()
    try:
        gate.loop.run_until_complete(main())
    finally:
        gate.loop.close()
    return turns


def per_turn(turns: list[tuple[int, int]]) -> list[int]:
    counts: dict[int, int] = {}
    for t, _ in turns:
        counts[t] = counts.get(t, 0) + 1
    return [counts[t] for t in sorted(counts)]


def test_the_turnstile_lets_a_few_through_per_turn_first_come_first_served():
    gate = Turnstile(None, per_turn=3, budget=60.0)   # type: ignore[arg-type]
    turns = starts_by_turn(gate, 8)
    assert [i for _, i in turns] == list(range(8))        # in the order they came
    assert per_turn(turns) == [3, 3, 2]


def test_heavy_starts_go_a_few_per_turn_within_the_budget_and_in_order():
    now = [0.0]

    def start_costing_3_ms(_i: int) -> None:
        now[0] += 0.003
    gate = Turnstile(None, per_turn=32, budget=0.008,   # type: ignore[arg-type]
                     clock=lambda: now[0])
    turns = starts_by_turn(gate, 10, start_costing_3_ms)
    assert [i for _, i in turns] == list(range(10))
    # each turn: starts at 0, 3 and 6 ms after its first go; the one at 9 ms waits
    assert per_turn(turns) == [3, 3, 3, 1]


def test_a_waiter_cancelled_in_the_turnstile_gives_its_place_to_the_next():
    async def main():
        gate = Turnstile(asyncio.get_running_loop(), per_turn=1, budget=60.0)
        assert gate.enter() is None
        first, second = gate.enter(), gate.enter()
        assert first is not None and second is not None
        first.cancel()
        await asyncio.wait_for(second, 1.0)
        assert gate.enter(woken=True) is None
        await asyncio.sleep(0)
        await asyncio.sleep(0)
        assert gate.enter() is None                       # refilled once nobody waits
    asyncio.run(main())
