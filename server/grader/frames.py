"""Frames over pipes: a 4-byte big-endian length, then that many bytes (see protocol.py for
what the bytes hold). Every read and write may have a deadline; a frame larger than the
reader's cap is refused from its header, before its body is read."""

from __future__ import annotations

import os
import select
import struct
import time

HEADER = struct.Struct(">I")


class ProtocolError(ValueError):
    """A value cannot be encoded, or a frame is malformed."""


class FrameTooLarge(ProtocolError):
    """The encoded value (or announced frame) exceeds the cap."""

    def __init__(self, size: int, cap: int):
        super().__init__(f"{size} bytes, the limit is {cap}")
        self.size = size
        self.cap = cap


def write_frame(fd: int, payload: bytes, deadline: float | None = None) -> None:
    """Write one frame. With a deadline the fd must be non-blocking: a peer that stops
    reading then costs a Timeout, not a thread blocked forever. The write is tried first and
    the poll made only when the pipe is full (one system call in the usual case)."""
    data = HEADER.pack(len(payload)) + payload
    view = memoryview(data)
    while view:
        try:
            n = os.write(fd, view)
        except BlockingIOError:
            if deadline is None:
                continue
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise Timeout() from None
            poller = select.poll()
            poller.register(fd, select.POLLOUT)
            if not poller.poll(max(1, int(remaining * 1000))):
                raise Timeout() from None
            continue
        view = view[n:]


class Timeout(Exception):
    """The deadline passed before a whole frame arrived."""


class Closed(Exception):
    """The peer closed the pipe."""


#: a read that returns less than this while more is awaited is "short": the next read waits
#: a little first (doubling up to BACKOFF_MAX), so a peer trickling a frame a byte at a time
#: costs a bounded number of wake-ups instead of one system call per byte
SHORT_READ = 4096
BACKOFF_START, BACKOFF_MAX = 0.0005, 0.02


def _read_exact(fd: int, n: int, deadline: float | None) -> bytes:
    chunks = []
    backoff = 0.0
    while n:
        if deadline is not None:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise Timeout()
            if backoff:
                time.sleep(min(backoff, remaining))
            poller = select.poll()  # not select.select: server fds can exceed FD_SETSIZE
            poller.register(fd, select.POLLIN)
            if not poller.poll(max(1, int((deadline - time.monotonic()) * 1000))):
                raise Timeout()
        chunk = os.read(fd, min(n, 1 << 20))
        if not chunk:
            raise Closed()
        chunks.append(chunk)
        n -= len(chunk)
        if n and len(chunk) < SHORT_READ:
            backoff = min(BACKOFF_MAX, max(BACKOFF_START, 2 * backoff))
        else:
            backoff = 0.0
    return b"".join(chunks)


class FrameReader:
    """Frames from one non-blocking fd, in as few system calls as the peer allows: each read
    takes whatever has arrived (a whole frame, or the several answers of a batch at once) and
    the rest is kept for the next frame; a poll is made only when nothing is there. Every
    wait ends at the deadline, and a peer trickling bytes is read with back-off, as with
    :func:`read_frame`."""

    def __init__(self, fd: int):
        self.fd = fd
        self.buffer = bytearray()

    def read_frame(self, cap: int, deadline: float) -> bytes:
        """One frame; FrameTooLarge is raised from the header, before the body is awaited."""
        self._fill(HEADER.size, deadline)
        (size,) = HEADER.unpack_from(self.buffer)
        if size > cap:
            raise FrameTooLarge(size, cap)
        end = HEADER.size + size
        self._fill(end, deadline)
        frame = bytes(self.buffer[HEADER.size:end])
        del self.buffer[:end]
        return frame

    def _fill(self, n: int, deadline: float) -> None:
        backoff = 0.0
        while len(self.buffer) < n:
            if backoff:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise Timeout()
                time.sleep(min(backoff, remaining))
            try:
                chunk = os.read(self.fd, min(max(1 << 16, n - len(self.buffer)), 1 << 20))
            except BlockingIOError:
                remaining = deadline - time.monotonic()
                poller = select.poll()  # not select.select: server fds can exceed FD_SETSIZE
                poller.register(self.fd, select.POLLIN)
                if remaining <= 0 or not poller.poll(max(1, int(remaining * 1000))):
                    raise Timeout() from None
                continue
            if not chunk:
                raise Closed()
            self.buffer += chunk
            if len(self.buffer) < n and len(chunk) < SHORT_READ:
                backoff = min(BACKOFF_MAX, max(BACKOFF_START, 2 * backoff))
            else:
                backoff = 0.0


def read_frame(fd: int, cap: int, deadline: float | None = None) -> bytes:
    """Read one frame; FrameTooLarge is raised from the header alone, before reading the body."""
    (size,) = HEADER.unpack(_read_exact(fd, HEADER.size, deadline))
    if size > cap:
        raise FrameTooLarge(size, cap)
    return _read_exact(fd, size, deadline)
