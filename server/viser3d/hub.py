"""One Viser server per app process, private to 127.0.0.1, and the rooms it shows.

A *room* is the 3-D scene of one sim session. It is opened when that session's socket asks
``view3d`` and is named by an unguessable key (192 random bits) that only that socket is told;
it dies with the session. Every browser tab that opens the key's page becomes a Viser client
of the room and gets its own copy of the scene (``client.scene``): nothing is shared between
rooms, and Viser's shared scene stays empty, so a connection without a key sees nothing.

Frames reach the room through ``Room.post`` (called on the event loop, by the session's
observer): it only stores a reference and raises a flag. A single pump thread wakes at most
``rate_hz`` times a second, and for every room whose state changed updates each viewer's
scene; Viser then encodes and sends on its own thread. The 2-D streams never wait for 3-D.
"""
from __future__ import annotations

import contextlib
import io
import logging
import os
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from .scenes import VIEWS, SceneView, Snapshot

log = logging.getLogger("lecture.viser")

#: bytes of randomness in a room key (SPEC §9 asks for at least 128 bits)
KEY_BYTES = 24
#: the most scene updates a viewer gets per second. SPEC §9 caps it at 30; one update costs
#: about 1.4 ms of CPU all told (pose setters, encoding, sending; measured on a loaded 2-core
#: machine), so 20 viewers at 20 Hz take about half a core and the 2-D streams keep theirs.
DEFAULT_RATE_HZ = 20.0
#: frames of wind history kept per room for the robot's and the teacher's tracks
MAX_HISTORY = 2000


class ViserUnavailable(RuntimeError):
    """The 3-D view is off or failed to start; the message says why."""


def _no_share_url(*_args: Any, **_kwargs: Any) -> None:
    """Stands in for ``ViserServer.request_share_url``: a connected page may ask the server to
    open a public tunnel (share.viser.studio); here that request does nothing."""
    return


@dataclass(eq=False)
class Room:
    """The 3-D scene of one sim session."""
    key: str
    sim_id: str
    scene: dict
    snap: Snapshot = field(default_factory=lambda: Snapshot(state=None))
    #: bumped on every change; the pump compares it with what each viewer has shown
    version: int = 0
    viewers: dict[int, SceneView] = field(default_factory=dict)
    shown: dict[int, int] = field(default_factory=dict)
    #: close callbacks of the proxied connections (called when the room dies)
    links: set[Callable[[], None]] = field(default_factory=set)
    closed: bool = False

    # ---- fed by the session's observer, on the event loop: O(1), no copying ---------------
    def post(self, step: int, state: dict) -> None:
        snap = self.snap
        snap.state, snap.step = state, step
        if self.sim_id == "wind" and "x" in state:
            if len(snap.history) >= MAX_HISTORY:
                del snap.history[: MAX_HISTORY // 2]
            snap.history.append((state["t"], state["x"], state["ghost"]))
        self.version += 1

    def reset(self, scene: dict, state: dict, seed: int | None) -> None:
        self.scene = scene
        self.snap = Snapshot(state=None, params=dict(self.snap.params), phase=self.snap.phase,
                             seed=seed)
        self.post(0, state)

    def set_params(self, params: dict) -> None:
        self.snap.params = {**self.snap.params, **params}   # sessions report only the changes
        self.version += 1

    def set_phase(self, phase: str) -> None:
        self.snap.phase = phase
        self.version += 1


class ViserHub:
    """Starts and stops the Viser server; opens, finds and closes rooms; runs the pump."""

    def __init__(self, rate_hz: float | None = None):
        self.rate_hz = rate_hz or float(os.environ.get("LECTURE_VISER_HZ", DEFAULT_RATE_HZ))
        self.server: Any = None
        self.rooms: dict[str, Room] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._pump_thread: threading.Thread | None = None
        self.updates = 0          # viewer updates sent (for tests and the benchmark)

    # ---- lifecycle ------------------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self.server is not None

    @property
    def port(self) -> int:
        if self.server is None:
            raise ViserUnavailable("the 3-D scene server is not running")
        return self.server.get_port()

    def start(self) -> None:
        import viser

        # Viser prints a banner with its internal address even when not verbose; students
        # must not open that address (it is reachable only through /viser/<key>/).
        with contextlib.redirect_stdout(io.StringIO()):
            server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False,
                                       label="Imitation learning · 3-D")
        server.request_share_url = _no_share_url  # type: ignore[method-assign]
        server.disconnect_share_url = _no_share_url  # type: ignore[method-assign]
        server.gui.configure_theme(show_share_button=False, show_logo=False, dark_mode=False,
                                   brand_color=(14, 138, 134))
        server.gui.main_panel.dock_right()
        # plain light: the default image-based lighting washes the lecture's colours out
        server.scene.configure_environment_map(hdri=None)
        server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        server.scene.add_light_hemisphere("/light/sky", sky_color=(255, 255, 255),
                                          ground_color=(190, 190, 190), intensity=1.2)
        server.on_client_connect(self._client_connected)
        server.on_client_disconnect(self._client_left)
        self.server = server
        self._stop.clear()
        self._pump_thread = threading.Thread(target=self._pump, name="viser-pump", daemon=True)
        self._pump_thread.start()
        log.info("3-D scenes: Viser %s on 127.0.0.1:%d (reached through /viser/)",
                 viser.__version__, server.get_port())

    def stop(self) -> None:
        self._stop.set()
        if self._pump_thread is not None:
            self._pump_thread.join(timeout=5)
            self._pump_thread = None
        for key in list(self.rooms):
            self.close_room(key)
        if self.server is not None:
            server, self.server = self.server, None
            with contextlib.redirect_stdout(io.StringIO()):
                server.stop()

    #: "<node>." behind a balancer: the key names its process, so /viser/<key> is routed there
    key_prefix = ""

    # ---- rooms ----------------------------------------------------------------------------
    def open_room(self, sim_id: str, scene: dict) -> Room:
        if self.server is None:
            raise ViserUnavailable("the 3-D scene server is not running")
        if sim_id not in VIEWS:
            raise ViserUnavailable(f"the {sim_id} simulation has no 3-D scene; "
                                   f"only {sorted(VIEWS)} do")
        room = Room(key=self.key_prefix + secrets.token_urlsafe(KEY_BYTES), sim_id=sim_id, scene=scene)
        with self._lock:
            self.rooms[room.key] = room
        return room

    def room(self, key: str) -> Room | None:
        with self._lock:
            room = self.rooms.get(key)
        # the dict lookup finds the candidate; the comparison itself runs in constant time
        if room is None or not secrets.compare_digest(room.key.encode(), key.encode()):
            return None
        return room

    def close_room(self, key: str) -> None:
        with self._lock:
            room = self.rooms.pop(key, None)
        if room is None:
            return
        room.closed = True
        for close in list(room.links):
            try:
                close()
            except Exception:   # a link already gone
                log.debug("closing a 3-D link failed", exc_info=True)
        room.links.clear()

    # ---- Viser clients --------------------------------------------------------------------
    def _key_of(self, client: Any) -> str | None:
        """The room key a Viser client asked for: the proxy connects to ``/<key>`` upstream.
        Viser keeps the raw connection (and its request path) per client id."""
        conns = getattr(self.server._websock_server, "_live_connections", {})
        conn = conns.get(client.client_id)
        if conn is None or conn.request is None:
            return None
        return conn.request.path.partition("?")[0].strip("/") or None

    def _client_connected(self, client: Any) -> None:
        key = self._key_of(client)
        room = self.room(key) if key else None
        if room is None or room.closed:
            return   # not through the proxy, or the key died meanwhile: it sees an empty scene
        try:
            view = VIEWS[room.sim_id](client, room.scene)
            with client.atomic():
                view.update(room.snap)
        except Exception:
            log.exception("building the 3-D %s scene failed", room.sim_id)
            return
        with self._lock:
            room.viewers[client.client_id] = view
            room.shown[client.client_id] = room.version

    def _client_left(self, client: Any) -> None:
        with self._lock:
            for room in self.rooms.values():
                room.viewers.pop(client.client_id, None)
                room.shown.pop(client.client_id, None)

    # ---- the pump -------------------------------------------------------------------------
    def _pump(self) -> None:
        period = 1.0 / self.rate_hz
        next_at = time.monotonic()
        while not self._stop.is_set():
            next_at += period
            delay = next_at - time.monotonic()
            if delay > 0:
                if self._stop.wait(delay):
                    return
            else:
                next_at = time.monotonic()
            with self._lock:
                work = [(room, cid, view) for room in self.rooms.values()
                        for cid, view in room.viewers.items()
                        if room.shown.get(cid) != room.version]
            for room, cid, view in work:
                time.sleep(0)   # hand the GIL back between viewers: the event loop comes first
                version = room.version
                try:
                    with view.client.atomic():
                        view.update(room.snap)
                except Exception:
                    log.debug("a 3-D update failed (viewer gone?)", exc_info=True)
                room.shown[cid] = version
                self.updates += 1
