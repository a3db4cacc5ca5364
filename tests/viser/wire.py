"""Viser 1.1.1's wire format, just enough for a headless test to act as its page.

Server → client: binary frames of ``u64le decompressed size, u64le compressed size,
zstd(msgpack {"messages": [...], "binaryBufferLengths": [...]})``, padding to 8 bytes, then the
raw numpy buffers that ``{"__binary_index": i, "dtype": ...}`` placeholders point at.
Client → server: one msgpack dict per message, with its class name in ``type``.
The format is internal to Viser, which is why the version is pinned exactly.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import msgspec
import numpy as np
import zstandard


def decode_frame(data: bytes) -> list[dict]:
    """One server frame → its messages, with binary placeholders replaced by numpy arrays."""
    n_inner = int.from_bytes(data[0:8], "little")
    n_packed = int.from_bytes(data[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(data[16:16 + n_packed], max_output_size=n_inner)
    payload = msgspec.msgpack.decode(inner)
    buffers, offset = [], 16 + n_packed
    for length in payload.get("binaryBufferLengths", ()):
        offset += (8 - offset % 8) % 8
        buffers.append(data[offset:offset + length])
        offset += length

    def resolve(obj):
        if isinstance(obj, dict):
            if "__binary_index" in obj and "dtype" in obj:
                return np.frombuffer(buffers[obj["__binary_index"]], dtype=np.dtype(obj["dtype"]))
            return {k: resolve(v) for k, v in obj.items()}
        if isinstance(obj, list):
            return [resolve(v) for v in obj]
        return obj
    return [resolve(m) for m in payload["messages"]]


def encode(message_type: str, **fields) -> bytes:
    return msgspec.msgpack.encode({"type": message_type, **fields})


def camera_message(position=(0.0, -10.0, 8.0), look_at=(9.0, 0.0, 0.0)) -> bytes:
    """The ``ViewerCameraMessage`` a page sends when it starts (and whenever the view moves);
    Viser counts a connection as a client only after the first one."""
    return encode("ViewerCameraMessage", wxyz=[1.0, 0.0, 0.0, 0.0], position=list(position),
                  fov=1.0, near=0.01, far=1000.0, image_height=720, image_width=1280,
                  look_at=list(look_at), up_direction=[0.0, 0.0, 1.0])


@dataclass
class SceneLog:
    """Every scene node a client was told about, with its latest position and props."""
    nodes: dict[str, dict] = field(default_factory=dict)
    positions: dict[str, list] = field(default_factory=dict)
    #: each node's visibility, as last set (a node never set is shown)
    visible: dict[str, bool] = field(default_factory=dict)
    messages: list[dict] = field(default_factory=list)

    def feed(self, messages: list[dict]) -> None:
        for m in messages:
            self.messages.append(m)
            name, kind = m.get("name"), m.get("type", "")
            if kind == "SetPositionMessage":
                self.positions.setdefault(name, []).append(tuple(m["position"]))
            elif kind == "SetSceneNodeVisibilityMessage":
                self.visible[name] = bool(m["visible"])
            elif kind == "RemoveSceneNodeMessage":
                self.nodes.pop(name, None)
            elif kind == "SceneNodeUpdateMessage" and name in self.nodes:
                self.nodes[name].setdefault("props", {}).update(m.get("updates", {}))
            elif name and kind.endswith("Message") and "props" in m:
                self.nodes[name] = m

    def position(self, name: str):
        return self.positions.get(name, [None])[-1]

    def shown(self, name: str) -> bool:
        return name in self.nodes and self.visible.get(name, True)

    def types(self) -> set[str]:
        return {m.get("type") for m in self.messages}


async def read_until(ws, log: SceneLog, predicate, timeout: float = 10.0) -> bool:
    """Feed frames from ``ws`` into ``log`` until ``predicate(log)`` holds (or time runs out)."""
    import asyncio
    end = time.monotonic() + timeout
    while not predicate(log):
        left = end - time.monotonic()
        if left <= 0:
            return False
        try:
            data = await asyncio.wait_for(ws.recv(), left)
        except TimeoutError:
            return False
        if isinstance(data, bytes):
            log.feed(decode_frame(data))
    return True
