"""The only language trusted and untrusted code share: size-capped, length-framed JSON.

A frame is a 4-byte big-endian length followed by that many bytes of UTF-8 JSON. Values are
plain JSON plus two tagged objects:

* ``{"__ndarray__": [flat values], "dtype": "float64", "shape": [2, 3]}`` for numpy arrays
  (numeric and bool dtypes only, C order);
* ``{"__tuple__": [...]}`` so that ``return obs, act`` comes back as a tuple.

Nothing is ever pickled. Decoding checks the nesting depth, the dtype, the shape and the
element count, so a hostile child can at worst make its own answer wrong.
"""

from __future__ import annotations

import json
import math
import os
import re
import select
import struct
import time
from typing import Any

import numpy as np

MAX_DEPTH = 32
MAX_NDIM = 32
HEADER = struct.Struct(">I")
ALLOWED_DTYPES = frozenset(
    ["bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
     "float16", "float32", "float64"]
)
_MARKERS = ("__ndarray__", "__tuple__")
_NATIVE = {np.dtype(name): name for name in ALLOWED_DTYPES}  # dtype.name is slow Python code


class ProtocolError(ValueError):
    """A value cannot be encoded, or a frame is malformed."""


class FrameTooLarge(ProtocolError):
    """The encoded value (or announced frame) exceeds the cap."""

    def __init__(self, size: int, cap: int):
        super().__init__(f"{size} bytes, the limit is {cap}")
        self.size = size
        self.cap = cap


# ---------------------------------------------------------------- values <-> JSON trees

def to_tree(value: Any, depth: int = 0, max_items: int | None = None) -> Any:
    """Turn a Python/numpy value into a JSON-ready tree (raises ProtocolError).

    ``max_items`` rejects a container or array with more elements than that before any work
    (every JSON element costs at least two bytes, so the child passes half its byte cap).
    """
    if depth > MAX_DEPTH:
        raise ProtocolError(f"the value is nested more than {MAX_DEPTH} levels deep")
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, str):
        if max_items is not None and len(value) > 2 * max_items:
            raise FrameTooLarge(len(value), 2 * max_items)
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value)
    if isinstance(value, (list, tuple, dict, np.ndarray)) and max_items is not None:
        n = value.size if isinstance(value, np.ndarray) else len(value)
        if n > max_items:
            raise FrameTooLarge(2 * n, 2 * max_items)
    if isinstance(value, np.ndarray):
        return _array_tree(value)
    if isinstance(value, np.generic):
        if isinstance(value, (np.bool_, np.integer, np.floating)):
            return value.item()
        raise ProtocolError(f"numpy scalars of type {type(value).__name__} are not supported")
    if isinstance(value, tuple):
        return {"__tuple__": [to_tree(v, depth + 1, max_items) for v in value]}
    if isinstance(value, list):
        return [to_tree(v, depth + 1, max_items) for v in value]
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ProtocolError("dictionary keys must be strings")
            if k in _MARKERS:
                raise ProtocolError(f"the key {k!r} is reserved")
            out[k] = to_tree(v, depth + 1, max_items)
        return out
    raise ProtocolError(f"values of type {type(value).__name__} cannot be returned")


def _array_tree(a: np.ndarray) -> dict:
    name = _NATIVE.get(a.dtype)
    if name is None:
        if a.dtype.kind not in "biuf" or a.dtype.name not in ALLOWED_DTYPES:
            raise ProtocolError(f"arrays of dtype {a.dtype} cannot be returned")
        a = a.astype(a.dtype.newbyteorder("="))  # big-endian and friends
        name = _NATIVE[a.dtype]
    if a.ndim > MAX_NDIM:
        raise ProtocolError("array has too many dimensions")
    return {"__ndarray__": np.asarray(a).ravel().tolist(), "dtype": name, "shape": list(a.shape)}


def clean_text(s: str) -> str:
    """Untrusted text made safe to store and serve: no lone surrogates, no NULs."""
    if not s.isascii():
        s = s.encode("utf-8", "replace").decode("utf-8")
    return s.replace("\x00", "\ufffd") if "\x00" in s else s


# C0 controls but tab and newline, DEL, C1 controls, bidi embeddings/overrides/isolates and
# marks, zero-width characters, the line/paragraph separators and the BOM: anything that can
# move a terminal's cursor, ring its bell, reorder or hide text
_UNSAFE = re.compile("[\x00-\x08\x0b-\x1f\x7f-\x9f\u061c\u200b-\u200f\u2028-\u202e"
                     "\u2060-\u2069\ufeff\ufff9-\ufffb\ud800-\udfff]")


def safe_text(s: str) -> str:
    """Untrusted text made safe to show, in a page or a terminal: :func:`clean_text`, and every
    control, bidi and zero-width character written out as a visible escape (``\\x1b``,
    ``\\u202e``), so feedback cannot rewrite an instructor's terminal or hide text."""
    if s.isascii() and s.isprintable():
        return s
    return clean_text(_UNSAFE.sub(lambda m: _escape(m.group()), s))


def _escape(ch: str) -> str:
    n = ord(ch)
    return f"\\x{n:02x}" if n < 0x100 else f"\\u{n:04x}"


class TooComplex(ProtocolError):
    """A reply holds more values or containers than the call may return."""


#: the largest int a reply may carry: beyond this it cannot become a float, and trusted test
#: code converting it would raise OverflowError
MAX_INT = 2 ** 1023


def from_tree(tree: Any, max_values: int | None = None, max_containers: int | None = None) -> Any:
    """Inverse of :func:`to_tree`, validating everything (raises ProtocolError).

    Iterative, with a budget: every value and every container is counted as it is rebuilt,
    and the walk stops as soon as ``max_values`` or ``max_containers`` is passed, so a reply
    made of a million tiny containers costs the parent a bounded amount of work. Array
    elements count as values (they are converted by numpy, not by this loop).
    """
    if max_values is None and max_containers is None:
        flat = _flat_from_tree(tree)
        if flat is not _NOT_FLAT:
            return flat
    values, containers = 1, 1 if isinstance(tree, (list, dict)) else 0

    def count(children) -> None:
        """Count a container's children -- values, and containers among them -- at C speed
        (``map(type, ...)``) before any of them is touched or queued."""
        nonlocal values, containers
        values += len(children)
        if max_values is not None and values > max_values:
            raise TooComplex(f"the value holds more than {max_values} numbers and containers")
        kinds = list(map(type, children))
        containers += kinds.count(list) + kinds.count(dict)
        if max_containers is not None and containers > max_containers:
            raise TooComplex(f"the value holds more than {max_containers} lists, tuples and dicts")

    out: list = []
    # a stack of (node, depth, parent, key): the rebuilt value is stored at parent[key]
    stack: list = [(tree, 0, out, None)]
    while stack:
        node, depth, parent, key = stack.pop()
        if depth > MAX_DEPTH:
            raise ProtocolError(f"the value is nested more than {MAX_DEPTH} levels deep")
        if isinstance(node, str):
            value: Any = node if node.isascii() else node.encode("utf-8", "replace").decode("utf-8")
        elif node is None or isinstance(node, (bool, float)):
            value = node
        elif isinstance(node, int):
            if not -MAX_INT <= node <= MAX_INT:
                raise ProtocolError("an integer is too large to be converted to a float")
            value = node
        elif isinstance(node, (list, dict)):
            if isinstance(node, list):
                count(node)
                value = [None] * len(node)
                for i in range(len(node) - 1, -1, -1):
                    stack.append((node[i], depth + 1, value, i))
            elif "__ndarray__" in node:
                flat = node.get("__ndarray__")
                if isinstance(flat, list):
                    values += len(flat)  # converted by numpy, never walked here
                    if max_values is not None and values > max_values:
                        raise TooComplex(f"the value holds more than {max_values} numbers and "
                                         f"containers")
                value = _array_from_tree(node)
            elif "__tuple__" in node:
                items = node["__tuple__"]
                if len(node) != 1 or not isinstance(items, list):
                    raise ProtocolError("malformed tuple")
                count(items)
                value = _TupleBuilder(len(items))
                for i in range(len(items) - 1, -1, -1):
                    stack.append((items[i], depth + 1, value.items, i))
            else:
                count(list(node.values()))
                value = {}
                for k, v in node.items():
                    k = k if k.isascii() else k.encode("utf-8", "replace").decode("utf-8")
                    value[k] = None
                    stack.append((v, depth + 1, value, k))
        else:
            raise ProtocolError("malformed value")
        if key is None:
            out.append(value)
        else:
            parent[key] = value
    return _freeze_tuples(out[0])


_NOT_FLAT = object()
_PLAIN = (float, bool, type(None))


def _flat_from_tree(tree: Any) -> Any:
    """What :func:`from_tree` makes of the common shapes -- a plain value, ``{}``, an array, or
    a list of those (a call's arguments) -- without its general walk; ``_NOT_FLAT`` for any
    other tree, which then takes the general path (and its errors)."""
    kind = type(tree)
    if kind in _PLAIN or (kind is str and tree.isascii()):
        return tree
    if kind is int:
        return tree if -MAX_INT <= tree <= MAX_INT else _NOT_FLAT
    if kind is dict:
        if not tree:
            return {}
        return _array_from_tree(tree) if "__ndarray__" in tree else _NOT_FLAT
    if kind is not list:
        return _NOT_FLAT
    out = []
    for item in tree:
        kind = type(item)
        if kind in _PLAIN or (kind is str and item.isascii()) or (kind is int and -MAX_INT <= item <= MAX_INT):
            out.append(item)
        elif kind is dict and "__ndarray__" in item:
            out.append(_array_from_tree(item))
        else:
            return _NOT_FLAT
    return out


class _TupleBuilder:
    """A tuple under construction (tuples are immutable, so children fill a list first)."""

    __slots__ = ("items",)

    def __init__(self, n: int):
        self.items: list = [None] * n


def _freeze_tuples(value: Any) -> Any:
    """Turn the _TupleBuilder placeholders into tuples, bottom-up, iteratively."""
    if not isinstance(value, (list, dict, _TupleBuilder)):
        return value
    # post-order over containers only: each is visited once, children before parents
    order: list = []
    stack = [value]
    while stack:
        node = stack.pop()
        order.append(node)
        children = node.items if isinstance(node, _TupleBuilder) else (
            node.values() if isinstance(node, dict) else node)
        stack.extend(c for c in children if isinstance(c, (list, dict, _TupleBuilder)))
    frozen: dict[int, tuple] = {}
    for node in reversed(order):
        if isinstance(node, dict):
            for k, v in node.items():
                if isinstance(v, _TupleBuilder):
                    node[k] = frozen[id(v)]
        else:
            items = node.items if isinstance(node, _TupleBuilder) else node
            for i, v in enumerate(items):
                if isinstance(v, _TupleBuilder):
                    items[i] = frozen[id(v)]
            if isinstance(node, _TupleBuilder):
                frozen[id(node)] = tuple(node.items)
    return frozen[id(value)] if isinstance(value, _TupleBuilder) else value


def _array_from_tree(tree: dict) -> np.ndarray:
    flat, dtype, shape = tree.get("__ndarray__"), tree.get("dtype"), tree.get("shape")
    if set(tree) != {"__ndarray__", "dtype", "shape"}:
        raise ProtocolError("malformed array")
    if dtype not in ALLOWED_DTYPES or not isinstance(flat, list) or not isinstance(shape, list):
        raise ProtocolError("malformed array")
    if len(shape) > MAX_NDIM or not all(type(n) is int and n >= 0 for n in shape):
        raise ProtocolError("malformed array shape")
    if math.prod(shape) != len(flat):
        raise ProtocolError("array shape does not match its data")
    try:
        # no dtype first: strings, None, nested lists or huge ints give a non-numeric or
        # non-flat array instead of being silently converted
        raw = np.array(flat)
        if raw.ndim != 1 or (raw.size and raw.dtype.kind not in "biuf"):
            raise ProtocolError("array elements must be numbers")
        return raw.astype(dtype).reshape(shape)
    except (ValueError, OverflowError, TypeError) as e:
        raise ProtocolError(f"bad array data: {e}") from None


_ENCODER = json.JSONEncoder(separators=(",", ":"), ensure_ascii=False)


def dumps(tree: Any, cap: int | None = None) -> bytes:
    """JSON-encode an already converted tree; NaN and infinities are kept (JSON extension)."""
    try:
        data = _ENCODER.encode(tree).encode("utf-8", "surrogatepass")
    except (ValueError, TypeError, RecursionError) as e:
        raise ProtocolError(f"cannot encode: {e}") from None
    if cap is not None and len(data) > cap:
        raise FrameTooLarge(len(data), cap)
    return data


def loads(data: bytes) -> Any:
    """Parse JSON bytes from an untrusted peer (depth is re-checked by from_tree)."""
    try:
        return json.loads(data.decode("utf-8", "surrogatepass"))
    except (ValueError, RecursionError, UnicodeDecodeError) as e:
        raise ProtocolError(f"malformed JSON: {str(e)[:200]}") from None


def encode_value(value: Any, cap: int | None = None) -> bytes:
    return dumps(to_tree(value), cap)


def decode_value(data: bytes, max_values: int | None = None,
                 max_containers: int | None = None) -> Any:
    return from_tree(loads(data), max_values, max_containers)


# ---------------------------------------------------------------- frames over fds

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
