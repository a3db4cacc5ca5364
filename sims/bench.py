"""Chapter 8, the imitation bench: a winding lane forks around a rock; the car skids a little
every step; six learned policies drive it.

Two demonstrators drove the lane without noise, one always taking the left fork, one the right.
From those demonstrations (and, for the DAgger variants, from states their own driving reached,
labelled by a queried demonstrator) every method learns a policy; the lane below never asks
which method is driving. What emerges (``evaluate`` measures it):

* BC (an MSE steering regressor on the clean demos) never saw a car off the line, so nothing
  brings it back after a skid: it drifts out of the lane, and where the branches are still close
  it lands between them, on the rock.
* DAgger (the same regressor, plus the states it reached, relabelled) learns to recover and stays
  in the lane, but each queried demonstrator answers with its own fork, so before the rock its
  labels are "hard left" and "hard right" at the same states: their mean is straight ahead,
  into the rock.
* Diffusion (a DDPM over chunks of future positions, followed by the car's position servo) picks
  one fork per sample and commits to it; positions, unlike steering, need no recovery data.
* Extras: a 2-component mixture density net and an ACT-style CVAE over the same chunks, and a
  diffusion policy trained on DAgger-relabelled chunks.
"""
from __future__ import annotations

import hashlib
import inspect
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import bench_policies as bp
from . import bench_world as bw
from .base import CommandError, Param, ProgressFn, Sim, no_progress

METHODS = ("bc", "dagger", "diffusion", "gmm", "cvae", "diffusion_dagger")
METHOD_LABELS = {"bc": "BC", "dagger": "DAgger", "diffusion": "Diffusion",
                 "gmm": "Gaussian mixture", "cvae": "CVAE (ACT)",
                 "diffusion_dagger": "Diffusion + DAgger"}
#: the trail in a frame keeps every TRAIL_EVERY-th position
TRAIL_EVERY = 3


def _code_hash() -> str:
    """The policies and world live beside this module; their source is part of the cache key."""
    h = hashlib.sha256()
    for mod in (bw, bp):
        h.update(inspect.getsource(mod).encode())
    return h.hexdigest()[:16]


@dataclass(frozen=True)
class BenchConfig:
    """What the bench's models depend on."""
    train: bp.TrainConfig = field(default_factory=bp.TrainConfig)
    """how the six policies are trained"""
    world: bw.World = bw.W0
    """the lane, the rock and the car"""
    code: str = field(default_factory=_code_hash)
    """hash of sims/bench_world.py and sims/bench_policies.py"""


def _r(v: float, nd: int = 3) -> float:
    return round(float(v), nd)


class BenchSim(Sim):
    id = "bench"
    title = "The imitation bench"
    chapter = 8
    params = {
        "noise": Param("float", 0.05, min=0.0, max=0.2, label="Per-step noise",
                       help="each step the car skids sideways by noise × 0.6 × N(0, 1) lane units"),
        "method": Param("choice", "bc", choices=METHODS, label="Method"),
    }

    @classmethod
    def config(cls) -> BenchConfig:
        return BenchConfig()

    @classmethod
    def train(cls, progress: ProgressFn = no_progress) -> dict:
        models = bp.train_all(cls.config().train, progress)
        return {"methods": models}

    def __init__(self, models: Any):
        super().__init__(models)
        self._scene = None
        self.reset(dict(self.p), 0)

    # ---- the static scene ----------------------------------------------------------------
    def scene(self) -> dict:
        if self._scene is None:
            self._scene = self._build_scene()
        return self._scene

    def _build_scene(self) -> dict:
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
            "chunk_methods": [m for m in METHODS
                              if self.models["methods"][m]["kind"] != "steer"],
        }

    # ---- one live episode -----------------------------------------------------------------
    def _policy(self, method: str):
        return bp.make_policy(self.models["methods"][method])

    def reset(self, params: dict[str, Any], seed: int) -> dict:
        self.p = dict(params)
        self.seed = seed
        self._noise_rng, self._policy_rng = (
            np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
        self.policy = self._policy(self.p["method"])
        self.policy.begin(1)
        x, y, th = bp.start_states(1)
        self.x, self.y, self.th = x, y, th
        self.t = 0
        self.trail = [[_r(x[0]), _r(y[0])]]
        self.fork = 0.0
        self.failure: str | None = None
        self.success = False
        return self.state()

    def set_params(self, params: dict[str, Any]) -> None:
        switch = "method" in params and params["method"] != self.p["method"]
        self.p.update(params)
        if switch:   # the new driver takes over where the car is
            self.policy = self._policy(self.p["method"])
            self.policy.begin(1)

    def step(self) -> dict:
        if self.done:
            return self.state()
        w = bw.W0
        u = self.policy.act(self.x, self.y, self.th, self._policy_rng)
        xn, yn, thn = bw.step_cars(self.x, self.y, self.th, u, self.p["noise"], self._noise_rng)
        if self.x[0] < w.rock_x <= xn[0]:
            self.fork = float(np.sign(yn[0] - bw.centre(xn[0])))
        self.x, self.y, self.th = xn, yn, thn
        self.t += 1
        departed, hit = bw.failures(xn, yn)
        if hit[0]:
            self.failure = "rock_hit"
        elif departed[0]:
            self.failure = "lane_departure"
        elif xn[0] >= w.length:
            self.success = True
        elif self.t >= w.max_steps:
            self.failure = "timeout"
        if self.t % TRAIL_EVERY == 0 or self.done:
            self.trail.append([_r(xn[0]), _r(yn[0])])
        return self.state()

    @property
    def done(self) -> bool:
        return self.success or self.failure is not None

    def _plan(self) -> list:
        plan = getattr(self.policy, "plan", None)
        if plan is None:
            return []
        xs = self.policy.plan_x0[0] + bw.CHUNK_DX * np.arange(1, bw.CHUNK_H + 1)
        ys = bw.centre(xs) + plan[0] * bw.CHUNK_SCALE
        return [[_r(a), _r(b)] for a, b in zip(xs, ys)]

    def state(self) -> dict:
        return {
            "t": self.t,
            "method": self.p["method"],
            "noise": _r(self.p["noise"], 4),
            "car": {"x": _r(self.x[0]), "y": _r(self.y[0]), "heading": _r(self.th[0], 4)},
            "trail": self.trail,
            "plan": self._plan(),
            "fork": {1.0: "left", -1.0: "right"}.get(self.fork),
            "failure": self.failure,
            "success": self.success,
        }

    def summary(self) -> dict:
        outcome = "success" if self.success else (self.failure or "running")
        return {"outcome": outcome, "method": self.p["method"], "steps": self.t,
                "fork": {1.0: "left", -1.0: "right"}.get(self.fork)}

    # ---- evaluation -----------------------------------------------------------------------
    def evaluate(self, *, progress: ProgressFn = no_progress, noise: float = 0.05,
                 episodes: int = 100, seed: int = 0, **_: Any) -> dict:
        if episodes < 1:
            raise CommandError("episodes must be at least 1")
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
