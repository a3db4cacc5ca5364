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

from typing import Any

from server.childproc import Pipe

#: the largest message either side accepts (code is at most 64 KiB, a result a few KiB)
MAX_MESSAGE = 16 * 1024 * 1024


def _plain(obj: Any) -> Any:
    if hasattr(obj, "tolist"):       # numpy arrays and scalars
        return obj.tolist()
    return str(obj)


_pipe = Pipe(MAX_MESSAGE, _plain)
pack = _pipe.pack
read_messages = _pipe.read_messages
