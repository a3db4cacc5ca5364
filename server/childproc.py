"""What the app's helper processes (the grading process, the 3-D scene process) share: the
bare environment they are started with, and the pipe they talk over.

Each is spawned and exec'd (``subprocess``, never a fork of the threaded app) with
:func:`child_env` — the interpreter's search path, the locale, one BLAS thread, and nothing
else: no token, key or database address of the app's reaches it.

The pipe (:class:`Pipe`) carries dicts, each written as a 4-byte big-endian length and the
msgpack encoding (msgspec) of the dict; each side's module lists its message kinds.
"""
from __future__ import annotations

import os
import socket
import struct
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgspec

#: the environment variables a helper process keeps (nothing secret)
KEPT_ENV = ("PATH", "LANG", "LC_ALL", "LC_CTYPE", "TMPDIR", "HOME")
#: the directory that holds the ``server`` package (a helper imports it from there)
PACKAGE_ROOT = Path(__file__).resolve().parents[1]
HEADER = struct.Struct(">I")


def child_env() -> dict[str, str]:
    """The whole environment of a helper process."""
    env = {k: os.environ[k] for k in KEPT_ENV if k in os.environ}
    path = os.environ.get("PYTHONPATH")
    env["PYTHONPATH"] = os.pathsep.join([str(PACKAGE_ROOT), *([path] if path else [])])
    env.update({v: "1" for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")})
    return env


class Spawned:
    """A running helper process: its ``Popen`` and the pipe's two views (``writer``: timed
    writes; ``reader``: blocking reads)."""
    popen: subprocess.Popen
    writer: socket.socket
    reader: socket.socket

    def kill(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()

    def close(self) -> None:
        for sock in (self.writer, self.reader):
            try:
                sock.close()
            except OSError:
                pass


class LinkClosed(EOFError):
    """The other side closed the pipe (or sent something that is not a message)."""


class Pipe:
    """Length-prefixed msgpack: ``pack`` a message to write, ``read_messages`` from a blocking
    socket. ``enc_hook`` turns what msgpack cannot encode (numpy values) into what it can;
    a message over ``max_message`` bytes ends the reading."""

    def __init__(self, max_message: int, enc_hook: Callable[[Any], Any]):
        self.max_message = max_message
        self._encoder = msgspec.msgpack.Encoder(enc_hook=enc_hook)
        self._decoder = msgspec.msgpack.Decoder()

    def pack(self, msg: dict) -> bytes:
        """One message, ready to write (several may be joined and written at once)."""
        body = self._encoder.encode(msg)
        return HEADER.pack(len(body)) + body

    def read_messages(self, sock: socket.socket) -> Iterator[dict]:
        """Messages until the socket closes, fails or sends something that is not a message
        (then the iterator just stops)."""
        while True:
            try:
                (size,) = HEADER.unpack(_read_exactly(sock, HEADER.size))
                if size > self.max_message:
                    raise LinkClosed(f"a message of {size} bytes is over the limit")
                msg = self._decoder.decode(_read_exactly(sock, size))
            except (LinkClosed, OSError, msgspec.DecodeError):
                return
            if isinstance(msg, dict):
                yield msg


def _read_exactly(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(min(n - len(buf), 1 << 20))
        if not chunk:
            raise LinkClosed("the other side closed the pipe")
        buf += chunk
    return bytes(buf)
