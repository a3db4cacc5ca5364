"""One socket's sends, bounded in time without a timer per send.

A client that stops reading fills its socket; the transport then stops taking bytes and a
send waits. The server must not buffer without bound, so a send that has waited over the
bound raises ``SlowClient`` and the session ends. The check is a watchdog task per socket,
waking a few times per bound, not ``asyncio.timeout`` around each send: under a class that
is 6000 sends a second, and a send is otherwise little more than the transport's write.
"""
from __future__ import annotations

import asyncio
import time

from starlette.websockets import WebSocket, WebSocketState

#: how often the watchdog looks for a stuck send, as a fraction of the bound
WATCH_FRACTION = 0.25


class SlowClient(Exception):
    """The client did not take a message within the bound."""


class Sender:
    """Sends text frames on ``ws`` one at a time; ``watch()`` (run as a task beside the
    session) cancels a send stuck for over ``timeout`` seconds, which then raises
    ``SlowClient`` where it was awaited."""

    def __init__(self, ws: WebSocket, timeout: float):
        self.ws = ws
        self.timeout = timeout
        self._lock = asyncio.Lock()
        # the send under way: since when (monotonic s) and in which task
        self._since: float | None = None
        self._task: asyncio.Task | None = None
        self._stuck = False

    async def send(self, text: str) -> None:
        async with self._lock:
            if self.ws.application_state != WebSocketState.CONNECTED:
                return
            self._since, self._task = time.monotonic(), asyncio.current_task()
            try:
                await self.ws.send_text(text)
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
