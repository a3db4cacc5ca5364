"""Chapter 8, the imitation bench: a winding lane forks around a rock; the car skids a little
every step; seven learned policies drive it.

Two demonstrators drove the lane without noise, one always taking the left fork, one the right.
From those demonstrations (for the chunk learners, also from states a little off the demonstrated
path, where both demonstrators were asked; for the DAgger variants, from states their own driving
reached, labelled by a queried demonstrator) every method learns a policy; the lane below never
asks which method is driving. What emerges (``evaluate`` measures it):

* BC (an MSE steering regressor on the clean demos) never saw a car off the line, so nothing
  brings it back after a skid: it drifts out of the lane, and where the branches are still close
  it lands between them, on the rock.
* DAgger (the same regressor, plus the states it reached, relabelled) learns to recover and stays
  in the lane, but each queried demonstrator answers with its own fork, so before the rock its
  labels are "hard left" and "hard right" at the same states: their mean is straight ahead,
  into the rock.
* BC over chunks (the same MSE, but over chunks of future positions followed by the car's
  position servo, re-planned every few steps) stays in the lane — the servo tracks the plan back
  after each skid, and it does so trained on the clean runs alone — yet where the car is still
  in the middle of the lane its data holds both forks, and its chunk is their mean: straight into
  the rock. Chunks plus tracking cure the drift, not the averaging.
* Diffusion (a DDPM over the same chunks and data, the same servo) draws a fresh sample per
  chunk and lands on one fork or the other: generative modelling cures the averaging.
* Extras: a 2-component mixture density net and an ACT-style CVAE over the same chunks, and a
  diffusion policy trained on DAgger-relabelled chunks.
"""
from __future__ import annotations

import functools
import inspect
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import bench_policies as bp
from . import bench_world as bw
from .learn import ddpm
from .base import Evaluate, Param, ProgressFn, Sim, StateModel, no_progress

METHODS = ("bc", "dagger", "bc_chunks", "diffusion", "gmm", "cvae", "diffusion_dagger")
METHOD_LABELS = {"bc": "BC", "dagger": "DAgger", "bc_chunks": "BC (chunks)",
                 "diffusion": "Diffusion",
                 "gmm": "Gaussian mixture", "cvae": "CVAE (ACT)",
                 "diffusion_dagger": "Diffusion + DAgger"}
#: the trail in a frame keeps every TRAIL_EVERY-th position
TRAIL_EVERY = 3
_FORKS = {1.0: "left", -1.0: "right"}


@dataclass(frozen=True)
class BenchConfig:
    """What the bench's models depend on."""
    train: bp.TrainConfig = field(default_factory=bp.TrainConfig)
    """how the seven policies are trained"""
    world: bw.World = bw.W0
    """the lane, the rock and the car"""


def _r(v: float, nd: int = 3) -> float:
    return round(float(v), nd)


# ---- the live car, one at a time, in plain Python floats ------------------------------------
# ``evaluate`` drives hundreds of cars through the vectorised functions of bench_world; a live
# session drives one, where every numpy call on a 1-element array costs a microsecond or two.
# The functions below repeat the same arithmetic on Python floats, reading the same table, so
# the live car follows the vectorised one to rounding (tests/sims/test_bench.py checks it).

_COL = [bw._TABLE[:, k].tolist() for k in range(bw._TABLE.shape[1])]    # c, c′, c″, d, d′
_DCOL = [bw._STEP[:, k].tolist() for k in range(bw._STEP.shape[1])]
_INV_DX, _J0, _JMAX = 1 / bw._DX, bw._X0 / bw._DX, len(bw._GRID) - 1.0
_AHEAD = bw._OBS_AHEAD.tolist()
_W = bw.W0


def _at(x: float, col: int) -> float:
    """Column ``col`` of ``bw.lookup`` at one x, as bw.lookup computes it."""
    j = x * _INV_DX - _J0
    j = _JMAX if j > _JMAX else (0.0 if j < 0.0 else j)
    i = int(j)
    return _COL[col][i] + _DCOL[col][i] * (j - i)


def _clip1(u: float) -> float:
    return -1.0 if u < -1.0 else (1.0 if u > 1.0 else u)


def _observe1(x: float, y: float, th: float) -> list:
    """``bw.observe`` for one car, as a list of 7 floats."""
    return [y - _at(x + _AHEAD[0], 0),
            4 * (th - math.atan(_at(x + _AHEAD[1], 1))),
            _at(x + _AHEAD[0], 2) * 0.5,
            _at(x + _AHEAD[2], 2) * 0.5,
            _at(x + _AHEAD[0], 3),
            _at(x + _AHEAD[3], 3),
            _at(x + _AHEAD[4], 3)]


def _servo1(x: float, y: float, th: float, path) -> float:
    """``bw.servo`` for one car; ``path(x′) → y′`` on floats."""
    v = _W.speed
    p0, p1 = path(x), path(x + v)
    s = (p1 - p0) / v
    dx = v / math.sqrt(1 + s * s)
    chord = math.atan2(path(x + dx) - p0, dx)
    heading = chord - 0.6 * _clip1(_W.servo_gain / 0.6 * (y - p0))
    return _clip1((heading - th) / _W.omega_max)


class _LiveSteering:
    """A ``SteeringPolicy`` for one car: the observation in floats, one small MLP in numpy."""
    plan: list = []

    def __init__(self, policy: bp.SteeringPolicy):
        net = policy.net
        self.hidden = list(zip(net.Ws[:-1], net.bs[:-1]))
        self.W_out, self.b_out = net.Ws[-1][:, 0].copy(), float(net.bs[-1][0])

    def act(self, x: float, y: float, th: float, rng) -> float:
        h = np.array(_observe1(x, y, th))
        for W, b in self.hidden:
            h = np.tanh(h @ W + b)
        return _clip1(float(h @ self.W_out) + self.b_out)


class _LiveChunk:
    """A ``ChunkPolicy`` for one car: the sampler in numpy once per re-plan, the servo along the
    plan in floats. Draws a fresh latent per re-plan from the policy stream, as ChunkPolicy does."""

    def __init__(self, policy: bp.ChunkPolicy):
        self.sampler, self.latent_dim = policy.sampler, policy.latent_dim
        self.n_exec = policy.n_exec
        self.age = self.n_exec
        self._set_plan(np.zeros(bw.CHUNK_H), 0.0)

    def _set_plan(self, plan: np.ndarray, x0: float) -> None:
        plan = np.asarray(plan, dtype=np.float64)
        self.x0 = x0
        self.E = (plan * bw.CHUNK_SCALE).tolist()
        # the planned positions for the frame, as the vectorised path would draw them
        xs = np.array([x0]) + bw.CHUNK_DX * np.arange(1, bw.CHUNK_H + 1)
        ys = bw.centre(xs) + plan * bw.CHUNK_SCALE
        self.plan = [[_r(a), _r(b)] for a, b in zip(xs, ys)]

    def _path(self, xq: float) -> float:
        """``bw.chunk_path`` at one x′."""
        j = (xq - self.x0) / bw.CHUNK_DX - 1.0
        j = bw.CHUNK_H - 1.0 if j > bw.CHUNK_H - 1.0 else (0.0 if j < 0.0 else j)
        lo = min(int(j), bw.CHUNK_H - 2)
        frac = j - lo
        return _at(xq, 0) + self.E[lo] * (1 - frac) + self.E[lo + 1] * frac

    def act(self, x: float, y: float, th: float, rng) -> float:
        if self.age >= self.n_exec:
            obs = np.array([_observe1(x, y, th)])
            latent = rng.standard_normal((1, self.latent_dim))
            self._set_plan(self.sampler(obs, latent)[0], x)
            self.age = 0
        self.age += 1
        return _servo1(x, y, th, self._path)


#: the DDIM steps ``bp.make_policy`` gives the diffusion policies
_DDIM_STEPS = inspect.signature(bp.make_policy).parameters["ddim_steps"].default


def _live(entry: dict):
    """The live driver for one trained ``models`` entry (what ``bp.make_policy`` drives)."""
    policy = bp.make_policy(entry)
    if isinstance(policy, bp.SteeringPolicy):
        return _LiveSteering(policy)
    if isinstance(policy, bp.ChunkPolicy):
        live = _LiveChunk(policy)
        if entry["kind"] == "diffusion":
            live.sampler = ddpm.DDIMSampler(entry["weights"], _DDIM_STEPS)
        return live
    raise TypeError(f"no live path for {type(policy).__name__}")


class Car(StateModel):
    x: float
    """along the lane (lane units)"""
    y: float
    """across the lane (lane units, + = left)"""
    heading: float
    """rad"""


class BenchState(StateModel):
    """The live car on the forked lane (lengths in lane units)."""
    t: int
    """steps driven"""
    method: str
    noise: float
    car: Car
    trail: list[list[float]]
    """(n, 2): every third position so far"""
    plan: list[list[float]]
    """(m, 2): the current chunk's planned positions (empty for steering methods)"""
    fork: str | None
    """"left" / "right" once past the rock"""
    failure: str | None
    """"rock_hit", "lane_departure" or "timeout" once failed"""
    success: bool


class RockDisk(StateModel):
    x: float
    y: float
    r: float


class BenchScene(StateModel):
    length: float
    x: list[float]
    """(n,): stations along the lane every 0.1"""
    centre: list[float]
    """(n,): centre line's y at each station"""
    left_edge: list[float]
    right_edge: list[float]
    rock: RockDisk
    expert_paths: dict[str, list[list[float]]]
    """"left" / "right" → (m, 2) positions of that demonstrator"""
    band_half_width: float
    methods: dict[str, str]
    """method id → label"""
    chunk_methods: list[str]
    """methods that output position chunks (their plan is drawn)"""



@functools.cache
def _lane_scene() -> dict:
    """The lane, the rock and the demonstrators' paths: the same for every session (driving the
    demonstrations takes a noticeable fraction of a second, so it is done once per process)."""
    w = bw.W0
    xs = np.arange(0.0, w.length + 1e-9, 0.1)
    c, d = bw.centre(xs), bw.fork(xs)
    S, sides = bp.demonstrations()
    paths = {}
    for side, name in ((1.0, "left"), (-1.0, "right")):
        P = S[sides == side][::2]
        paths[name] = [[_r(px), _r(py)] for px, py, _ in P]
    return {
        "length": w.length,
        "x": [_r(v, 2) for v in xs],
        "centre": [_r(v) for v in c],
        "left_edge": [_r(v) for v in c + w.half_width + d],
        "right_edge": [_r(v) for v in c - w.half_width - d],
        "rock": {"x": w.rock_x, "y": _r(bw.centre(w.rock_x)), "r": w.rock_r},
        "expert_paths": paths,
        "band_half_width": 0.12,
        "methods": {m: METHOD_LABELS[m] for m in METHODS},
    }

class BenchSim(Sim):
    id = "bench"
    title = "The imitation bench"
    chapter = 8
    params = {
        "noise": Param("float", 0.08, min=0.0, max=0.15, label="Per-step noise",
                       help="each step the car skids sideways by noise × 0.6 × N(0, 1) lane units"),
        "method": Param("choice", "bc", choices=METHODS, label="Method"),
    }
    evaluation = Evaluate({"episodes": Param("int", 200, min=1, max=2000, label="episodes")})
    labels = METHOD_LABELS
    #: the lane and the policies live beside this module
    sources = ("sims.bench_world", "sims.bench_policies")
    State, Scene = BenchState, BenchScene

    @classmethod
    def config(cls) -> BenchConfig:
        return BenchConfig()

    @classmethod
    def train(cls, progress: ProgressFn = no_progress) -> dict:
        # the page shows the task: name the method being trained, not its id
        models = bp.train_all(cls.config().train,
                              lambda task, done, total: progress(METHOD_LABELS.get(task, task),
                                                                 done, total))
        return {"methods": models}

    def __init__(self, models: Any):
        super().__init__(models)
        self._scene: dict | None = None

    # ---- the static scene ----------------------------------------------------------------
    def scene(self) -> dict:
        if self._scene is None:
            self._scene = self._build_scene()
        return self._scene

    def _build_scene(self) -> dict:
        return {**_lane_scene(),
                "chunk_methods": [m for m in METHODS
                                  if self.models["methods"][m]["kind"] != "steer"]}

    # ---- one live episode -----------------------------------------------------------------
    def _policy(self, method: str):
        return bp.make_policy(self.models["methods"][method])

    def _live_policy(self, method: str):
        """The live car's driver: the method's policy, stepped one car at a time in floats."""
        return _live(self.models["methods"][method])

    def start(self, seed: int) -> None:
        self.seed = seed
        self._noise_rng, self._policy_rng = (
            np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
        # every skid of the episode at once: the same draws, in the same order, as one per step
        self._skids = self._noise_rng.standard_normal(bw.W0.max_steps).tolist()
        self.policy = self._live_policy(self.p["method"])
        x, y, th = bp.start_states(1)
        self.x, self.y, self.th = float(x[0]), float(y[0]), float(th[0])
        self.t = 0
        self.trail = [[_r(self.x), _r(self.y)]]
        self.fork = 0.0
        self.failure: str | None = None
        self.success = False
        self.driving = self.p["method"]

    def on_params(self, changes: dict[str, Any]) -> None:
        if self.p["method"] != self.driving:   # the new driver takes over where the car is
            self.policy = self._live_policy(self.p["method"])
            self.driving = self.p["method"]

    def step(self) -> dict:
        if self.done:
            return self.state()
        w = _W
        x, y, th = self.x, self.y, self.th
        # bw.step_cars, bw.failures and the fork test of bp.drive, for one car in floats
        u = self.policy.act(x, y, th, self._policy_rng)
        thn = th + w.omega_max * _clip1(u)
        xn = x + w.speed * math.cos(thn)
        yn = y + w.speed * math.sin(thn) + self.p["noise"] * w.skid * self._skids[self.t]
        if x < w.rock_x <= xn:
            e = yn - _at(xn, 0)
            self.fork = 1.0 if e > 0 else (-1.0 if e < 0 else 0.0)
        self.x, self.y, self.th = xn, yn, thn
        self.t += 1
        hit = (xn - w.rock_x) * (xn - w.rock_x) + (yn - bw.ROCK_Y) * (yn - bw.ROCK_Y) \
            < w.rock_r ** 2
        departed = abs(yn - _at(xn, 0)) > w.half_width + _at(xn, 3)
        if hit:
            self.failure = "rock_hit"
        elif departed:
            self.failure = "lane_departure"
        elif xn >= w.length:
            self.success = True
        elif self.t >= w.max_steps:
            self.failure = "timeout"
        if self.t % TRAIL_EVERY == 0 or self.done:
            self.trail.append([_r(xn), _r(yn)])
        return self.state()

    @property
    def done(self) -> bool:
        return self.success or self.failure is not None

    def state(self) -> dict:
        return {
            "t": self.t,
            "method": self.p["method"],
            "noise": _r(self.p["noise"], 4),
            "car": {"x": _r(self.x), "y": _r(self.y), "heading": _r(self.th, 4)},
            "trail": self.trail,
            "plan": self.policy.plan,
            "fork": _FORKS.get(self.fork),
            "failure": self.failure,
            "success": self.success,
        }

    def summary(self) -> dict:
        outcome = "success" if self.success else (self.failure or "running")
        return {"outcome": outcome, "method": self.p["method"], "steps": self.t,
                "fork": _FORKS.get(self.fork)}

    # ---- evaluation -----------------------------------------------------------------------
    def evaluate(self, *, progress: ProgressFn = no_progress, noise: float = 0.08,
                 episodes: int = 200, seed: int = 0, **_: Any) -> dict:
        out = {}
        for i, m in enumerate(METHODS):
            ep = bp.drive(self._policy(m), episodes, noise, seed)
            out[m] = {"success_rate": _r(ep.success.mean(), 4),
                      "rock_hit_rate": _r(ep.hit.mean(), 4),
                      "lane_departure_rate": _r(ep.departed.mean(), 4),
                      "left_fraction": _r((ep.fork > 0).mean(), 4),
                      "right_fraction": _r((ep.fork < 0).mean(), 4)}
            progress("evaluate", i + 1, len(METHODS), {"method": m, **out[m]})
        return {"noise": _r(noise, 4), "episodes": episodes, "seed": seed, "methods": out}
