"""The app's side of the 3-D scenes: rooms, their keys, and the scene process that shows them.

Viser and its scene pump run in a child process (``child.py``), one per app process, so its
pose setters and encoding take no time from the app's event loop and its 2-D streams. This
hub starts that process (spawned and exec'd with a bare environment, in its own session, a
little lower in priority), reads back the port Viser bound on 127.0.0.1, feeds it, and stops
it with the app. If the process dies the hub says so in the log and starts another (its
rooms are resent: the app holds them); after ``MAX_RESTARTS`` deaths in ``RESTART_WINDOW``
seconds it gives up and the 3-D view reports itself unavailable, with the reason.

A *room* is the 3-D scene of one sim session. It is opened when that session's socket asks
``view3d`` and is named by an unguessable key (192 random bits) that only that socket is told;
it dies with the session. The scene process knows the room by another id (never the key).

Frames reach the room through ``Room.post`` (called on the event loop, by the session's
observer): it only stores a reference. A feed thread wakes at most ``rate_hz`` times a second
and writes, for every room that changed, its latest state to the scene process (a few µs of
msgpack each); states in between are dropped, so nothing queues up if the process is slow.
"""
from __future__ import annotations

import logging
import os
import secrets
import signal
import threading
import time
from dataclasses import dataclass, field

from .link import pack, read_messages
from .process import SceneProcess, spawn

log = logging.getLogger("lecture.viser")

#: bytes of randomness in a room key (SPEC §9 asks for at least 128 bits)
KEY_BYTES = 24
#: the most scene updates a viewer gets per second (SPEC §9 caps it at 30): at 10 the bench's
#: car moves 0.3 lane units (0.4 of its length) between two, the 2-D widget showing every step
DEFAULT_RATE_HZ = 10.0
MAX_RATE_HZ = 30.0
#: frames of wind history kept per room for the robot's and the teacher's tracks
MAX_HISTORY = 2000
#: deaths of the scene process tolerated within the window before the 3-D view is given up
MAX_RESTARTS = 3
RESTART_WINDOW = 600.0


class ViserUnavailable(RuntimeError):
    """The 3-D view is off or failed to start; the message says why."""


@dataclass(eq=False)
class Room:
    """The 3-D scene of one sim session, as the app holds it (the latest of everything)."""
    key: str
    rid: str
    sim_id: str
    scene: dict
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    seed: int | None = None
    state: dict | None = None
    step: int = 0
    params: dict = field(default_factory=dict)
    phase: str = "idle"
    #: (t, x, ghost) samples of the wind episode, and how many were ever appended
    history: list = field(default_factory=list)
    hist_total: int = 0
    #: bumped on each change, so the feed sends only what changed
    episode: int = 0
    frame_no: int = 0
    params_no: int = 0
    #: close callbacks of the proxied connections (called when the room dies)
    links: set = field(default_factory=set)
    closed: bool = False

    # ---- fed on the event loop: O(1), no copying ------------------------------------------
    def post(self, step: int, state: dict) -> None:
        with self.lock:
            self.state, self.step = state, step
            self.frame_no += 1
            if self.sim_id == "wind" and "x" in state:
                if len(self.history) >= MAX_HISTORY:
                    del self.history[: MAX_HISTORY // 2]
                self.history.append((state["t"], state["x"], state["ghost"]))
                self.hist_total += 1

    def reset(self, scene: dict, state: dict, seed: int | None) -> None:
        with self.lock:
            self.scene, self.seed = scene, seed
            self.history, self.hist_total = [], 0
            self.episode += 1
        self.post(0, state)

    def set_history(self, history: list) -> None:
        with self.lock:
            self.history = list(history[-MAX_HISTORY:])
            self.hist_total = len(self.history)
            self.episode += 1

    def set_params(self, params: dict) -> None:
        with self.lock:
            self.params = {**self.params, **params}   # sessions report only the changes
            self.params_no += 1

    def set_phase(self, phase: str) -> None:
        with self.lock:
            self.phase = phase


@dataclass
class _Fed:
    """What the current scene process has been sent of one room (the feed thread's own)."""
    episode: int = -1
    frame_no: int = -1
    params_no: int = -1
    phase: str | None = None
    hist_total: int = 0
    frame_at: float = -1e9


class ViserHub:
    """Starts and stops the scene process; opens, finds and closes rooms; feeds them."""

    def __init__(self, rate_hz: float | None = None):
        rate = rate_hz or float(os.environ.get("LECTURE_VISER_HZ", DEFAULT_RATE_HZ))
        self.rate_hz = min(max(rate, 1.0), MAX_RATE_HZ)
        self.rooms: dict[str, Room] = {}
        self.proc: SceneProcess | None = None
        self.failure: str | None = None     # why the 3-D view was given up, if it was
        self.deaths: list[float] = []       # when the scene process died unexpectedly
        self.sent = 0                       # frames written to the scene process
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._closing: list[str] = []
        self._threads: list[threading.Thread] = []
        self._stats_cond = threading.Condition()
        self._stats: dict = {}
        self._stats_asked = 0

    #: "<node>." behind a balancer: the key names its process, so /viser/<key> is routed there
    key_prefix = ""

    # ---- lifecycle ------------------------------------------------------------------------
    @property
    def running(self) -> bool:
        """Started and not given up (a scene process may be restarting)."""
        return bool(self._threads) and self.failure is None and not self._stopping.is_set()

    @property
    def port(self) -> int:
        proc = self.proc
        if proc is None:
            raise ViserUnavailable(self.failure or "the 3-D scene process is not running")
        return proc.port

    @property
    def child_pid(self) -> int | None:
        proc = self.proc
        return proc.popen.pid if proc is not None else None

    def start(self) -> None:
        self.proc = spawn(self.rate_hz)
        self._stopping.clear()
        for target, name in ((self._feed, "viser-feed"), (self._monitor, "viser-monitor")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            self._threads.append(thread)
            thread.start()
        log.info("3-D scenes: Viser in process %d on 127.0.0.1:%d (reached through /viser/)",
                 self.proc.popen.pid, self.proc.port)

    def stop(self) -> None:
        self._stopping.set()
        self._wake.set()
        with self._lock:
            proc, self.proc = self.proc, None
        if proc is not None:
            proc.stop()
        for thread in self._threads:
            thread.join(timeout=10)
        self._threads = []
        for key in list(self.rooms):
            self.close_room(key)

    # ---- rooms ----------------------------------------------------------------------------
    def open_room(self, sim_id: str, scene: dict) -> Room:
        from .scenes import VIEWS
        if not self.running:
            raise ViserUnavailable(self.failure or "the 3-D scene server is not running")
        if sim_id not in VIEWS:
            raise ViserUnavailable(f"the {sim_id} simulation has no 3-D scene; "
                                   f"only {sorted(VIEWS)} do")
        room = Room(key=self.key_prefix + secrets.token_urlsafe(KEY_BYTES),
                    rid=secrets.token_hex(16), sim_id=sim_id, scene=scene)
        with self._lock:
            self.rooms[room.key] = room
        self._wake.set()       # the scene process learns of it before its page connects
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
            if room is not None:
                self._closing.append(room.rid)
        if room is None:
            return
        self._wake.set()
        room.closed = True
        for close in list(room.links):
            try:
                close()
            except Exception:   # a link already gone
                log.debug("closing a 3-D link failed", exc_info=True)
        room.links.clear()

    # ---- the feed -------------------------------------------------------------------------
    def _feed(self) -> None:
        period = 1.0 / self.rate_hz
        fed: dict[str, _Fed] = {}
        fed_proc: SceneProcess | None = None
        stats_sent = 0
        while not self._stopping.is_set():
            self._wake.wait(period)
            self._wake.clear()
            with self._lock:
                proc, rooms = self.proc, list(self.rooms.values())
                closing, self._closing = self._closing, []
            if proc is None or self._stopping.is_set():
                continue
            if proc is not fed_proc:          # a new scene process knows nothing yet
                fed, fed_proc, closing = {}, proc, []
            out = [pack({"t": "close", "id": rid}) for rid in closing]
            for rid in closing:
                fed.pop(rid, None)
            now = time.monotonic()
            for room in rooms:
                out += self._changes(room, fed.setdefault(room.rid, _Fed()), now, period)
            with self._lock:
                asked = self._stats_asked
            if asked > stats_sent:
                out.append(pack({"t": "stats", "n": asked}))
                stats_sent = asked
            if out and not proc.send(b"".join(out)):
                log.warning("the 3-D scene process takes no input: stopping it")
                proc.kill()                   # the monitor reports it and starts another

    def _changes(self, room: Room, f: _Fed, now: float, period: float) -> list[bytes]:
        """The messages that bring the scene process up to date with one room."""
        out: list[bytes] = []
        with room.lock:     # a consistent view: the event loop may be changing it
            if f.episode != room.episode:
                out.append(pack({"t": "scene", "id": room.rid, "sim": room.sim_id,
                                 "scene": room.scene, "seed": room.seed}))
                f.episode, f.hist_total, f.frame_no = room.episode, 0, -1
            if f.params_no != room.params_no:
                out.append(pack({"t": "params", "id": room.rid, "params": room.params}))
                f.params_no = room.params_no
            if f.phase != room.phase:
                out.append(pack({"t": "phase", "id": room.rid, "phase": room.phase}))
                f.phase = room.phase
            fresh = f.frame_no != room.frame_no and room.state is not None
            if fresh and (f.frame_no == -1 or now - f.frame_at >= period * 0.9):
                new = min(room.hist_total - f.hist_total, len(room.history))
                history = room.history[len(room.history) - new:] if new > 0 else []
                try:
                    out.append(pack({"t": "frame", "id": room.rid, "step": room.step,
                                     "state": room.state, "history": history}))
                except TypeError:
                    log.exception("a %s state could not be sent to the 3-D view", room.sim_id)
                f.frame_no, f.hist_total, f.frame_at = room.frame_no, room.hist_total, now
                self.sent += 1
        return out

    # ---- the scene process's answers, and its death -----------------------------------------
    def _monitor(self) -> None:
        while not self._stopping.is_set():
            proc = self.proc
            if proc is None:
                return
            for msg in read_messages(proc.reader):
                if msg.get("t") == "stats":
                    with self._stats_cond:
                        self._stats = msg
                        self._stats_cond.notify_all()
            if self._stopping.is_set():
                return
            code = proc.wait()
            if code == -signal.SIGTERM and self._stopping.wait(2.0):
                return     # a service stop signals every process at once: this app is ending too
            log.error("the 3-D scene process %d ended unexpectedly (exit code %s)",
                      proc.popen.pid, code)
            with self._lock:
                self.proc = None
            proc.close()
            now = time.monotonic()
            self.deaths.append(now)
            recent = [t for t in self.deaths if now - t < RESTART_WINDOW]
            if len(recent) > MAX_RESTARTS:
                self.failure = (f"The 3-D view is unavailable: its scene process ended "
                                f"{len(recent)} times in {RESTART_WINDOW / 60:.0f} minutes "
                                f"(last exit code {code}). The 2-D simulation shows the same run.")
                log.error("%s", self.failure)
                return
            try:
                new = spawn(self.rate_hz)
            except Exception as e:
                self.failure = (f"The 3-D view is unavailable: its scene process did not "
                                f"restart ({type(e).__name__}: {e}).")
                log.exception("the 3-D scene process did not restart")
                return
            with self._lock:
                if self._stopping.is_set():
                    new.stop()
                    return
                self.proc = new
            log.warning("3-D scenes: a new scene process %d on 127.0.0.1:%d; its %d rooms resent",
                        new.popen.pid, new.port, len(self.rooms))
            self._wake.set()

    def child_stats(self, timeout: float = 10.0) -> dict:
        """The scene process's own figures (``SceneServer.stats``), asked for now."""
        with self._lock:
            self._stats_asked += 1
            asked = self._stats_asked
        self._wake.set()
        with self._stats_cond:
            if not self._stats_cond.wait_for(lambda: self._stats.get("n", 0) >= asked, timeout):
                raise TimeoutError("the 3-D scene process did not answer")
            return dict(self._stats)
