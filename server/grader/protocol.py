"""The only language trusted and untrusted code share: size-capped, length-framed JSON.

A frame is a 4-byte big-endian length followed by that many bytes: UTF-8 JSON, and when the
value holds numpy arrays, a NUL byte (never part of JSON text) and the arrays' raw bytes, the
*attachments*. Values are plain JSON plus two tagged objects:

* ``{"__ndarray__": offset, "dtype": "float64", "shape": [2, 3]}`` for numpy arrays (numeric
  and bool dtypes only): the elements' little-endian bytes in C order, at that offset of the
  attachments -- 8 bytes a float64 instead of ~19 characters of decimal text, copied at C
  speed on both sides (no per-element Python object, no printing or parsing of floats);
* ``{"__tuple__": [...]}`` so that ``return obs, act`` comes back as a tuple.

Nothing is ever pickled. Decoding checks the nesting depth, the dtype, the shape, that the
bytes the shape implies lie inside the attachments, that no byte is decoded twice (so a reply
cannot make the parent copy more than it sent), and that bools are 0 or 1; an array's
elements count against the caller's budget before any is decoded. A hostile child can at
worst make its own answer wrong.
"""

from __future__ import annotations

import json
import math
import re
import threading
from typing import Any

import numpy as np

# the frames themselves (a length, then the body) and their errors, named here too
from .frames import (HEADER, Closed, FrameReader, FrameTooLarge, ProtocolError, Timeout,  # noqa: F401
                     read_frame, write_frame)

MAX_DEPTH = 32
MAX_NDIM = 32
ALLOWED_DTYPES = frozenset(
    ["bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
     "float16", "float32", "float64"]
)
_MARKERS = ("__ndarray__", "__tuple__")
_NATIVE = {np.dtype(name): name for name in ALLOWED_DTYPES}  # dtype.name is slow Python code
#: each allowed dtype's little-endian wire form, and its native form
_WIRE = {name: np.dtype(name).newbyteorder("<") for name in ALLOWED_DTYPES}
_NATIVE_OF = {name: np.dtype(name) for name in ALLOWED_DTYPES}
#: separates a frame's JSON from its attachments (JSON text never holds a raw NUL)
SEPARATOR = b"\x00"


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
    wire = _WIRE[name]
    if a.dtype != wire:
        a = a.astype(wire)  # a big-endian host (never in practice)
    return {"__ndarray__": _Raw(np.asarray(a).tobytes()), "dtype": name, "shape": list(a.shape)}


class _Raw:
    """An array's bytes in an encoded tree: :func:`encode` moves them to the attachments and
    writes their offset in their place."""

    __slots__ = ("data",)

    def __init__(self, data: bytes):
        self.data = data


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


def from_tree(tree: Any, max_values: int | None = None, max_containers: int | None = None,
              attachments: bytes | memoryview = b"") -> Any:
    """Inverse of :func:`to_tree`, validating everything (raises ProtocolError); the arrays'
    bytes are read from ``attachments`` (the frame's, from :func:`loads_frame`).

    Iterative, with a budget: every value and every container is counted as it is rebuilt,
    and the walk stops as soon as ``max_values`` or ``max_containers`` is passed, so a reply
    made of a million tiny containers costs the parent a bounded amount of work. Array
    elements count as values (they are converted by numpy, not by this loop), before any of
    them is decoded.
    """
    arrays = _Arrays(attachments)
    if max_values is None and max_containers is None:
        flat = _flat_from_tree(tree, arrays)
        if flat is not _NOT_FLAT:
            return flat
        arrays = _Arrays(attachments)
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
                n = _array_size(node)  # counted before a byte of it is decoded
                values += n
                if max_values is not None and values > max_values:
                    raise TooComplex(f"the value holds more than {max_values} numbers and "
                                     f"containers")
                value = arrays.decode(node, n)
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


def _flat_from_tree(tree: Any, arrays: "_Arrays") -> Any:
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
        return arrays.decode(tree) if "__ndarray__" in tree else _NOT_FLAT
    if kind is not list:
        return _NOT_FLAT
    out = []
    for item in tree:
        kind = type(item)
        if kind in _PLAIN or (kind is str and item.isascii()) or (kind is int and -MAX_INT <= item <= MAX_INT):
            out.append(item)
        elif kind is dict and "__ndarray__" in item:
            out.append(arrays.decode(item))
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


def _array_size(tree: dict) -> int:
    """A tagged array's element count, once its keys, dtype, offset and shape are checked
    (raises ProtocolError); nothing of its data is read."""
    offset, dtype, shape = tree.get("__ndarray__"), tree.get("dtype"), tree.get("shape")
    if len(tree) != 3 or "dtype" not in tree or "shape" not in tree:
        raise ProtocolError("malformed array")
    if type(dtype) is not str or dtype not in ALLOWED_DTYPES or type(offset) is not int \
            or offset < 0 or type(shape) is not list:
        raise ProtocolError("malformed array")
    if len(shape) > MAX_NDIM or not all(type(n) is int and n >= 0 for n in shape):
        raise ProtocolError("malformed array shape")
    return math.prod(shape)


class _Arrays:
    """One frame's attachments, read by the arrays of its tree: each array's bytes must lie
    inside them, and all arrays together may read no more bytes than there are (no byte is
    decoded twice, whatever offsets a hostile peer writes)."""

    __slots__ = ("data", "left")

    def __init__(self, data: bytes | memoryview):
        self.data = data
        self.left = len(data)

    def decode(self, tree: dict, n: int | None = None) -> np.ndarray:
        """A tagged array, decoded (``n``: its size, if :func:`_array_size` checked it)."""
        n = _array_size(tree) if n is None else n
        dtype = tree["dtype"]
        wire = _WIRE[dtype]
        start = tree["__ndarray__"]
        nbytes = n * wire.itemsize
        if nbytes > self.left or start + nbytes > len(self.data):
            raise ProtocolError("array shape does not match its data")
        self.left -= nbytes
        raw = self.data[start:start + nbytes]
        if dtype == "bool" and bytes(raw).translate(None, b"\x00\x01"):
            raise ProtocolError("array elements must be numbers")   # a bool byte not 0 or 1
        # a copy in native byte order: writable, owning its memory, not the frame's
        return np.frombuffer(raw, wire).astype(_NATIVE_OF[dtype]).reshape(tree["shape"])


class _Encoder(threading.local):
    """One JSON encoder per thread, whose fallback moves each array's bytes to the message's
    attachments (made once: building an encoder costs more than encoding a small reply)."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.size = 0
        self.json = json.JSONEncoder(separators=(",", ":"), ensure_ascii=False,
                                     default=self._attach)

    def _attach(self, o: Any) -> int:
        if not isinstance(o, _Raw):
            raise TypeError(f"{type(o).__name__} is not JSON serializable")
        self.parts.append(o.data)
        self.size += len(o.data)
        return self.size - len(o.data)


_encoder = _Encoder()


def encode(tree: Any, base: int = 0) -> tuple[bytes, list[bytes]]:
    """An already converted tree as its JSON and its arrays' bytes, in order; the offsets
    written start at ``base`` (a message whose attachments follow others')."""
    enc = _encoder
    enc.parts, enc.size = [], base
    try:
        return enc.json.encode(tree).encode("utf-8", "surrogatepass"), enc.parts
    except (ValueError, TypeError, RecursionError) as e:
        raise ProtocolError(f"cannot encode: {e}") from None
    finally:
        enc.parts = []


def frame_body(head: bytes, parts: list[bytes]) -> bytes:
    """A frame's body: the JSON, and the attachments after the separator if there are any."""
    return head + SEPARATOR + b"".join(parts) if parts else head


def dumps(tree: Any, cap: int | None = None) -> bytes:
    """Encode an already converted tree as a frame's body; NaN and infinities are kept (JSON
    extension)."""
    data = frame_body(*encode(tree))
    if cap is not None and len(data) > cap:
        raise FrameTooLarge(len(data), cap)
    return data


def loads_frame(data: bytes) -> tuple[Any, bytes | memoryview]:
    """A frame's body from an untrusted peer: its parsed JSON (depth is re-checked by
    from_tree) and its attachments (empty if it has none), for :func:`from_tree`."""
    end = data.find(SEPARATOR)
    attachments: bytes | memoryview = b""
    if end >= 0:
        attachments = memoryview(data)[end + 1:]
        data = data[:end]
    try:
        return json.loads(data.decode("utf-8", "surrogatepass")), attachments
    except (ValueError, RecursionError, UnicodeDecodeError) as e:
        raise ProtocolError(f"malformed JSON: {str(e)[:200]}") from None


def loads(data: bytes) -> Any:
    """A frame's JSON alone (for messages that carry no arrays)."""
    return loads_frame(data)[0]


def encode_value(value: Any, cap: int | None = None) -> bytes:
    return dumps(to_tree(value), cap)


def decode_value(data: bytes, max_values: int | None = None,
                 max_containers: int | None = None) -> Any:
    tree, attachments = loads_frame(data)
    return from_tree(tree, max_values, max_containers, attachments)
