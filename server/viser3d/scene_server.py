"""The Viser side of the 3-D scenes: runs in the scene process (``child.py``), never in the app.

One Viser server, private to 127.0.0.1, shows *rooms*: the 3-D scene of one sim session each,
named by an internal id the app chose (not the student's key: that never leaves the app).
The app's proxy connects upstream to ``/<room id>``; every browser tab that reaches a room
becomes a Viser client of it and gets its own copy of the scene (``client.scene``). Viser's
shared scene stays empty, so a connection without a room id sees nothing.

``apply(msg)`` takes the app's messages (``link.py``): it only stores the latest state and
raises a version. A pump thread wakes at most ``rate_hz`` times a second and hands the viewers
whose room changed to Viser's own event-loop thread, which updates each one's scene (inside
``client.atomic()``: one message window a viewer) and then encodes and sends it. Updating on
that thread, all viewers in one hop, spares the GIL hand-over (and the wake-up of Viser's
loop) after every viewer that updating from the pump thread cost: a fifth to a half of this
process's CPU an update, measured on a loaded machine. All of it costs this process's CPU,
not the app's.
"""
from __future__ import annotations

import contextlib
import io
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from .scenes import VIEWS, SceneView, Snapshot

log = logging.getLogger("lecture.viser")

#: frames of wind history kept per room for the robot's and the teacher's tracks
MAX_HISTORY = 2000


def _no_share_url(*_args: Any, **_kwargs: Any) -> None:
    """Stands in for ``ViserServer.request_share_url``: a connected page may ask the server to
    open a public tunnel (share.viser.studio); here that request does nothing."""
    return


@dataclass(eq=False)
class SceneRoom:
    """The 3-D scene of one sim session, as the scene process knows it."""
    rid: str
    sim_id: str
    scene: dict
    snap: Snapshot = field(default_factory=lambda: Snapshot(state=None))
    #: bumped on every change; the pump compares it with what each viewer has shown
    version: int = 0
    viewers: dict[int, SceneView] = field(default_factory=dict)
    shown: dict[int, int] = field(default_factory=dict)

    def new_episode(self, scene: dict, seed: int | None) -> None:
        self.scene = scene
        self.snap = Snapshot(state=None, params=dict(self.snap.params), phase=self.snap.phase,
                             seed=seed)
        self.version += 1

    def frame(self, step: int, state: dict, history: list) -> None:
        snap = self.snap
        snap.state, snap.step = state, step
        if history:
            snap.history.extend(tuple(h) for h in history)
            if len(snap.history) > MAX_HISTORY:
                del snap.history[: len(snap.history) - MAX_HISTORY // 2]
        self.version += 1


class SceneServer:
    """The Viser server of the scene process, its rooms and the update pump."""

    def __init__(self, rate_hz: float):
        self.rate_hz = rate_hz
        self.server: Any = None
        self.rooms: dict[str, SceneRoom] = {}
        #: clients that came before their room was opened (client id → (room id, client))
        self.waiting: dict[int, tuple[str, Any]] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._pump_thread: threading.Thread | None = None
        self.updates = 0          # viewer updates sent
        self.frames = 0           # frames taken from the app
        self.update_cpu = 0.0     # CPU seconds spent making viewer updates (Viser sends them)

    # ---- lifecycle ------------------------------------------------------------------------
    def start(self) -> None:
        import viser

        # Viser prints a banner with its internal address even when not verbose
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
        self._pump_thread = threading.Thread(target=self._pump, name="viser-pump", daemon=True)
        self._pump_thread.start()

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def host(self) -> str:
        return str(self.server._websock_server._host)

    def stop(self) -> None:
        self._stop.set()
        if self._pump_thread is not None:
            self._pump_thread.join(timeout=5)
            self._pump_thread = None
        if self.server is not None:
            server, self.server = self.server, None
            with contextlib.redirect_stdout(io.StringIO()):
                server.stop()

    def stats(self) -> dict:
        with self._lock:
            viewers = sum(len(r.viewers) for r in self.rooms.values())
            rooms = sorted(self.rooms)
        return {"t": "stats", "updates": self.updates, "frames": self.frames, "rooms": rooms,
                "update_cpu_s": self.update_cpu,
                "viewers": viewers, "port": self.port, "host": self.host,
                "share_tunnel": getattr(self.server, "_share_tunnel", None) is not None}

    # ---- the app's messages ---------------------------------------------------------------
    def apply(self, msg: dict) -> None:
        kind, rid = msg.get("t"), str(msg.get("id"))
        if kind == "close":
            with self._lock:
                self.rooms.pop(rid, None)
            return
        if kind == "scene":
            self._scene(rid, msg)
            return
        with self._lock:
            room = self.rooms.get(rid)
        if room is None:
            return
        if kind == "frame":
            room.frame(int(msg.get("step", 0)), msg["state"], msg.get("history") or [])
            self.frames += 1
        elif kind == "params":
            room.snap.params = dict(msg["params"])
            room.version += 1
        elif kind == "phase":
            room.snap.phase = str(msg["phase"])
            room.version += 1

    def _scene(self, rid: str, msg: dict) -> None:
        if msg.get("sim") not in VIEWS:
            log.warning("no 3-D scene for the %r sim", msg.get("sim"))
            return
        with self._lock:
            room = self.rooms.get(rid)
            if room is None:
                room = self.rooms[rid] = SceneRoom(rid=rid, sim_id=msg["sim"], scene=msg["scene"])
            room.new_episode(msg["scene"], msg.get("seed"))
            early = [client for cid, (want, client) in self.waiting.items() if want == rid]
            for client in early:
                self.waiting.pop(client.client_id, None)
        for client in early:
            self._show(room, client)

    # ---- Viser clients --------------------------------------------------------------------
    def _room_id_of(self, client: Any) -> str | None:
        """The room id a Viser client asked for: the proxy connects to ``/<room id>``.
        Viser keeps the raw connection (and its request path) per client id."""
        conns = getattr(self.server._websock_server, "_live_connections", {})
        conn = conns.get(client.client_id)
        if conn is None or conn.request is None:
            return None
        return conn.request.path.partition("?")[0].strip("/") or None

    def _client_connected(self, client: Any) -> None:
        rid = self._room_id_of(client)
        if not rid:
            return   # not through the proxy: it sees an empty scene
        with self._lock:
            room = self.rooms.get(rid)
            if room is None:       # the app's "scene" message is still on its way
                self.waiting[client.client_id] = (rid, client)
                return
        self._show(room, client)

    def _show(self, room: SceneRoom, client: Any) -> None:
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
            self.waiting.pop(client.client_id, None)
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
            if not work:
                continue
            done = threading.Event()
            try:
                self.server.get_event_loop().call_soon_threadsafe(self._update, work, done)
            except RuntimeError:      # Viser's loop has stopped: so are we
                return
            done.wait(5.0)

    def _update(self, work: list, done: threading.Event) -> None:
        """Every due viewer's update, on Viser's own loop thread."""
        began = time.thread_time()
        try:
            for room, cid, view in work:
                version = room.version
                try:
                    with view.client.atomic():
                        view.update(room.snap)
                except Exception:
                    log.debug("a 3-D update failed (viewer gone?)", exc_info=True)
                room.shown[cid] = version
                self.updates += 1
        finally:
            self.update_cpu += time.thread_time() - began
            done.set()
