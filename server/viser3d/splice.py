"""The websocket between a 3-D page and Viser, spliced with as little work as the app can do.

Upstream (the app → Viser in the scene process) is a plain WebSocket client of our own: the
handshake with the page's subprotocol, then frames read in chunks. Viser's frames to the page
are already what the page must receive (server frames are unmasked), so when the app's server
lets us reach the page's transport (``PageSecurity`` finds uvicorn's and puts it in the scope
under ``TRANSPORT``) they are written to it as they came, whole frames only, never parsed
beyond their headers nor re-encoded; otherwise each message is sent with ``send_bytes``. The
page's messages, few and small (camera moves, GUI input), are masked and written upstream.
Viser's pings are answered here; a page that reads nothing stops the reading from Viser
(backpressure) instead of buffering without bound.
"""
from __future__ import annotations

import asyncio
import base64
import hashlib
import os
from collections.abc import Awaitable, Callable
from typing import Any

from websockets.frames import Frame, Opcode

#: the scope key under which ``PageSecurity`` leaves the page connection's transport
TRANSPORT = "lecture.viser.transport"
#: bytes waiting for the page above which reading from Viser pauses
PAGE_BUFFER_LIMIT = 4 * 1024 * 1024
_GUID = b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11"
_DATA = (0x0, 0x1, 0x2)     # continuation, text, binary
_CLOSE, _PING = 0x8, 0x9


class UpstreamRefused(ConnectionError):
    """Viser did not accept the websocket handshake."""


def page_transport(send: Any) -> asyncio.Transport | None:
    """The transport under uvicorn's ASGI ``send`` for a websocket, if that is what it is."""
    protocol = getattr(send, "__self__", None)
    transport = getattr(protocol, "transport", None)
    if not type(protocol).__module__.startswith("uvicorn.protocols.websockets."):
        return None
    # asyncio's or uvloop's (which does not subclass asyncio.Transport)
    needed = ("write", "is_closing", "get_write_buffer_size")
    return transport if all(callable(getattr(transport, n, None)) for n in needed) else None


class Upstream:
    """One websocket to Viser: ``connect``, then ``pump`` frames to the page and ``send``."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                 subprotocol: str | None):
        self.reader, self.writer, self.subprotocol = reader, writer, subprotocol
        self.frames = 0

    @classmethod
    async def connect(cls, port: int, path: str, subprotocols: list[str],
                      timeout: float = 10.0) -> Upstream:
        reader, writer = await asyncio.wait_for(asyncio.open_connection("127.0.0.1", port),
                                                timeout)
        key = base64.b64encode(os.urandom(16))
        lines = [f"GET {path} HTTP/1.1", f"Host: 127.0.0.1:{port}", "Upgrade: websocket",
                 "Connection: Upgrade", f"Sec-WebSocket-Key: {key.decode()}",
                 "Sec-WebSocket-Version: 13"]
        if subprotocols:
            lines.append("Sec-WebSocket-Protocol: " + ", ".join(subprotocols))
        writer.write(("\r\n".join(lines) + "\r\n\r\n").encode())
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), timeout)
        except (asyncio.IncompleteReadError, asyncio.LimitOverrunError) as e:
            writer.close()
            raise UpstreamRefused("Viser closed the handshake") from e
        status, *fields = head.decode("latin-1").split("\r\n")
        headers = {k.strip().lower(): v.strip() for k, _, v in
                   (f.partition(":") for f in fields if f)}
        accept = base64.b64encode(hashlib.sha1(key + _GUID).digest()).decode()
        if status.split(" ")[1:2] != ["101"] or headers.get("sec-websocket-accept") != accept:
            writer.close()
            raise UpstreamRefused(f"Viser answered {status!r}")
        return cls(reader, writer, headers.get("sec-websocket-protocol"))

    async def send(self, data: bytes, text: bool = False) -> None:
        self.writer.write(Frame(Opcode.TEXT if text else Opcode.BINARY, data).serialize(mask=True))
        await self.writer.drain()

    async def pump(self, transport: asyncio.Transport | None,
                   send_bytes: Callable[[bytes], Awaitable[None]]) -> int | None:
        """Viser's frames to the page until Viser closes; returns its close code (None if
        the connection just ended)."""
        buf = bytearray()
        while True:
            chunk = await self.reader.read(1 << 16)
            if not chunk:
                return None
            buf += chunk
            whole: list[bytes] = []
            while (frame := _frame_at(buf)) is not None:
                opcode, start, end = frame
                if opcode in _DATA:
                    if transport is not None:
                        whole.append(bytes(buf[:end]))
                    elif opcode == 0x0 or not buf[0] & 0x80:   # Viser sends no fragments
                        raise ConnectionError("a fragmented message from Viser")
                    else:
                        await send_bytes(bytes(buf[start:end]))
                    self.frames += 1
                elif opcode == _PING:
                    self.writer.write(Frame(Opcode.PONG, bytes(buf[start:end])).serialize(mask=True))
                elif opcode == _CLOSE:
                    if whole and transport is not None and not transport.is_closing():
                        transport.write(b"".join(whole))
                    body = bytes(buf[start:end])
                    return int.from_bytes(body[:2], "big") if len(body) >= 2 else 1005
                del buf[:end]
            if whole and transport is not None:
                if transport.is_closing():
                    return None
                transport.write(b"".join(whole))
                while transport.get_write_buffer_size() > PAGE_BUFFER_LIMIT:
                    if transport.is_closing():
                        return None
                    await asyncio.sleep(0.02)     # the page reads slowly: so do we

    async def close(self) -> None:
        try:
            self.writer.write(Frame(Opcode.CLOSE, (1000).to_bytes(2, "big")).serialize(mask=True))
            self.writer.close()
            await asyncio.wait_for(self.writer.wait_closed(), 2.0)
        except (OSError, TimeoutError, ConnectionError):
            pass


def _frame_at(buf: bytearray) -> tuple[int, int, int] | None:
    """(opcode, payload start, frame end) of the whole frame at the start of ``buf``, or None
    while it is incomplete. Frames from a server are unmasked."""
    if len(buf) < 2:
        return None
    opcode, size, start = buf[0] & 0x0F, buf[1] & 0x7F, 2
    if buf[1] & 0x80:
        raise ConnectionError("a masked frame from Viser")
    if size == 126:
        if len(buf) < 4:
            return None
        size, start = int.from_bytes(buf[2:4], "big"), 4
    elif size == 127:
        if len(buf) < 10:
            return None
        size, start = int.from_bytes(buf[2:10], "big"), 10
    end = start + size
    return (opcode, start, end) if len(buf) >= end else None
