"""The bridge from a sim session to its 3-D room: a session observer and the ``view3d`` command.

A ``SimSession`` calls its observers on the event loop: ``on_reset(sim)``, ``on_frame(sim, step,
state)``, ``on_params(params)``, ``on_phase(phase)`` and ``on_close()``. ``SceneObserver``
forwards each to its room in O(1) (the room only keeps the latest state), so watching in 3-D
costs the 2-D stream nothing measurable. ``view3d`` answers ``{"url": "/viser/<key>/"}``: the
first call on a session opens its room and attaches the observer, later calls return the
same key.
"""
from __future__ import annotations

from typing import Any

from .hub import MAX_HISTORY, Room, ViserHub, ViserUnavailable

#: the path the 3-D pages live under (the proxy in proxy.py serves it)
PREFIX = "/viser"


def _phase_name(phase: Any) -> str:
    return str(getattr(phase, "value", phase))


class SceneObserver:
    """Feeds one session's frames, params and phase to its room; closes the room with it.

    Made without a room (for every wind session, by the factory ``start`` registers), it only
    keeps the episode's (t, x, ghost) samples, so a 3-D view opened mid-episode can still draw
    the tracks from the start; ``view3d`` then gives it its room."""

    def __init__(self, hub: ViserHub, room: Room | None = None):
        self.hub = hub
        self.room = room
        self.history: list[tuple] = []

    def attach(self, room: Room) -> None:
        room.set_history(self.history)
        self.history = []
        self.room = room

    def on_reset(self, sim: Any) -> None:
        if self.room is None:
            self.history.clear()
            return
        self.room.reset(sim.scene(), sim.state(), getattr(sim, "seed", None))
        self.room.set_params(sim.p)

    def on_frame(self, sim: Any, step: int, state: dict) -> None:
        if self.room is not None:
            self.room.post(step, state)
        elif "ghost" in state:
            if len(self.history) >= MAX_HISTORY:
                del self.history[: MAX_HISTORY // 2]
            self.history.append((state["t"], state["x"], state["ghost"]))

    def on_params(self, params: dict) -> None:
        if self.room is not None:
            self.room.set_params(params)

    def on_phase(self, phase: Any) -> None:
        if self.room is not None:
            self.room.set_phase(_phase_name(phase))

    def on_close(self) -> None:
        if self.room is not None:
            self.hub.close_room(self.room.key)


def view3d(hub: ViserHub | None, session: Any, reason_off: str | None = None) -> dict:
    """Answer the ``view3d`` command for ``session`` (anything with ``sim``, ``observers``,
    ``phase`` and ``step_no``). Raises ``ViserUnavailable`` with a student-facing reason when
    there is no 3-D view."""
    if hub is None or not hub.running:
        raise ViserUnavailable((hub.failure if hub is not None else None) or reason_off
                               or "the 3-D view is off on this server "
                               "(it was started with --no-viser)")
    sim = session.sim
    if sim is None:
        raise ViserUnavailable("the simulation is still loading; ask again after ready")
    observer = next((obs for obs in session.observers
                     if isinstance(obs, SceneObserver) and obs.hub is hub), None)
    if observer is not None and observer.room is not None and not observer.room.closed:
        return {"url": f"{PREFIX}/{observer.room.key}/"}
    room = hub.open_room(sim.id, sim.scene())
    room.reset(sim.scene(), sim.state(), getattr(sim, "seed", None))
    room.step = int(getattr(session, "step_no", 0) or 0)
    room.set_params(sim.p)
    room.set_phase(_phase_name(getattr(session, "phase", "idle")))
    if observer is None:
        observer = SceneObserver(hub)
        session.observers.append(observer)
    observer.attach(room)
    return {"url": f"{PREFIX}/{room.key}/"}
