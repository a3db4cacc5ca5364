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


def from_tree(tree: Any, depth: int = 0) -> Any:
    """Inverse of :func:`to_tree`, validating everything (raises ProtocolError)."""
    if depth > MAX_DEPTH:
        raise ProtocolError(f"the value is nested more than {MAX_DEPTH} levels deep")
    if isinstance(tree, str):
        return tree if tree.isascii() else tree.encode("utf-8", "replace").decode("utf-8")
    if tree is None or isinstance(tree, (bool, int, float)):
        return tree
    if isinstance(tree, list):
        return [from_tree(v, depth + 1) for v in tree]
    if isinstance(tree, dict):
        if "__ndarray__" in tree:
            return _array_from_tree(tree)
        if "__tuple__" in tree:
            items = tree["__tuple__"]
            if len(tree) != 1 or not isinstance(items, list):
                raise ProtocolError("malformed tuple")
            return tuple(from_tree(v, depth + 1) for v in items)
        return {from_tree(k, depth + 1): from_tree(v, depth + 1) for k, v in tree.items()}
    raise ProtocolError("malformed value")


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


def dumps(tree: Any, cap: int | None = None) -> bytes:
    """JSON-encode an already converted tree; NaN and infinities are kept (JSON extension)."""
    try:
        data = json.dumps(tree, separators=(",", ":"), ensure_ascii=False).encode("utf-8", "surrogatepass")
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


def decode_value(data: bytes) -> Any:
    return from_tree(loads(data))


# ---------------------------------------------------------------- frames over fds

def write_frame(fd: int, payload: bytes, deadline: float | None = None) -> None:
    """Write one frame. With a deadline the fd must be non-blocking: a peer that stops
    reading then costs a Timeout, not a thread blocked forever."""
    data = HEADER.pack(len(payload)) + payload
    view = memoryview(data)
    while view:
        if deadline is not None:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise Timeout()
            poller = select.poll()
            poller.register(fd, select.POLLOUT)
            if not poller.poll(max(1, int(remaining * 1000))):
                raise Timeout()
        try:
            n = os.write(fd, view)
        except BlockingIOError:
            continue
        view = view[n:]


class Timeout(Exception):
    """The deadline passed before a whole frame arrived."""


class Closed(Exception):
    """The peer closed the pipe."""


def _read_exact(fd: int, n: int, deadline: float | None) -> bytes:
    chunks = []
    while n:
        if deadline is not None:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise Timeout()
            poller = select.poll()  # not select.select: server fds can exceed FD_SETSIZE
            poller.register(fd, select.POLLIN)
            if not poller.poll(max(1, int(remaining * 1000))):
                raise Timeout()
        chunk = os.read(fd, min(n, 1 << 20))
        if not chunk:
            raise Closed()
        chunks.append(chunk)
        n -= len(chunk)
    return b"".join(chunks)


def read_frame(fd: int, cap: int, deadline: float | None = None) -> bytes:
    """Read one frame; FrameTooLarge is raised from the header alone, before reading the body."""
    (size,) = HEADER.unpack(_read_exact(fd, HEADER.size, deadline))
    if size > cap:
        raise FrameTooLarge(size, cap)
    return _read_exact(fd, size, deadline)
