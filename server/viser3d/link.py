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

from typing import Any

from ..childproc import LinkClosed, Pipe

__all__ = ["LinkClosed", "MAX_MESSAGE", "pack", "read_messages"]

#: the largest message either side accepts (a bench scene is a few tens of kB)
MAX_MESSAGE = 32 * 1024 * 1024


def _plain(obj: Any) -> Any:
    if hasattr(obj, "tolist"):       # numpy arrays and scalars
        return obj.tolist()
    raise TypeError(f"cannot send a {type(obj).__name__} to the 3-D scene process")


_pipe = Pipe(MAX_MESSAGE, _plain)
pack = _pipe.pack
read_messages = _pipe.read_messages
