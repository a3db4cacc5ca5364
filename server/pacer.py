"""One tick task per event loop that steps every running session due at that tick.

A class is 200 sessions at 30 fps: with a task and a sleep per session that is 6000 timer
entries, task wake-ups and context switches a second, each costing about as much as the
frame it paces. Here each running session is an entry in one heap, due at its next frame;
the tick task sleeps until the earliest, then steps every session due by then (and within
``BATCH_S`` of it, so sessions started together share their wake-ups) on its own turn.
A session's ``_tick()`` steps the sim and sends the frame without waiting
(``Sender.send_nowait``) and returns when it is next due, or None when it stopped.

``starts()`` is the loop's turnstile for new sockets: a class connecting at once would else
run a hundred sockets' starts (accept, models, first reset, ``ready``) in one turn of the
loop, and the ``run`` of a session already open would wait behind all of them.
"""
from __future__ import annotations

import asyncio
import collections
import heapq
import itertools
import logging
import time
from typing import Any, Callable, Protocol, TypeVar

log = logging.getLogger("lecture.pacer")

#: sessions due within this many seconds of the earliest are stepped in the same turn
BATCH_S = 0.002
#: at most this many sessions stepped in one turn before the loop gets its own turn back
#: (other sockets' messages wait no longer than that batch behind a tick)
TURN = 64
#: new sockets let through their start per turn of the loop (``starts()``): at most this
#: many, and only those starting within this many seconds of the turn's first
STARTS_PER_TURN = 32
STARTS_BUDGET_S = 0.015


class Paced(Protocol):
    def _tick(self, now: float) -> float | None: ...


class Pacer:
    """The tick task of one event loop (``pacer()`` gives the running loop's)."""

    def __init__(self, loop: asyncio.AbstractEventLoop):
        self.loop = loop
        self._heap: list[tuple[float, int, int, Any]] = []   # (due, order, ticket, session)
        self._tickets: dict[int, int] = {}   # id(session) → its live ticket
        self._order = itertools.count()
        self._task: asyncio.Task | None = None
        self._wake: asyncio.Future | None = None   # set to wake the task before its time
        self._until = float("inf")                 # when the sleeping task wakes by itself

    def add(self, session: Paced, due: float) -> None:
        """Step ``session`` at ``due`` (loop time) and as long as its ``_tick`` asks."""
        ticket = next(self._order)
        self._tickets[id(session)] = ticket
        heapq.heappush(self._heap, (due, ticket, ticket, session))
        if self._task is None or self._task.done():
            self._task = self.loop.create_task(self._run())
        elif due < self._until and self._wake is not None and not self._wake.done():
            self._wake.set_result(None)

    def remove(self, session: Paced) -> None:
        """Stop stepping ``session`` (its heap entry is skipped when it comes up)."""
        self._tickets.pop(id(session), None)

    def __contains__(self, session: Paced) -> bool:
        return id(session) in self._tickets

    async def _run(self) -> None:
        heap, loop = self._heap, self.loop
        while heap:
            due = heap[0][0]
            if due > loop.time():
                await self._sleep(due)
                continue
            now = loop.time()
            horizon = now + BATCH_S
            for _ in range(TURN):
                if not heap or heap[0][0] > horizon:
                    break
                _, _, ticket, session = heapq.heappop(heap)
                if self._tickets.get(id(session)) != ticket:
                    continue                      # removed, or added again since
                try:
                    nxt = session._tick(now)
                except Exception:
                    log.exception("a paced session failed in its step; it stops")
                    nxt = None
                if nxt is None:
                    if self._tickets.get(id(session)) == ticket:
                        del self._tickets[id(session)]
                elif self._tickets.get(id(session)) == ticket:
                    heapq.heappush(heap, (nxt, next(self._order), ticket, session))
            await asyncio.sleep(0)               # the loop's turn: sockets, other tasks

    async def _sleep(self, until: float) -> None:
        wake = self._wake = self.loop.create_future()
        self._until = until
        timer = self.loop.call_at(until, _resolve, wake)
        try:
            await wake
        finally:
            timer.cancel()
            self._wake, self._until = None, float("inf")


def _resolve(fut: asyncio.Future) -> None:
    if not fut.done():
        fut.set_result(None)


_T = TypeVar("_T")


def _of_running_loop(held: dict[asyncio.AbstractEventLoop, _T],
                     make: Callable[[asyncio.AbstractEventLoop], _T]) -> _T:
    """The running loop's entry of ``held``, made on first use (one per loop: tests run
    several loops in one process; entries of closed loops are dropped then)."""
    loop = asyncio.get_running_loop()
    mine = held.get(loop)
    if mine is None:
        for old in [lp for lp in held if lp.is_closed()]:
            del held[old]
        mine = held[loop] = make(loop)
    return mine


_pacers: dict[asyncio.AbstractEventLoop, Pacer] = {}


def pacer() -> Pacer:
    """The running loop's pacer."""
    return _of_running_loop(_pacers, Pacer)


class Turnstile:
    """Lets callers through first come first served, each turn of the loop as many as start
    within ``budget`` seconds of the turn's first (at most ``per_turn``): ``enter()`` is None
    to go on now, else a future done when the caller may try again (then ``enter(True)``:
    it goes before anyone still waiting, or waits at their head for the next turn).

    A start runs on the caller's turn right after ``enter()``, so the time since the turn's
    first start is what the starts let through have taken of it: light ones go by the dozen,
    heavy ones (a sim whose reset takes milliseconds) a few per turn."""

    def __init__(self, loop: asyncio.AbstractEventLoop, per_turn: int | None = None,
                 budget: float | None = None, clock=time.perf_counter):
        self.loop = loop
        self.per_turn = STARTS_PER_TURN if per_turn is None else per_turn
        self.budget = STARTS_BUDGET_S if budget is None else budget
        self.clock = clock
        self._left = self.per_turn               # still to let through on this turn
        self._opened: float | None = None        # when this turn's first went through
        self._waiting: collections.deque[asyncio.Future] = collections.deque()
        self._turning = False                    # a _turn is due at the loop's next turn
        self._again = 0                          # woken ones waiting again, at the head

    def enter(self, woken: bool = False) -> asyncio.Future | None:
        if (woken or not self._waiting) and self._left > 0:
            now = self.clock()
            if self._opened is None:
                self._opened = now
            if now - self._opened <= self.budget:
                self._left -= 1
                self._next_turn()
                return None
        fut = self.loop.create_future()
        if woken:    # before those still waiting, behind those woken with it
            self._waiting.insert(self._again, fut)
            self._again += 1
        else:
            self._waiting.append(fut)
        self._next_turn()
        return fut

    def _next_turn(self) -> None:
        if not self._turning:
            self._turning = True
            self.loop.call_soon(self._turn)

    def _turn(self) -> None:
        self._turning = False
        self._left, self._opened, self._again = self.per_turn, None, 0
        woken = 0
        while woken < self.per_turn and self._waiting:
            fut = self._waiting.popleft()
            if not fut.done():                   # a waiter cancelled meanwhile is skipped
                fut.set_result(None)
                woken += 1
        if self._waiting or woken:
            self._next_turn()


async def start_turn() -> None:
    """Wait for this caller's place in the running loop's turnstile (``starts()``)."""
    gate = starts()
    turn = gate.enter()
    while turn is not None:
        await turn
        turn = gate.enter(woken=True)


_turnstiles: dict[asyncio.AbstractEventLoop, Turnstile] = {}


def starts() -> Turnstile:
    """The running loop's turnstile for new sockets' starts."""
    return _of_running_loop(_turnstiles, Turnstile)
