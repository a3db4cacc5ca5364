"""The 3-D scenes of the bench and the wind sims, built per viewer from a sim's own dicts.

A view is made for one Viser client from the sim's static ``scene()`` dict, then fed the
latest frame ``state`` (and the session's params and phase) by the hub's update pump. It reads
only those JSON-ready dicts, the same ones the 2-D widget draws, so the two views cannot
disagree about where the car is. Units: one lane unit (bench) or one second of travel (wind)
is one metre in the viewer; z is up. Colours follow SPEC §6.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

# SPEC §6 colours, as the page's CSS has them (static/css/app.css)
TEAL = (14, 138, 134)      # expert / expert band / the teacher
WARM = (226, 121, 47)      # the learner policy
RED = (210, 66, 79)        # obstacle, failure
BLUE = (46, 103, 209)      # the mean-regression action
INK = (28, 34, 48)
MUTED = (89, 98, 115)
GROUND = (236, 234, 226)
ASPHALT = (190, 186, 176)
WARM_SOFT = (240, 178, 132)
FIELD = (132, 146, 168)     # the wind field: neutral, so teal and orange stay the two policies
GAUGE_GAP = 0.6            # half the distance between the true-wind and the estimate arrows

METHOD_NAMES = {"bc": "BC", "dagger": "DAgger", "diffusion": "Diffusion", "gmm": "Gaussian mixture",
                "cvae": "CVAE (ACT)", "diffusion_dagger": "Diffusion + DAgger"}
FAILURES = {"lane_departure": "left the lane", "rock_hit": "hit the rock",
            "timeout": "ran out of time"}


def yaw(theta: float) -> tuple[float, float, float, float]:
    """The quaternion (w, x, y, z) of a turn by ``theta`` radians about +z."""
    return (math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2))


def polyline_segments(points: np.ndarray) -> np.ndarray:
    """(N, 3) points → (N − 1, 2, 3) segments joining neighbours (viser draws segments)."""
    return np.stack([points[:-1], points[1:]], axis=1)


def ribbon(centre: np.ndarray, half_width: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    """A flat strip of constant width along a 2-D path: (vertices (2N, 3), faces (2N−2, 3))."""
    d = np.gradient(centre, axis=0)
    n = np.stack([-d[:, 1], d[:, 0]], axis=1)
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    left, right = centre + half_width * n, centre - half_width * n
    return strip(left, right, z)


def strip(left: np.ndarray, right: np.ndarray, z: float) -> tuple[np.ndarray, np.ndarray]:
    """The surface between two (N, 2) edges, as a triangle strip at height ``z``."""
    n = len(left)
    verts = np.zeros((2 * n, 3), dtype=np.float32)
    verts[0::2, :2], verts[1::2, :2], verts[:, 2] = left, right, z
    i = np.arange(n - 1)
    a, b, c, d = 2 * i, 2 * i + 1, 2 * i + 2, 2 * i + 3
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)]).astype(np.uint32)
    return verts, faces


def flat_arrows(starts: np.ndarray, lengths: np.ndarray, z: float, shaft: float,
                head: float) -> tuple[np.ndarray, np.ndarray]:
    """Flat arrows along ±y lying at height ``z``: 7 vertices each (a shaft quad, then a head
    triangle whose last vertex is the tip), so arrow k runs from vertex 7k to vertex 7k + 6."""
    verts, faces = [], []
    for k, ((x, y0), length) in enumerate(zip(np.asarray(starts, float), np.asarray(lengths, float))):
        sign = 1.0 if length >= 0 else -1.0
        size = max(abs(length), 1e-3)
        h = min(head, size)
        y1 = y0 + sign * size
        yb = y1 - sign * h
        w = head * 0.55 if size > 1e-3 else 0.0
        verts += [(x - shaft / 2, y0, z), (x + shaft / 2, y0, z), (x - shaft / 2, yb, z),
                  (x + shaft / 2, yb, z), (x - w, yb, z), (x + w, yb, z), (x, y1, z)]
        o = 7 * k
        faces += [(o, o + 1, o + 2), (o + 1, o + 3, o + 2), (o + 4, o + 5, o + 6)]
    return np.asarray(verts, np.float32), np.asarray(faces, np.uint32)


@dataclass
class Snapshot:
    """What the pump hands a view: the latest frame and the session around it."""
    state: dict | None
    step: int = 0
    params: dict = field(default_factory=dict)
    phase: str = "idle"
    seed: int | None = None
    #: (t, x, ghost) samples of every frame since the reset (the wind sim has no trail)
    history: list = field(default_factory=list)


class SceneView:
    """One client's copy of one sim's 3-D scene."""
    sim_id: ClassVar[str]
    #: where the camera starts (position, look_at), in scene units
    camera: ClassVar[tuple[tuple[float, float, float], tuple[float, float, float]]]

    def __init__(self, client: Any, scene: dict):
        self.client = client
        self.static = scene
        self.sc = client.scene
        self.status = client.gui.add_markdown(self.title(), order=0)
        self._status_text: str | None = None
        self._status_at = 0.0
        self._status_phase: str | None = None
        self.legend = client.gui.add_markdown(self.legend_text(), order=1)
        self.build()
        pos, at = self.camera_pose()
        try:
            client.camera.position = pos
            client.camera.look_at = at
            client.camera.up_direction = (0.0, 0.0, 1.0)
        except (AssertionError, ValueError):   # no camera message yet: keep Viser's default
            pass

    def camera_pose(self):
        return self.camera

    #: the heads-up text (step count, phase) is rewritten at most this often
    STATUS_EVERY = 0.25

    def show_status(self, snap: Snapshot) -> None:
        now = time.monotonic()
        text = self.title(snap)
        urgent = snap.phase != self._status_phase    # a pause or the end shows at once
        if text != self._status_text and (urgent or now - self._status_at >= self.STATUS_EVERY):
            self.status.content = text
            self._status_text, self._status_at, self._status_phase = text, now, snap.phase

    def title(self, snap: Snapshot | None = None) -> str:
        return ""

    def legend_text(self) -> str:
        return ""

    def build(self) -> None:
        raise NotImplementedError

    def update(self, snap: Snapshot) -> None:
        raise NotImplementedError


def _phase_text(snap: Snapshot) -> str:
    return {"running": "running", "idle": "paused", "done": "episode over"}.get(snap.phase, snap.phase)


class BenchView(SceneView):
    """The bench: the lane with its fork, the rock, the demonstrators' band, the learner's car
    with its heading and trail, and for chunk methods the positions it plans to drive through."""
    sim_id = "bench"

    def camera_pose(self):
        s = self.static
        mid = 0.5 * float(s["length"])
        return (mid, -6.0, 11.5), (mid, 0.3, 0.0)

    def legend_text(self) -> str:
        return ("**Colours** — teal: where the two demonstrators drove (one per fork); "
                "orange: the learner's car, its trail and its planned chunk; red: the rock. "
                "Drag to orbit, scroll to zoom.")

    def build(self) -> None:
        s, sc = self.static, self.sc
        x = np.asarray(s["x"], dtype=np.float32)
        left = np.stack([x, np.asarray(s["left_edge"], dtype=np.float32)], 1)
        right = np.stack([x, np.asarray(s["right_edge"], dtype=np.float32)], 1)
        length = float(s["length"])
        y_lo, y_hi = float(right[:, 1].min()), float(left[:, 1].max())
        sc.add_box("/ground", color=GROUND, dimensions=(length + 4, y_hi - y_lo + 5, 0.02),
                   position=(length / 2, (y_lo + y_hi) / 2, -0.03), cast_shadow=False)
        v, f = strip(left, right, 0.0)
        sc.add_mesh_simple("/lane/surface", v, f, color=ASPHALT, side="double", cast_shadow=False)
        for name, edge in (("left", left), ("right", right)):
            pts = np.concatenate([edge, np.full((len(edge), 1), 0.01, np.float32)], 1)
            sc.add_line_segments(f"/lane/{name}_edge", polyline_segments(pts), MUTED,
                                 thickness=0.04)
        half = float(s.get("band_half_width", 0.12))
        for fork, path in s["expert_paths"].items():
            v, f = ribbon(np.asarray(path, dtype=np.float32), half, 0.012)
            sc.add_mesh_simple(f"/expert/{fork}", v, f, color=TEAL, opacity=0.9, side="double",
                               cast_shadow=False, receive_shadow=False)
        right_path = np.asarray(s["expert_paths"]["right"])
        p0 = right_path[np.argmin(np.abs(right_path[:, 0] - 0.6 * float(s["rock"]["x"])))]
        sc.add_label("/expert/label", "expert band (teal): one demonstrator per fork",
                     position=(float(p0[0]), float(p0[1]) - 0.8, 0.05), anchor="top-center")
        r = s["rock"]
        sc.add_icosphere("/rock", radius=float(r["r"]), color=RED, subdivisions=3,
                         position=(float(r["x"]), float(r["y"]), float(r["r"]) * 0.8))
        sc.add_label("/rock/label", "rock", position=(0.0, -float(r["r"]) - 0.15, 0.0),
                     anchor="top-center")
        sc.add_label("/lane/start", "start", position=(0.2, float(s["centre"][0]) - 1.2, 0.05),
                     anchor="top-left")
        sc.add_label("/lane/finish", "finish", position=(length - 0.6, float(s["centre"][-1]) - 1.2, 0.05),
                     anchor="top-left")
        # the car: a frame carries its pose; the body and the heading arrow ride on it
        self.car = sc.add_frame("/car", show_axes=False, position=(0.0, 0.0, 0.0))
        # drawn 1.5× the collision size of the 2-D car (0.5 × 0.26) so it reads at this distance
        sc.add_box("/car/body", color=WARM, dimensions=(0.75, 0.4, 0.22), position=(0.0, 0.0, 0.13))
        sc.add_box("/car/cabin", color=WARM_SOFT, dimensions=(0.3, 0.3, 0.14), position=(-0.08, 0.0, 0.3))
        sc.add_arrows("/car/heading", np.array([[[0.3, 0.0, 0.2], [1.05, 0.0, 0.2]]], np.float32),
                      INK, shaft_radius=0.04, head_radius=0.11, head_length=0.22)
        self.car_label = sc.add_label("/car/label", "learner", position=(-0.2, 0.0, 0.55),
                                      anchor="bottom-center")
        empty = np.zeros((1, 2, 3), np.float32)
        self.trail = sc.add_line_segments("/trail", empty, WARM, thickness=0.07)
        self.plan_line = sc.add_line_segments("/plan/line", empty, WARM_SOFT, thickness=0.04,
                                              visible=False)
        self.plan_dots = sc.add_point_cloud("/plan/points", np.zeros((1, 3), np.float32), WARM,
                                            point_size=0.13, point_shape="circle", visible=False)
        cross = np.array([[[-0.3, -0.3, 0.3], [0.3, 0.3, 0.3]], [[-0.3, 0.3, 0.3], [0.3, -0.3, 0.3]]],
                         np.float32)
        self.cross = sc.add_line_segments("/failure", cross, RED, thickness=0.09, visible=False)
        self._trail_len = -1
        self._plan: Any = ()      # never a plan: the first update settles what is shown
        self._plan_shown = False
        self._failed = False
        self._label: str | None = None
        self._pose: tuple[float, float, float] | None = None

    def title(self, snap: Snapshot | None = None) -> str:
        if snap is None or snap.state is None:
            return "### The imitation bench\nWaiting for the first frame of your run…"
        st, p = snap.state, snap.params
        method = st.get("method", p.get("method", "?"))
        name = METHOD_NAMES.get(method, method)
        noise = p.get("noise", st.get("noise"))
        where = (FAILURES.get(st["failure"], st["failure"]) if st.get("failure")
                 else "reached the end" if st.get("success")
                 else f"took the {st['fork']} fork" if st.get("fork") else "driving")
        seed = f" · seed {snap.seed}" if snap.seed is not None else ""
        return (f"### The imitation bench · {name}\n"
                f"noise {float(noise or 0.0):.3f}{seed}  \n"
                f"step {st.get('t', snap.step)} · {where} · **{_phase_text(snap)}**")

    def update(self, snap: Snapshot) -> None:
        st = snap.state
        if st is None:
            return
        car = st["car"]
        x, y, th = float(car["x"]), float(car["y"]), float(car["heading"])
        if (x, y, th) != self._pose:     # viser's setters compare arrays: skip when unchanged
            self.car.position = (x, y, 0.0)
            self.car.wxyz = yaw(th)
            self._pose = (x, y, th)
        method = st.get("method", "")
        label = f"learner: {METHOD_NAMES.get(method, method)}"
        if label != self._label:
            self.car_label.text = self._label = label
        trail = st.get("trail") or []
        n = len(trail)
        if n != self._trail_len:
            pts = np.asarray(trail[:n], dtype=np.float32).reshape(-1, 2)
            pts = np.concatenate([pts, [[x, y]]]).astype(np.float32)
            pts3 = np.concatenate([pts, np.full((len(pts), 1), 0.03, np.float32)], 1)
            if len(pts3) >= 2:
                self.trail.points = polyline_segments(pts3)
            self._trail_len = n
        plan = st.get("plan") or []
        # a chunk method plans anew every few steps; states come decoded from the app, so a
        # plan is compared by value
        if plan != self._plan:
            self._plan = plan
            shown = len(plan) >= 2
            if shown:
                pts3 = np.concatenate([np.asarray(plan, np.float32),
                                       np.full((len(plan), 1), 0.06, np.float32)], 1)
                self.plan_dots.points = pts3
                self.plan_line.points = polyline_segments(pts3)
            if shown != self._plan_shown:
                self.plan_dots.visible = self.plan_line.visible = self._plan_shown = shown
        failed = bool(st.get("failure"))
        if failed != self._failed:
            if failed:
                self.cross.position = (x, y, 0.0)
            self.cross.visible = self._failed = failed
        self.show_status(snap)


class WindView(SceneView):
    """The wind sim: the centre line along the direction of travel, the robot (driven by the
    student) and the teacher's ghost, both with their tracks, a field of arrows as long as the
    wind is strong, and beside the track the true wind next to the student's estimate.

    Time runs along x (one metre per second); the offset from the line is y, ``LATERAL``
    metres per unit, + being the wind's + direction, as in the 2-D plot. Arrows lie flat on
    the ground so they read the same from any height."""
    sim_id = "wind"
    LATERAL = 5.0        # viewer metres per unit of offset from the line
    FIELD_SCALE = 1.5    # metres of field arrow per unit of wind
    GAUGE_SCALE = 1.6    # metres of gauge arrow per unit of wind (or of the estimate)

    def camera_pose(self):
        T = self._duration()
        return (T * 0.5 + 1.0, -7.0, 10.0), (T * 0.5 + 1.0, 0.3, 0.0)

    def _duration(self) -> float:
        s = self.static
        return float(s.get("dt", 0.05)) * float(s.get("steps", 240))

    def legend_text(self) -> str:
        return ("**Colours** — orange: the robot, driven by the student, who sees only its "
                "recent history, and the student's guess of the wind; teal: the teacher's "
                "ghost, which is told the wind, and the true wind. Grey arrows: the wind, as "
                "long as it is strong. Drag to orbit, scroll to zoom.")

    def build(self) -> None:
        sc, T = self.sc, self._duration()
        lat = float(self.static.get("lateral_range", 0.5)) * self.LATERAL
        self.lat = lat
        self.gauge_x = T + 2.0
        sc.add_box("/ground", color=GROUND, dimensions=(T + 6, 2 * lat + 4, 0.02),
                   position=(T / 2 + 1.0, 0.0, -0.03), cast_shadow=False)
        v, f = strip(np.array([[0, lat], [T, lat]], np.float32),
                     np.array([[0, -lat], [T, -lat]], np.float32), 0.0)
        sc.add_mesh_simple("/track", v, f, color=(222, 219, 210), side="double", cast_shadow=False)
        dash = np.array([[[t, 0, 0.01], [min(t + 0.35, T), 0, 0.01]] for t in np.arange(0, T, 0.6)],
                        np.float32)
        sc.add_line_segments("/centre_line", dash, INK, thickness=0.06)
        sc.add_label("/centre_line/label", "centre line", position=(0.2, -0.25, 0.05),
                     anchor="top-left")
        edges = np.array([[[0, lat, 0.01], [T, lat, 0.01]], [[0, -lat, 0.01], [T, -lat, 0.01]]],
                         np.float32)
        sc.add_line_segments("/track/edges", edges, MUTED, thickness=0.03)
        # the wind field: arrows over the track, all as long as the current wind
        xs, ys = np.meshgrid(np.linspace(1.0, T - 1.0, 6), np.linspace(-lat * 0.6, lat * 0.6, 2))
        self.field_base = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32)
        v, f = self._field_mesh(0.0)
        self.field = sc.add_mesh_simple("/wind/field", v, f, color=FIELD, side="double",
                                        flat_shading=True, cast_shadow=False)
        sc.add_label("/wind/label", "wind", position=(1.0, lat + 0.3, 0.05), anchor="bottom-center")
        # the gauge beside the track: the truth (teal) next to the student's estimate (orange)
        gx = self.gauge_x
        sc.add_label("/gauge/title", "wind: true vs the student's guess",
                     position=(gx, lat + 0.6, 0.1), anchor="bottom-center")
        sc.add_line_segments("/gauge/zero", np.array([[[gx - 1.2, 0, 0.02], [gx + 1.2, 0, 0.02]]],
                                                     np.float32), MUTED, thickness=0.03)
        self.gauge_true = sc.add_mesh_simple("/gauge/true", *self._gauge_mesh(-GAUGE_GAP, 0.0),
                                             color=TEAL, side="double", flat_shading=True,
                                             cast_shadow=False)
        self.gauge_est = sc.add_mesh_simple("/gauge/estimate", *self._gauge_mesh(GAUGE_GAP, 0.0),
                                            color=WARM, side="double", flat_shading=True,
                                            cast_shadow=False)
        self.true_label = sc.add_label("/gauge/true_label", "true",
                                       position=(gx - GAUGE_GAP, -0.5, 0.05), anchor="top-right")
        self.est_label = sc.add_label("/gauge/estimate_label", "guess",
                                      position=(gx + GAUGE_GAP, -0.5, 0.05), anchor="top-left")
        # the robot and the teacher's ghost, each on a frame that carries its pose
        self.robot = sc.add_frame("/robot", show_axes=False)
        sc.add_box("/robot/body", color=WARM, dimensions=(0.8, 0.65, 0.45), position=(0, 0, 0.25))
        sc.add_box("/robot/mast", color=INK, dimensions=(0.08, 0.08, 0.45), position=(-0.15, 0, 0.7))
        sc.add_label("/robot/label", "robot (student)", position=(0, 0, 1.0), anchor="bottom-center")
        self.ghost = sc.add_frame("/teacher", show_axes=False)
        sc.add_box("/teacher/body", color=TEAL, dimensions=(0.8, 0.65, 0.45), position=(0, 0, 0.25),
                   opacity=0.55)
        sc.add_label("/teacher/label", "teacher (told the wind)", position=(0, 0, 0.0),
                     anchor="top-center")
        empty = np.zeros((1, 2, 3), np.float32)
        self.robot_track = sc.add_line_segments("/robot_track", empty, WARM, thickness=0.06)
        self.ghost_track = sc.add_line_segments("/teacher_track", empty, TEAL, thickness=0.045)
        self._wind: float | None = None
        self._estimate: float | None = None
        self._hist_len = -1

    def _field_mesh(self, wind: float):
        n = len(self.field_base)
        length = self.FIELD_SCALE * wind
        starts = self.field_base.copy()
        starts[:, 1] -= length / 2       # centred on their grid points
        return flat_arrows(starts, np.full(n, length), z=0.02, shaft=0.12, head=0.34)

    def _gauge_mesh(self, dx: float, value: float):
        return flat_arrows(np.array([[self.gauge_x + dx, 0.0]], np.float32),
                           np.array([self.GAUGE_SCALE * value]), z=0.03, shaft=0.22, head=0.6)

    def title(self, snap: Snapshot | None = None) -> str:
        if snap is None or snap.state is None:
            return "### Privileged teacher, history student\nWaiting for the first frame of your run…"
        st, dt = snap.state, float(self.static.get("dt", 0.05))
        who = "memoryless student" if st.get("student") == "memoryless" else "history student"
        seed = f" · seed {snap.seed}" if snap.seed is not None else ""
        return (f"### Privileged teacher, {who}\n"
                f"wind {st['wind']:+.2f} · student's guess {st['estimate']:+.2f}{seed}  \n"
                f"t = {st['t'] * dt:.1f} s · robot off by {abs(st['x']):.3f}, teacher "
                f"{abs(st['ghost']):.3f} · **{_phase_text(snap)}**")

    def update(self, snap: Snapshot) -> None:
        st = snap.state
        if st is None:
            return
        dt, L, edge = float(self.static.get("dt", 0.05)), self.LATERAL, self.lat + 0.5
        along = float(st["t"]) * dt
        self.robot.position = (along, float(np.clip(L * st["x"], -edge, edge)), 0.0)
        self.ghost.position = (along, float(np.clip(L * st["ghost"], -edge, edge)), 0.0)
        wind, est = float(st["wind"]), float(st["estimate"])
        if wind != self._wind:
            self.field.vertices = self._field_mesh(wind)[0]
            self.gauge_true.vertices = self._gauge_mesh(-GAUGE_GAP, wind)[0]
            self.true_label.text = f"true {wind:+.2f}"
            self._wind = wind
        if est != self._estimate:
            self.gauge_est.vertices = self._gauge_mesh(GAUGE_GAP, est)[0]
            self.est_label.text = f"guess {est:+.2f}"
            self._estimate = est
        hist = snap.history
        n = len(hist)
        if n != self._hist_len and n >= 2:
            h = np.asarray(hist[:n], dtype=np.float32)
            h = h[:: max(1, n // 240)]
            xs = h[:, 0] * dt
            for handle, col, z in ((self.robot_track, 1, 0.02), (self.ghost_track, 2, 0.015)):
                ys = np.clip(L * h[:, col], -edge, edge)
                pts = np.stack([xs, ys, np.full(len(h), z)], 1).astype(np.float32)
                handle.points = polyline_segments(pts)
            self._hist_len = n
        self.show_status(snap)


VIEWS: dict[str, type[SceneView]] = {v.sim_id: v for v in (BenchView, WindView)}
