"""The frame path's two parts: ``Sender.send_nowait`` (a send written on the caller's turn,
or finished by a task when the transport has to wait) and the loop's ``Pacer``."""
from __future__ import annotations

import asyncio

import pytest
from starlette.websockets import WebSocketState

from server.pacer import Pacer
from server.sender import Sender, SlowClient


class Transport:
    """A WebSocket whose transport takes bytes while ``open`` is set."""

    def __init__(self) -> None:
        self.application_state = WebSocketState.CONNECTED
        self.open = asyncio.Event()
        self.open.set()
        self.sent: list[str] = []

    async def send_text(self, text: str) -> None:
        await self.open.wait()
        self.sent.append(text)


def run(coro):
    return asyncio.run(coro)


def test_a_send_the_transport_takes_is_written_on_the_callers_turn():
    async def main():
        ws = Transport()
        sender = Sender(ws, timeout=10)  # type: ignore[arg-type]
        assert sender.send_nowait("a") is None
        assert ws.sent == ["a"] and not sender.busy
    run(main())


def test_sends_that_must_wait_finish_in_order_behind_the_waiting_one():
    async def main():
        ws = Transport()
        sender = Sender(ws, timeout=10)  # type: ignore[arg-type]
        ws.open.clear()
        first = sender.send_nowait("1")
        assert first is not None and sender.busy
        second = sender.send_nowait("2")
        third = asyncio.ensure_future(sender.send("3"))
        await asyncio.sleep(0.01)
        assert ws.sent == []
        ws.open.set()
        await asyncio.gather(first, second, third)
        assert ws.sent == ["1", "2", "3"] and not sender.busy
        assert sender.send_nowait("4") is None and ws.sent[-1] == "4"
    run(main())


def test_a_waiting_send_cancelled_is_not_written_and_frees_the_queue():
    async def main():
        ws = Transport()
        sender = Sender(ws, timeout=10)  # type: ignore[arg-type]
        ws.open.clear()
        task = sender.send_nowait("lost")
        assert task is not None
        await asyncio.sleep(0)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert not sender.busy
        ws.open.set()
        assert sender.send_nowait("next") is None and ws.sent == ["next"]
    run(main())


def test_a_send_stuck_past_the_bound_fails_as_slow_client():
    async def main():
        ws = Transport()
        sender = Sender(ws, timeout=0.05)  # type: ignore[arg-type]
        watchdog = asyncio.ensure_future(sender.watch())
        ws.open.clear()
        task = sender.send_nowait("never taken")
        assert task is not None
        with pytest.raises(SlowClient):
            await asyncio.wait_for(task, 5)
        watchdog.cancel()
        assert ws.sent == []
    run(main())


def test_a_closed_socket_takes_nothing_and_raises_nothing():
    async def main():
        ws = Transport()
        ws.application_state = WebSocketState.DISCONNECTED
        assert Sender(ws, 10).send_nowait("x") is None  # type: ignore[arg-type]
        assert ws.sent == []
    run(main())


class Ticking:
    """A paced session that asks for ``n`` ticks, each due at once; ``fail`` raises in tick 2."""

    def __init__(self, n: int, fail: bool = False) -> None:
        self.n, self.fail, self.ticks = n, fail, 0

    def _tick(self, now: float) -> float | None:
        self.ticks += 1
        if self.fail and self.ticks == 2:
            raise RuntimeError("a broken step")
        return now if self.ticks < self.n else None


async def settle(pacer: Pacer) -> None:
    for _ in range(200):
        await asyncio.sleep(0)
        if pacer._task is None or pacer._task.done():
            return


def test_the_pacer_ticks_each_session_until_it_stops_and_a_failing_one_alone_stops():
    async def main():
        pacer = Pacer(asyncio.get_running_loop())
        sessions = [Ticking(5), Ticking(3), Ticking(9, fail=True)]
        now = pacer.loop.time()
        for s in sessions:
            pacer.add(s, now)
        await settle(pacer)
        assert [s.ticks for s in sessions] == [5, 3, 2]
        assert not any(s in pacer for s in sessions)
    run(main())


def test_a_removed_session_is_not_ticked_and_one_added_again_ticks_once_per_turn():
    async def main():
        pacer = Pacer(asyncio.get_running_loop())
        gone, back = Ticking(5), Ticking(2)
        now = pacer.loop.time()
        pacer.add(gone, now + 0.05)
        pacer.add(back, now + 0.05)
        pacer.remove(gone)
        pacer.add(back, now)          # re-added: only the newer entry counts
        await settle(pacer)
        assert gone.ticks == 0 and back.ticks == 2
    run(main())


def test_a_session_added_while_the_pacer_sleeps_wakes_it_when_due_sooner():
    async def main():
        pacer = Pacer(asyncio.get_running_loop())
        late, soon = Ticking(1), Ticking(1)
        now = pacer.loop.time()
        pacer.add(late, now + 30)     # the pacer goes to sleep for 30 s
        await asyncio.sleep(0)
        pacer.add(soon, now)
        for _ in range(50):
            await asyncio.sleep(0)
        assert soon.ticks == 1 and late.ticks == 0
        pacer.remove(late)
        pacer._task.cancel()
    run(main())


def test_run_now_answers_on_the_callers_turn_what_never_waits_and_finishes_the_rest():
    from server.sender import run_now

    async def at_once():
        return 7

    async def later(gate: asyncio.Event):
        await gate.wait()
        return 8

    async def broken():
        raise ValueError("no models")

    async def main():
        now = run_now(at_once())
        assert now.done() and now.result() == 7
        gate = asyncio.Event()
        waiting = run_now(later(gate))
        assert not waiting.done()
        gate.set()
        assert await waiting == 8
        with pytest.raises(ValueError, match="no models"):
            run_now(broken())
    run(main())
