"""Chapter 4 — a privileged teacher knows the wind; a student must infer it from history.

A robot (a 1-D point mass: lateral offset ``x`` from the centre line, velocity ``v``) is pushed
by a wind force ``w``, constant within an episode (the slider moves it live), plus random
gusts, and senses its position and velocity with a little noise.

* Teacher (privileged): the optimal LQR controller for this double integrator, handed the
  true wind, which it cancels: ``u = −w − K·(x, v)``. It is solved from the model by Riccati
  iteration, not learned — like the MPC teacher in agile drone flight — and can be queried in
  any state.
* Student (RMA-style): an adaptation module ``φ(history) → ŵ`` that sees only the last K
  (position, velocity, action) triples — never the wind — and acts as ``π_T(x, v, ŵ)``.
  φ is linear (a learned filter over the history) and distilled with DAgger: the student
  drives, the teacher labels every visited state with its privileged latent (the wind), the
  pairs are aggregated and φ refit. Round 0 (the teacher drives) is plain BC, kept to show why
  the student must learn on its own states: cloned on the teacher's rollouts it reads the wind
  off the teacher's actions, a cue that vanishes once its own actions fill the history.
* Memoryless student: the same recipe with only the current (position, velocity) as input. It
  cannot tell a steady wind from a gust, so it holds the line with a steady offset.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Callable

import numpy as np
import torch

from .base import Evaluate, Param, ProgressFn, Sim, StateModel, no_progress
from .learn.distill import RidgeStudent, dagger_distill
from .learn.nets import NumpyMLP
from .wind_live import LiveWorld


@dataclass(frozen=True)
class WindConfig:
    """World, expert, teacher and distillation settings (part of the model-cache key)."""
    dt: float = 0.05
    """seconds per step"""
    steps: int = 240
    """steps per episode (12 s)"""
    history: int = 50
    """K: (position, velocity, action) triples the history student sees (2.5 s)"""
    gust: float = 0.5
    """std of the random per-step gust force (the wind itself is the slow part)"""
    sensor_x: float = 0.03
    """std of the position sensor's noise"""
    sensor_v: float = 0.05
    """std of the velocity sensor's noise"""
    u_max: float = 3.0
    """actuator limit |u| ≤ u_max"""
    wind_range: float = 1.5
    """training winds are drawn from [−wind_range, wind_range]"""
    lqr_q: tuple[float, float] = (4.0, 5.0)
    """the expert's state cost diag(q_x, q_v) (control cost 1)"""
    rounds: int = 8
    """DAgger rounds after the behaviour-cloning round 0"""
    beta_decay: float = 0.5
    """β_r = beta_decay ** r: the chance a step executes the teacher's action"""
    ridge: float = 1e-2
    """L2 penalty of the (linear) adaptation module's least-squares fit"""
    train_steps: int = 480
    """steps per training rollout"""
    episodes_per_round: int = 50
    """DAgger rollouts per round (each a fresh random wind)"""
    record_every: int = 4
    """keep every n-th step of a rollout as a training pair"""
    switch_fraction: float = 0.2
    """share of training episodes whose wind jumps once mid-episode (teaches re-adaptation)"""
    seed: int = 0
    early: float = 0.2
    """'early' = the first 20 % of an episode"""
    late: float = 0.5
    """'late' = from half-way on"""


# ---- the world ---------------------------------------------------------------------------------

#: history channels: what the robot senses each step
X_OBS, V_OBS, U_PREV = 0, 1, 2
#: scales that bring each history channel to order 1 for the networks
CHANNEL_SCALE = np.array([0.2, 0.4, 2.0])


def physics(x: np.ndarray, v: np.ndarray, u: np.ndarray, w: np.ndarray, gust: np.ndarray,
            dt: float) -> tuple[np.ndarray, np.ndarray]:
    """One semi-implicit Euler step of a unit mass under action, wind and gust forces."""
    v = v + dt * (u + w + gust)
    return x + dt * v, v


@lru_cache(maxsize=8)
def lqr_gain(cfg: WindConfig) -> np.ndarray:
    """K (2,) of the discrete-time LQR for s' = A s + B a, cost Σ sᵀQs + a² (a = u + w)."""
    dt = cfg.dt
    A = np.array([[1.0, dt], [0.0, 1.0]])
    B = np.array([[dt * dt], [dt]])
    Q = np.diag(cfg.lqr_q) * dt
    R = np.array([[dt]])
    P = Q.copy()
    for _ in range(5000):  # Riccati iteration to the fixed point
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
    return K[0]


def expert_action(x: np.ndarray, v: np.ndarray, w: np.ndarray, K: np.ndarray,
                  u_max: float) -> np.ndarray:
    """The privileged optimal controller: cancel the wind, then LQR feedback on the offset."""
    return np.clip(-w - K[0] * x - K[1] * v, -u_max, u_max)


class World:
    """N robots, each in its own wind. ``history`` (N, K, 3) is all that a robot senses:
    its last K noisy positions and velocities and the action it took after each.

    Before step 0 the robots stand for K steps in calm air (gusts, no wind), held by the
    wind-free expert, so the history at the start is a real one — of a world without wind.
    The wind rises at step 0; the teacher is told, the student must notice.
    """

    def __init__(self, noise: dict[str, np.ndarray], cfg: WindConfig):
        self.cfg = cfg
        self.gusts = noise["gust"]      # (N, K + steps) gust force per step
        self.sensor = noise["sensor"]   # (N, K + steps + 1, 2) standard-normal sensor noise
        n = len(self.gusts)
        self.x = np.zeros(n)
        self.v = np.zeros(n)
        self.k = 0                      # index into the noise (pre-roll included)
        self.history = np.zeros((n, cfg.history, 3))
        self.history[:, :, :2] = self._sense()[:, None, :]
        gain, calm = lqr_gain(cfg), np.zeros(n)
        for _ in range(cfg.history):
            obs = self.history[:, -1]
            self.step(expert_action(obs[:, 0], obs[:, 1], calm, gain, cfg.u_max), calm)

    @property
    def t(self) -> int:
        """Steps since the wind rose."""
        return self.k - self.cfg.history

    def _sense(self) -> np.ndarray:
        e = self.sensor[:, self.k]
        return np.stack([self.x + self.cfg.sensor_x * e[:, 0],
                         self.v + self.cfg.sensor_v * e[:, 1]], axis=1)

    def step(self, u: np.ndarray, wind: np.ndarray) -> None:
        u = np.clip(u, -self.cfg.u_max, self.cfg.u_max)
        self.x, self.v = physics(self.x, self.v, u, wind, self.gusts[:, self.k], self.cfg.dt)
        self.k += 1
        self.history[:, :-1] = self.history[:, 1:]  # forget the oldest entry
        self.history[:, -1, :2] = self._sense()
        self.history[:, -1, U_PREV] = u


@lru_cache(maxsize=8)
def lqr_gain_floats(cfg: WindConfig) -> tuple[float, float]:
    """``lqr_gain`` as two Python floats (what the live episode computes with)."""
    k0, k1 = lqr_gain(cfg)
    return float(k0), float(k1)


def expert_scalar(x: float, v: float, w: float, k0: float, k1: float, u_max: float) -> float:
    """``expert_action`` for one robot, in floats."""
    return min(max(-w - k0 * x - k1 * v, -u_max), u_max)


def make_noise(rng: np.random.Generator, n: int, cfg: WindConfig,
               steps: int | None = None) -> dict[str, np.ndarray]:
    """Gusts and sensor noise for n episodes, drawn once so every policy meets the same ones."""
    k = cfg.history + (steps or cfg.steps)
    return {"gust": cfg.gust * rng.standard_normal((n, k)),
            "sensor": rng.standard_normal((n, k + 1, 2))}


# ---- policies ----------------------------------------------------------------------------------

class Teacher:
    """π_T(x, v, w): privileged — it is handed the wind. The optimal controller itself, solved
    from the model rather than learned (like the MPC teacher of agile drone flight)."""

    def __init__(self, gain: list[float], u_max: float):
        self.gain = np.asarray(gain, dtype=float)
        self.u_max = u_max

        self.k0, self.k1 = float(self.gain[0]), float(self.gain[1])

    def act(self, obs: np.ndarray, wind: np.ndarray) -> np.ndarray:
        """obs (N, 2) sensed position and velocity, wind (N,) → action (N,)."""
        return expert_action(obs[:, 0], obs[:, 1], wind, self.gain, self.u_max)

    def act_one(self, x: float, v: float, wind: float) -> float:
        """``act`` for one robot, in floats."""
        return expert_scalar(x, v, wind, self.k0, self.k1, self.u_max)


def history_features(history: np.ndarray, window: int, channels: int) -> np.ndarray:
    """history (N, K, 3) → (N, window·channels): the last ``window`` entries, scaled."""
    h = history[:, -window:, :channels] / CHANNEL_SCALE[:channels]
    return h.reshape(len(h), -1)


class Student:
    """The deployed robot: it sees only ``history``. An adaptation module estimates the wind
    from the last ``window`` entries (``channels`` of each); the teacher's policy, fed that
    estimate instead of the truth, picks the action."""

    def __init__(self, module_weights: list, teacher: Teacher, window: int, channels: int):
        self.module = NumpyMLP(module_weights)
        self.teacher = teacher
        self.window = window
        self.channels = channels
        # one robot (the live episode): a linear module's (1, n) @ (n, 1) is a dot product
        Ws, bs = self.module.Ws, self.module.bs
        linear = len(Ws) == 1 and Ws[0].shape[1] == 1
        self._w = Ws[0][:, 0].copy() if linear else None
        self._b = float(bs[0][0]) if linear else 0.0
        self._scale, self._u_scale = CHANNEL_SCALE[:channels], float(CHANNEL_SCALE[U_PREV])

    def features(self, history: np.ndarray) -> np.ndarray:
        return history_features(history, self.window, self.channels)

    def estimate(self, history: np.ndarray) -> np.ndarray:
        """ŵ (N,) from history alone."""
        return self.module(self.features(history))[:, 0] * CHANNEL_SCALE[U_PREV]

    def act(self, history: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """history (N, K, 3) → (action (N,), wind estimate (N,))."""
        if self._w is not None and len(history) == 1:   # the live robot: the same, in floats
            w = self.estimate_one(history)
            x, v = history[0, -1, :2].tolist()
            return np.array([self.teacher.act_one(x, v, w)]), np.array([w])
        w_hat = self.estimate(history)
        return self.teacher.act(history[:, -1, :2], w_hat), w_hat

    def estimate_one(self, history: np.ndarray) -> float:
        """``estimate`` of one robot's history (1, K, 3), as a float."""
        if self._w is None:
            return float(self.estimate(history[:1])[0])
        f = history[0, -self.window:, :self.channels] / self._scale
        return (float(np.dot(f.ravel(), self._w)) + self._b) * self._u_scale


# ---- training ----------------------------------------------------------------------------------

def training_winds(rng: np.random.Generator, n: int, cfg: WindConfig) -> np.ndarray:
    """(n, train_steps) winds: one per episode, for some a jump to another mid-way."""
    r, steps = cfg.wind_range, cfg.train_steps
    winds = np.repeat(rng.uniform(-r, r, (n, 1)), steps, axis=1)
    jump = rng.random(n) < cfg.switch_fraction
    at = rng.integers(steps // 4, 3 * steps // 4, n)
    new = rng.uniform(-r, r, n)
    for i in np.flatnonzero(jump):
        winds[i, at[i]:] = new[i]
    return winds


def distill_student(teacher: Teacher, window: int, channels: int, cfg: WindConfig,
                    progress: Callable[[int, int], None]) -> list[list[torch.Tensor]]:
    """DAgger: roll out the student (the teacher with prob. β), label with the true wind."""
    rng = np.random.default_rng(cfg.seed + window)

    def collect(weights, beta, r):
        n = cfg.episodes_per_round
        world = World(make_noise(rng, n, cfg, cfg.train_steps), cfg)
        winds = training_winds(rng, n, cfg)
        student = Student(weights, teacher, window, channels) if weights is not None else None
        X, Y = [], []
        for t in range(cfg.train_steps):
            w = winds[:, t]
            u = teacher.act(world.history[:, -1, :2], w)
            if t % cfg.record_every == 0:
                X.append(history_features(world.history, window, channels))
                Y.append(w / CHANNEL_SCALE[U_PREV])  # the teacher's label: its latent
            if student is not None:
                use_teacher = rng.random(n) < beta
                u = np.where(use_teacher, u, student.act(world.history)[0])
            world.step(u, w)
        return np.concatenate(X), np.concatenate(Y)[:, None]

    return dagger_distill(collect, RidgeStudent(window * channels, 1, cfg.ridge), cfg.rounds,
                          cfg.beta_decay, progress)


# ---- evaluation --------------------------------------------------------------------------------

def run_episodes(policy: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
                 winds: np.ndarray, noise: dict[str, np.ndarray],
                 cfg: WindConfig) -> tuple[np.ndarray, np.ndarray]:
    """Roll out ``policy(history, wind)`` (N robots) → |x| (N, steps), estimates (N, steps)."""
    world = World(noise, cfg)
    err = np.zeros((len(winds), cfg.steps))
    est = np.zeros_like(err)
    for t in range(cfg.steps):
        u, est[:, t] = policy(world.history, winds)
        world.step(u, winds)
        err[:, t] = np.abs(world.x)
    return err, est


def blind(student: Student):
    """Adapt a student to ``run_episodes``' signature without letting it see the wind."""
    return lambda history, wind: student.act(history)


def privileged(teacher: Teacher):
    return lambda history, wind: (teacher.act(history[:, -1, :2], wind), wind)


def windows(cfg: WindConfig) -> tuple[slice, slice]:
    return slice(0, int(cfg.early * cfg.steps)), slice(int(cfg.late * cfg.steps), cfg.steps)


def r4(v: float) -> float:
    return round(float(v), 4)


# ---- the sim ------------------------------------------------------------------------------------

class WindState(StateModel):
    """The robot (driven by the student) and the teacher's ghost, same start and gusts."""
    t: int
    """steps taken (0 … steps)"""
    x: float
    """the robot's lateral offset from the line (m)"""
    ghost: float
    """the teacher's lateral offset (m); the teacher is told the wind"""
    wind: float
    """the true wind force (N per kg)"""
    estimate: float
    """the student's estimate of the wind from its history (N per kg)"""
    student: str


class WindScene(StateModel):
    dt: float
    """seconds per step"""
    steps: int
    lateral_range: float
    """the plot's lateral extent, ± this (m)"""
    wind_range: float
    """the wind slider's extent, ± this"""
    history: int
    """steps of (x, v, u) the history student sees"""


class WindSim(Sim):
    id = "wind"
    title = "Privileged teacher, history student"
    chapter = 4
    params = {
        "wind": Param("float", 0.8, min=-1.5, max=1.5, label="Wind",
                      help="force pushing the robot off the line (+ = up)"),
        "student": Param("choice", "history", choices=("history", "memoryless"),
                         label="Student", help="what the student sees"),
    }
    evaluation = Evaluate({"episodes": Param("int", 200, min=1, max=2000, label="episodes")})
    labels = {"history": "With history", "memoryless": "Memoryless", "teacher": "Teacher",
              "history_bc": "History (BC)"}
    State, Scene = WindState, WindScene

    @classmethod
    def config(cls) -> WindConfig:
        return WindConfig()

    @classmethod
    def train(cls, progress: ProgressFn = no_progress) -> dict:
        torch.set_num_threads(1)
        cfg = cls.config()
        gain = [float(k) for k in lqr_gain(cfg)]
        teacher = Teacher(gain, cfg.u_max)
        rounds = cfg.rounds + 1
        hist = distill_student(teacher, cfg.history, 3, cfg,
                               lambda d, n: progress("history student (DAgger)", d, rounds))
        memo = distill_student(teacher, 1, 2, cfg,
                               lambda d, n: progress("memoryless student (DAgger)", d, rounds))
        return {"gain": gain, "history": hist[-1], "history_bc": hist[0],
                "memoryless": memo[-1]}

    def __init__(self, models: Any):
        super().__init__(models)
        self.cfg = self.config()
        self.teacher = Teacher(models["gain"], self.cfg.u_max)
        self.students = {
            "history": Student(models["history"], self.teacher, self.cfg.history, 3),
            "memoryless": Student(models["memoryless"], self.teacher, 1, 2),
            "history_bc": Student(models["history_bc"], self.teacher, self.cfg.history, 3),
        }

    def scene(self) -> dict:
        return {"dt": self.cfg.dt, "steps": self.cfg.steps, "lateral_range": 0.5,
                "wind_range": self.params["wind"].max, "history": self.cfg.history}

    # ---- live episode: the robot (student) and the teacher's ghost share start and gusts ----
    def start(self, seed: int) -> None:
        noise = make_noise(np.random.default_rng(seed), 1, self.cfg)
        self.world = LiveWorld(noise, self.cfg, lqr_gain_floats(self.cfg))
        student = self.students[self.p["student"]]
        self.estimate = student.estimate_one(self.world.history)
        self.err: list[tuple[float, float]] = []

    def step(self) -> dict:
        if self.done:
            return self.state()
        w, world = float(self.p["wind"]), self.world
        u_robot, w_hat = self.students[self.p["student"]].act(world.history)  # senses only
        xg, vg = world.obs[1]
        world.step([float(u_robot[0]), self.teacher.act_one(xg, vg, w)], [w, w])
        self.estimate = float(w_hat[0])
        self.err.append((abs(world.x[0]), abs(world.x[1])))
        return self.state()

    def state(self) -> dict:
        world, p = self.world, self.p      # x, ghost and the estimate are floats already
        return {"t": world.k - self.cfg.history, "x": round(world.x[0], 4),
                "ghost": round(world.x[1], 4), "wind": r4(p["wind"]),
                "estimate": round(self.estimate, 4), "student": p["student"]}

    @property
    def done(self) -> bool:
        return self.world.t >= self.cfg.steps

    def summary(self) -> dict:
        e = np.array(self.err or [(0.0, 0.0)])
        early, late = windows(self.cfg)
        return {"student_error": r4(e[:, 0].mean()), "teacher_error": r4(e[:, 1].mean()),
                "student_error_early": r4(e[early, 0].mean()),
                "student_error_late": r4(e[late, 0].mean()) if len(e) > late.start else None}

    # ---- evaluate: every policy meets the same winds and gusts ----
    def evaluate(self, *, progress: ProgressFn = no_progress, wind: float = 0.8,
                 episodes: int = 200, seed: int = 0, **_: Any) -> dict:
        cfg = self.cfg
        winds = np.full(episodes, float(wind))
        noise = make_noise(np.random.default_rng(seed), episodes, cfg)
        early, late = windows(cfg)
        runs = {"teacher": privileged(self.teacher),
                **{name: blind(s) for name, s in self.students.items()}}
        out = {}
        for i, (name, policy) in enumerate(runs.items()):
            out[name] = run_episodes(policy, winds, noise, cfg)
            progress("evaluate", i + 1, len(runs))
        (te, _tw), (he, hw), (me, mw), (be, _bw) = (out[k] for k in runs)
        return {
            "teacher_error": r4(te.mean()),
            "student_error_early": r4(he[:, early].mean()),
            "student_error_late": r4(he[:, late].mean()),
            "wind_estimate_error": r4(np.abs(hw[:, late] - wind).mean()),
            "memoryless_error": r4(me.mean()),
            # extras: the memoryless student's own wind guess, and plain BC distillation
            "memoryless_estimate_error": r4(np.abs(mw[:, late] - wind).mean()),
            "bc_student_error_late": r4(be[:, late].mean()),
            "error_curve": {k: [r4(e) for e in out[k][0].mean(0)[::8]] for k in runs},
            # every policy in the same columns (the teacher's guess is the wind it is told)
            "methods": {k: {"error": r4(e.mean()), "early_error": r4(e[:, early].mean()),
                            "late_error": r4(e[:, late].mean()),
                            "wind_estimate_error": r4(np.abs(w[:, late] - wind).mean())}
                        for k, (e, w) in out.items()},
            "wind": r4(wind), "episodes": episodes,
        }
