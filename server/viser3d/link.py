"""The pipe between the app process and its 3-D scene process: length-prefixed msgpack.

Each message is a dict with its kind in ``"t"``, sent as a 4-byte big-endian length and the
msgpack encoding (msgspec) of the dict. Sim states are JSON-ready dicts, so they encode as
they are (a stray numpy scalar or array is turned into a Python number or list).

App → scene process: ``scene`` (a room's static scene and seed: opens it, or starts a new
episode), ``frame`` (the latest state, and for the wind sim the history samples since the
last one), ``params``, ``phase``, ``close``, ``stats`` (asks for a ``stats`` answer), ``stop``.
Scene process → app: ``ready`` (its Viser port and host), ``stats``.
"""
from __future__ import annotations

import socket
import struct
from collections.abc import Iterator
from typing import Any

import msgspec

HEADER = struct.Struct(">I")
#: the largest message either side accepts (a bench scene is a few tens of kB)
MAX_MESSAGE = 32 * 1024 * 1024


class LinkClosed(EOFError):
    """The other side closed the pipe (or sent something that is not a message)."""


def _plain(obj: Any) -> Any:
    if hasattr(obj, "tolist"):       # numpy arrays and scalars
        return obj.tolist()
    raise TypeError(f"cannot send a {type(obj).__name__} to the 3-D scene process")


_encoder = msgspec.msgpack.Encoder(enc_hook=_plain)
_decoder = msgspec.msgpack.Decoder()


def pack(msg: dict) -> bytes:
    """One message, ready to write (several may be joined and written at once)."""
    body = _encoder.encode(msg)
    return HEADER.pack(len(body)) + body


def _read_exactly(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(min(n - len(buf), 1 << 20))
        if not chunk:
            raise LinkClosed("the other side closed the pipe")
        buf += chunk
    return bytes(buf)


def read_messages(sock: socket.socket) -> Iterator[dict]:
    """Messages from a blocking socket until it closes (then ``LinkClosed`` ends the loop
    quietly: the iterator just stops)."""
    while True:
        try:
            (size,) = HEADER.unpack(_read_exactly(sock, HEADER.size))
            if size > MAX_MESSAGE:
                raise LinkClosed(f"a message of {size} bytes is over the limit")
            msg = _decoder.decode(_read_exactly(sock, size))
        except (LinkClosed, OSError, msgspec.DecodeError):
            return
        if isinstance(msg, dict):
            yield msg
