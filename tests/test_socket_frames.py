"""A frame written straight to uvicorn's transport (``server.sender.FrameWriter``) is the very
bytes uvicorn's own send writes, and anything in the way sends it the usual way."""
from __future__ import annotations

import asyncio

import pytest
from starlette.websockets import WebSocket, WebSocketState
from uvicorn.config import Config
from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol
from uvicorn.server import ServerState
from websockets.protocol import State

from server.sender import FrameWriter, Sender


class Wire:
    """A transport that keeps what is written."""

    def __init__(self) -> None:
        self.out: list[bytes] = []
        self.closing = False

    def write(self, data: bytes) -> None:
        self.out.append(bytes(data))

    def is_closing(self) -> bool:
        return self.closing

    def get_extra_info(self, *_a, **_k):
        return None


def connection(loop) -> tuple[WebSocketsSansIOProtocol, WebSocket, Wire]:
    async def app(scope, receive, send):
        pass
    config = Config(app, ws_per_message_deflate=False)
    config.load()
    p = WebSocketsSansIOProtocol(config, ServerState(), {}, _loop=loop)
    wire = Wire()
    p.transport = wire   # type: ignore[assignment]
    p.handshake_complete = True
    p.conn.state = State.OPEN
    ws = WebSocket({"type": "websocket", "headers": [], "path": "/", "query_string": b""},
                   p.receive, p.send)
    ws.application_state = WebSocketState.CONNECTED
    return p, ws, wire


@pytest.mark.parametrize("size", [0, 5, 125, 126, 300, 65535, 65536, 70000])
def test_a_frame_written_straight_is_the_bytes_uvicorn_writes(size):
    async def main():
        p, ws, wire = connection(asyncio.get_running_loop())
        text = ("é" + "x" * size)[:size] if size else ""
        await ws.send_text(text)                     # uvicorn's own way
        theirs = b"".join(wire.out)
        wire.out.clear()
        writer = FrameWriter.for_socket(ws)
        assert writer is not None and writer.write(text)
        assert b"".join(wire.out) == theirs
    asyncio.run(main())


def test_anything_in_the_way_sends_the_usual_way():
    async def main():
        p, ws, wire = connection(asyncio.get_running_loop())
        writer = FrameWriter.for_socket(ws)
        assert writer is not None
        p.writable.clear()                           # the transport stopped taking bytes
        assert not writer.write("a")
        p.writable.set()
        wire.closing = True
        assert not writer.write("b")
        wire.closing = False
        p.close_sent = True
        assert not writer.write("c")
        p.close_sent = False
        p.conn.state = State.CLOSING
        assert not writer.write("d")
        assert wire.out == []
        p.conn.state = State.OPEN
        assert writer.write("e") and wire.out
    asyncio.run(main())


def test_a_sender_waits_where_the_transport_does_and_then_writes_in_order():
    async def main():
        p, ws, wire = connection(asyncio.get_running_loop())
        sender = Sender(ws, timeout=10)
        assert sender.send_nowait("1") is None       # written on the caller's turn
        p.writable.clear()
        waiting = sender.send_nowait("2")
        assert waiting is not None and sender.busy
        p.writable.set()
        assert sender.send_nowait("3") is not None   # queued behind the waiting one
        await asyncio.sleep(0.01)
        assert not sender.busy
        texts = [chunk[2:].decode() for chunk in wire.out]
        assert texts == ["1", "2", "3"]
    asyncio.run(main())


def test_a_socket_not_served_by_uvicorn_has_no_writer():
    async def send(message):
        pass

    async def receive():
        return {}
    ws = WebSocket({"type": "websocket", "headers": [], "path": "/", "query_string": b""},
                   receive, send)
    assert FrameWriter.for_socket(ws) is None
    assert FrameWriter.for_socket(object()) is None
