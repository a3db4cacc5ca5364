"""One socket's sends: in order, bounded in time without a timer per send, and written on the
caller's own turn when they can be.

A client that stops reading fills its socket; the transport then stops taking bytes and a
send waits. The server must not buffer without bound, so a send that has waited over the
bound raises ``SlowClient`` and the session ends. The check is a watchdog task per socket,
waking a few times per bound, not ``asyncio.timeout`` around each send: under a class that
is 6000 sends a second, and a send is otherwise little more than the transport's write.

``send_nowait`` is the frame path (``server.pacer``): the send runs on the caller's turn,
with no task and no trip through the event loop, which is all it needs while the transport
takes bytes; only a send that has to wait becomes a task, finishing where it stopped.

Under uvicorn a text frame is written straight to the connection's transport when nothing
stands in its way (``FrameWriter``): the connection open, no close sent, no extension, the
transport taking bytes. That is the bytes uvicorn's own send would write, without Starlette's
and uvicorn's layers of coroutines and websockets' frame object (≈ 5 µs of a frame's CPU).
Anything else — a transport that stopped taking bytes included — goes the usual way, which
waits where it has to (and so is watched) and raises where it has to.
"""
from __future__ import annotations

import asyncio
import struct
import time
from typing import Any, Awaitable, Coroutine

from starlette.websockets import WebSocket, WebSocketState
from websockets.protocol import State

#: how often the watchdog looks for a stuck send, as a fraction of the bound
WATCH_FRACTION = 0.25


class SlowClient(Exception):
    """The client did not take a message within the bound."""


def run_now(coro: Awaitable[Any]) -> asyncio.Future:
    """Run ``coro`` on the caller's turn as far as it goes without waiting: a future done
    already when it never had to wait (no task, no turn of the loop), else a task finishing
    it from where it stopped."""
    if not isinstance(coro, Coroutine):
        return asyncio.ensure_future(coro)
    try:
        awaiting = coro.send(None)
    except StopIteration as e:
        fut = asyncio.get_running_loop().create_future()
        fut.set_result(e.value)
        return fut
    return asyncio.ensure_future(_resumed(coro, awaiting))


async def _resumed(coro: Coroutine[Any, Any, Any], awaiting: Any) -> Any:
    """Finish a coroutine started by hand (``coro.send(None)``) that stopped on ``awaiting``
    (what it yielded: a future, or None for a bare yield) — a task's steps, taken over."""
    while True:
        error: BaseException | None = None
        try:
            if awaiting is None:
                await asyncio.sleep(0)
            else:   # taken over from the step that saw it, as a task's step takes it
                awaiting._asyncio_future_blocking = False
                await awaiting
        except BaseException as e:   # its outcome (or this task's cancellation) goes in
            error = e
        try:
            awaiting = coro.send(None) if error is None else coro.throw(error)
        except StopIteration as e:
            return e.value


_UVICORN_WS = "uvicorn.protocols.websockets.websockets_sansio_impl"
_PROTOCOL_PARTS = ("conn", "transport", "writable", "close_sent", "disconnected",
                   "handshake_complete", "initial_response")


class FrameWriter:
    """Writes a server's text frame straight to uvicorn's transport under a Starlette
    ``WebSocket`` (``for_socket``: None when the socket is not served so)."""

    def __init__(self, protocol: Any):
        self.protocol = protocol

    @classmethod
    def for_socket(cls, ws: Any) -> FrameWriter | None:
        protocol = getattr(getattr(ws, "_send", None), "__self__", None)
        if type(protocol).__module__ != _UVICORN_WS \
                or not all(hasattr(protocol, n) for n in _PROTOCOL_PARTS):
            return None
        return cls(protocol)

    def write(self, text: str) -> bool:
        """Write ``text`` as one unmasked text frame if nothing stands in the way: True once
        written, False to send it the usual way."""
        p = self.protocol
        conn, transport = p.conn, p.transport
        if (p.close_sent or p.disconnected or not p.handshake_complete
                or p.initial_response is not None or not p.writable.is_set()
                or conn.state is not State.OPEN or conn.extensions
                or conn.expect_continuation_frame or transport.is_closing()):
            return False
        data = text.encode()
        n = len(data)
        if n < 126:
            head = bytes((0x81, n))
        elif n < 65536:
            head = struct.pack("!BBH", 0x81, 126, n)
        else:
            head = struct.pack("!BBQ", 0x81, 127, n)
        transport.write(head + data)
        return True


class Sender:
    """Sends text frames on ``ws`` one at a time, in order; ``watch()`` (run as a task beside
    the session) cancels a send stuck for over ``timeout`` seconds, which then raises
    ``SlowClient`` where it was awaited."""

    def __init__(self, ws: WebSocket, timeout: float):
        self.ws = ws
        self.timeout = timeout
        #: done once the last send queued so far has gone (None: nothing queued)
        self._tail: asyncio.Future | None = None
        # the send under way: since when (monotonic s) and in which task
        self._since: float | None = None
        self._task: asyncio.Task | None = None
        self._stuck = False
        self._writer = FrameWriter.for_socket(ws)

    @property
    def busy(self) -> bool:
        """A send is queued or waiting for the transport."""
        return self._tail is not None

    async def send(self, text: str) -> None:
        prev, mine = self._tail, asyncio.get_running_loop().create_future()
        self._tail = mine
        try:
            if prev is not None and not prev.done():
                await asyncio.wait({prev})          # never cancels the send before it
            if self.ws.application_state == WebSocketState.CONNECTED and not (
                    self._writer is not None and self._writer.write(text)):
                await self._watched(self.ws.send_text(text))
        finally:
            self._release(mine)

    def send_nowait(self, text: str) -> asyncio.Task | None:
        """Send ``text`` now, on the caller's turn: None once it is written (or the socket is
        closed). A send that must wait — for the transport, or for sends queued before it —
        goes on as the returned task; its exception (``SlowClient``, a disconnect) is the
        caller's to collect."""
        if self._tail is not None:
            return asyncio.ensure_future(self.send(text))
        if self.ws.application_state != WebSocketState.CONNECTED or (
                self._writer is not None and self._writer.write(text)):
            return None
        coro = self.ws.send_text(text)
        try:
            awaiting = coro.send(None)
        except StopIteration:
            return None
        mine = self._tail = asyncio.get_running_loop().create_future()
        return asyncio.ensure_future(self._finish(coro, awaiting, mine))

    async def _finish(self, coro: Coroutine[Any, Any, Any], awaiting: Any,
                      mine: asyncio.Future) -> None:
        try:
            await self._watched(_resumed(coro, awaiting))
        finally:
            self._release(mine)

    def _release(self, mine: asyncio.Future) -> None:
        if not mine.done():
            mine.set_result(None)
        if self._tail is mine:
            self._tail = None

    async def _watched(self, send: Coroutine[Any, Any, Any]) -> None:
        self._since, self._task = time.monotonic(), asyncio.current_task()
        try:
            await send
        except asyncio.CancelledError:
            if not self._stuck:
                raise
            self._stuck = False
            task = asyncio.current_task()
            if task is not None:
                task.uncancel()      # this cancellation was ours: it ends as SlowClient
            raise SlowClient(f"no message taken for {self.timeout:g} s") from None
        finally:
            self._since = self._task = None

    async def watch(self) -> None:
        every = max(0.01, self.timeout * WATCH_FRACTION)
        while True:
            await asyncio.sleep(every)
            since, task = self._since, self._task
            if since is not None and task is not None and not self._stuck \
                    and time.monotonic() - since > self.timeout:
                self._stuck = True
                task.cancel()
