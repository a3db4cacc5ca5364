"""What a sim socket sends first, built once per sim rather than once per socket: the
manifest (with the server's own commands), the static scene, and the whole ``ready`` text.

A class opening a chapter together connects 200 sockets within a second; building a
manifest publishes JSON Schemas (milliseconds), a scene may take a fraction of a second,
and ``ready`` is kilobytes of JSON — each is worked out for the first socket and shared.
Callers treat the results as read-only.
"""
from __future__ import annotations

from typing import Any

from sims.base import Sim

from . import protocol as P


_manifests: dict[tuple, tuple[tuple, dict]] = {}


def manifest_with(sim_cls: type[Sim], server_commands: dict[str, Any] | None) -> dict:
    """A sim's manifest plus the server's own commands for it (``server: true``).

    Built once per sim and set of server commands (building it publishes JSON Schemas, several
    milliseconds — too much for each of a class's sockets opening at once); callers must treat
    the result as read-only."""
    commands = server_commands or {}
    key = (sim_cls, tuple(commands))
    held = _manifests.get(key)
    if held is None or any(a is not b for a, b in zip(held[0], commands.values())):
        m = sim_cls.manifest()
        m["commands"].update({name: c.spec() for name, c in commands.items()})
        held = _manifests[key] = (tuple(commands.values()), m)
    return held[1]


_scenes: dict[type, tuple[Any, dict]] = {}


def scene_of(sim: Sim) -> dict:
    """``sim.scene()``, computed once per sim and models: a scene is static geometry (some
    take a fraction of a second to build — too long for each of a class's sockets)."""
    held = _scenes.get(type(sim))
    if held is None or held[0] is not sim.models:
        held = _scenes[type(sim)] = (sim.models, sim.scene())
    return held[1]


_readies: dict[tuple, tuple[tuple, str]] = {}


def ready_of(sim: Sim, manifest: dict, commands: list[str]) -> str:
    """The ``ready`` text of a freshly reset ``sim`` (default params), serialised once per
    sim, models and manifest: every socket of a class gets the same bytes."""
    key = (type(sim), id(manifest), tuple(commands), tuple(sim.p.items()))
    held = _readies.get(key)
    if held is None or held[0][0] is not sim.models or held[0][1] is not manifest:
        wire = P.wire_manifest(manifest)
        text = P.ready_text(sim.id, dict(sim.p), wire["params"], commands, scene_of(sim), wire)
        if len(_readies) > 64:
            _readies.clear()
        held = _readies[key] = ((sim.models, manifest), text)
    return held[1]
