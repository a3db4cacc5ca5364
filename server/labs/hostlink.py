"""The pipe between the app process and its grading process: length-prefixed msgpack.

Each message is a dict with its kind in ``"t"``, written as a 4-byte big-endian length and
the msgpack encoding (msgspec) of the dict; a graded result travels as its JSON bytes, which
are the 201's body as they are.

App → grading process: ``grade`` (``id``, ``lab``, ``code``, ``seed``, ``submission_id``,
``student_id``), ``stop``.
Grading process → app: ``ready`` and ``status`` (its pid, the grader's status and zygote
info; sent again whenever they change), ``done`` (``id``, ``result``: the LabResult's JSON),
``unavailable`` (``id``, ``message``: the sandbox failed under the submission, twice),
``failed`` (``id``, ``message``: the grading process could not grade it, e.g. an unknown lab).
"""
from __future__ import annotations

import socket
import struct
from collections.abc import Iterator
from typing import Any

import msgspec

HEADER = struct.Struct(">I")
#: the largest message either side accepts (code is at most 64 KiB, a result a few KiB)
MAX_MESSAGE = 16 * 1024 * 1024


def _plain(obj: Any) -> Any:
    if hasattr(obj, "tolist"):       # numpy arrays and scalars
        return obj.tolist()
    return str(obj)


_encoder = msgspec.msgpack.Encoder(enc_hook=_plain)
_decoder = msgspec.msgpack.Decoder()


def pack(msg: dict) -> bytes:
    body = _encoder.encode(msg)
    return HEADER.pack(len(body)) + body


def _read_exactly(sock: socket.socket, n: int) -> bytes | None:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(min(n - len(buf), 1 << 20))
        if not chunk:
            return None
        buf += chunk
    return bytes(buf)


def read_messages(sock: socket.socket) -> Iterator[dict]:
    """Messages from a blocking socket until it closes, fails or sends something that is not
    a message (then the iterator just stops)."""
    while True:
        try:
            head = _read_exactly(sock, HEADER.size)
            if head is None:
                return
            (size,) = HEADER.unpack(head)
            if size > MAX_MESSAGE:
                return
            body = _read_exactly(sock, size)
            if body is None:
                return
            msg = _decoder.decode(body)
        except (OSError, msgspec.DecodeError):
            return
        if isinstance(msg, dict):
            yield msg
