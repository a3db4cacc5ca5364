"""The only language trusted and untrusted code share: size-capped, length-framed JSON.

A frame is a 4-byte big-endian length followed by that many bytes of UTF-8 JSON. Values are
plain JSON plus two tagged objects:

* ``{"__ndarray__": "<base64>", "dtype": "float64", "shape": [2, 3]}`` for numpy arrays
  (numeric and bool dtypes only): the elements' little-endian bytes in C order, as base64 text
  -- ≈ 11 characters a float64 instead of ≈ 19 of decimal text, converted at C speed on both
  sides (no per-element Python object, no printing or parsing of floats);
* ``{"__tuple__": [...]}`` so that ``return obs, act`` comes back as a tuple.

Nothing is ever pickled. Decoding checks the nesting depth, the dtype, the shape, that the
text is strict base64 of exactly the bytes the shape implies (so a reply cannot make the
parent decode more than it sent), and that bools are 0 or 1; an array's elements count
against the caller's budget before any is decoded. A hostile child can at worst make its own
answer wrong.
"""

from __future__ import annotations

import binascii
import json
import math
import re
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
    data = binascii.b2a_base64(np.ascontiguousarray(a).data, newline=False).decode("ascii")
    return {"__ndarray__": data, "dtype": name, "shape": list(a.shape)}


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
    elements count as values (they are converted by numpy, not by this loop), before any of
    them is decoded.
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
                n = _array_size(node)  # counted before a byte of it is decoded
                values += n
                if max_values is not None and values > max_values:
                    raise TooComplex(f"the value holds more than {max_values} numbers and "
                                     f"containers")
                value = _decode_array(node, n)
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
        return _decode_array(tree) if "__ndarray__" in tree else _NOT_FLAT
    if kind is not list:
        return _NOT_FLAT
    out = []
    for item in tree:
        kind = type(item)
        if kind in _PLAIN or (kind is str and item.isascii()) or (kind is int and -MAX_INT <= item <= MAX_INT):
            out.append(item)
        elif kind is dict and "__ndarray__" in item:
            out.append(_decode_array(item))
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
    """A tagged array's element count, once its keys, dtype and shape are checked (raises
    ProtocolError); nothing of its data is decoded."""
    data, dtype, shape = tree.get("__ndarray__"), tree.get("dtype"), tree.get("shape")
    if len(tree) != 3 or "dtype" not in tree or "shape" not in tree:
        raise ProtocolError("malformed array")
    if type(dtype) is not str or dtype not in ALLOWED_DTYPES or type(data) is not str \
            or type(shape) is not list:
        raise ProtocolError("malformed array")
    if len(shape) > MAX_NDIM or not all(type(n) is int and n >= 0 for n in shape):
        raise ProtocolError("malformed array shape")
    return math.prod(shape)


def _decode_array(tree: dict, n: int | None = None) -> np.ndarray:
    """A tagged array, decoded (``n``: its size, if :func:`_array_size` checked it)."""
    n = _array_size(tree) if n is None else n
    dtype, data = tree["dtype"], tree["__ndarray__"]
    nbytes = n * _WIRE[dtype].itemsize
    if len(data) != 4 * -(-nbytes // 3):     # base64 of exactly that many bytes, before decoding
        raise ProtocolError("array shape does not match its data")
    try:
        raw = binascii.a2b_base64(data, strict_mode=True)
    except (binascii.Error, ValueError):
        raise ProtocolError("an array's data is not base64") from None
    if len(raw) != nbytes:                   # the padding moved: more or fewer bytes
        raise ProtocolError("array shape does not match its data")
    if dtype == "bool" and raw.translate(None, b"\x00\x01"):
        raise ProtocolError("array elements must be numbers")   # a bool byte not 0 or 1
    # a copy in native byte order: writable, owning its memory
    return np.frombuffer(raw, _WIRE[dtype]).astype(_NATIVE_OF[dtype]).reshape(tree["shape"])


#: made once: building an encoder costs more than encoding a small reply (it keeps no state
#: between calls, so threads share it)
_ENCODER = json.JSONEncoder(separators=(",", ":"), ensure_ascii=False)


def dumps(tree: Any, cap: int | None = None) -> bytes:
    """Encode an already converted tree as a frame's body; NaN and infinities are kept (JSON
    extension)."""
    try:
        data = _ENCODER.encode(tree).encode("utf-8", "surrogatepass")
    except (ValueError, TypeError, RecursionError) as e:
        raise ProtocolError(f"cannot encode: {e}") from None
    if cap is not None and len(data) > cap:
        raise FrameTooLarge(len(data), cap)
    return data


def loads(data: bytes) -> Any:
    """A frame's body from an untrusted peer, parsed (depth is re-checked by from_tree)."""
    try:
        return json.loads(data.decode("utf-8", "surrogatepass"))
    except (ValueError, RecursionError, UnicodeDecodeError) as e:
        raise ProtocolError(f"malformed JSON: {str(e)[:200]}") from None


def encode_value(value: Any, cap: int | None = None) -> bytes:
    return dumps(to_tree(value), cap)


def decode_value(data: bytes, max_values: int | None = None,
                 max_containers: int | None = None) -> Any:
    return from_tree(loads(data), max_values, max_containers)
