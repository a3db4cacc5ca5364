"""Chapter 3 — two good demos, one rock: mean regression drives into it, a generative policy
goes around.

The world (normalised units): cars drive down a straight road at one step per 1/48 of its
length; the lateral position y ∈ [−1, 1] changes by ``u·u_max`` per step plus a little
noise, with the steering command u ∈ [−1, 1]. A rock sits on the centre line three quarters
of the way down; a car whose |y| is under the rock's half-width plus its own as it passes
crashes.

Two demonstrators drive the road: they keep the lane until the fork, then one always swerves
left and the other always right (50/50), each to ±0.6. Both policies see the same
observation (how far down the road, y) and predict the same thing — a chunk of the next 16
steering commands — and the same driver executes the first 8 before asking again (Diffusion
Policy's T_p = 16, T_a = 8). They differ only in how they were trained on those demos:

* ``mean``: an MLP fitted by MSE. Where the demos branch the best single chunk under squared
  error is the average of "swerve left" and "swerve right": straight on.
* ``multimodal``: a mixture density network (Bishop 1994) over chunks: K Gaussian components
  whose weights, means and spreads depend on the observation, fitted by maximum likelihood.
  Nobody tells it there are two demonstrators; where the demos branch, two components take
  the two swerves. Each plan samples a component, so a car commits to one swerve; executing
  part of it takes the car to where only that swerve was demonstrated. (Chapter 7's
  diffusion policy is the other way to the same end; ``denoise`` and ``bench`` use it.)

The demonstrators split at a step where the driver re-plans (24) and the rock comes 12 steps
later: a car that plans "straight on" there is still on the centre line at the next re-plan,
too late to get around. The policies are trained on the (observation, next chunk) pairs of
the steps at which the driver asks them. The driver below never looks at which policy it
executes.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from .base import Evaluate, Param, ProgressFn, Sim, StateModel, no_progress
from .learn.gmm import MDNConfig, NumpyMDN, train_mdn
from .learn.nets import FitConfig, NumpyMLP, fit, mlp, to_weights

POLICIES = ("mean", "multimodal")


@dataclass(frozen=True)
class RockConfig:
    """The world, the demonstrators and the training recipe (its repr keys the model cache)."""
    steps: int = 48
    """steps from the start to the end of the road"""
    rock_step: int = 36
    """the step at which a car is level with the rock"""
    rock_half_length: int = 1
    """the rock spans rock_step ± this many steps"""
    rock_half_width: float = 0.25
    """lateral half-width of the rock"""
    car_half_width: float = 0.05
    u_max: float = 0.06
    """lateral move per step at full steering"""
    noise: float = 0.004
    """σ of the lateral disturbance per step"""
    start_spread: float = 0.03
    """σ of the starting lateral position"""
    fork_step: int = 24
    """where the demonstrators begin to swerve"""
    swerve_end_step: int = 33
    """where their target offset reaches ±swerve"""
    swerve: float = 0.6
    """the demonstrated lateral offset past the rock (left −, right +)"""
    gain: float = 0.6
    """demonstrators close this share of the gap to their target each step"""
    horizon: int = 16
    """T_p: steering commands per predicted chunk"""
    execute: int = 8
    """T_a: commands executed before the policy is asked again"""
    n_demos: int = 400
    """demonstrated drives (the two demonstrators alternate)"""
    hidden: int = 64
    """width of both networks (two tanh layers)"""
    mse_epochs: int = 100
    components: int = 3
    """K, the mixture's components (more than the two swerves: it must find them itself)"""
    mdn_iters: int = 1200
    """Adam steps of the mixture's fit (minibatches of 256)"""
    min_sigma: float = 0.02
    """floor of each component's spread (steering units), for a stable likelihood"""
    seed: int = 0


CFG = RockConfig()


# ---- the world ------------------------------------------------------------------------------

def observe(step: np.ndarray, y: np.ndarray, cfg: RockConfig = CFG) -> np.ndarray:
    """(n, 2): progress down the road in [−1, 1] and the lateral position (scaled by 1/0.3
    so that the demonstrated offsets span a unit-sized range)."""
    return np.stack([2.0 * step / cfg.steps - 1.0, y / 0.3], axis=-1)


def move(y: np.ndarray, u: np.ndarray, rng: np.random.Generator, cfg: RockConfig = CFG):
    """One step of lateral motion with the executed command u (n,)."""
    return np.clip(y + cfg.u_max * np.clip(u, -1, 1) + cfg.noise * rng.standard_normal(len(y)),
                   -1.0, 1.0)


def hits_rock(step_after: int, y: np.ndarray, cfg: RockConfig = CFG) -> np.ndarray:
    return (abs(step_after - cfg.rock_step) <= cfg.rock_half_length) & \
        (np.abs(y) < cfg.rock_half_width + cfg.car_half_width)


def demonstrator_target(step: np.ndarray, side: np.ndarray, cfg: RockConfig = CFG) -> np.ndarray:
    """Lateral target: the centre line, then a smooth swerve to side·swerve past the fork."""
    z = np.clip((step - cfg.fork_step) / (cfg.swerve_end_step - cfg.fork_step), 0.0, 1.0)
    return side * cfg.swerve * z * z * (3 - 2 * z)


def demonstrator(step: np.ndarray, y: np.ndarray, side: np.ndarray, cfg: RockConfig = CFG):
    """Each demonstrator steers toward its own target, whichever side the car is on now."""
    gap = demonstrator_target(step + 1, side, cfg) - y
    return np.clip(cfg.gain * gap / cfg.u_max, -1.0, 1.0)


def demonstrations(cfg: RockConfig, rng: np.random.Generator):
    """Drives by the two demonstrators: states (n, steps, 2 = [step, y]), commands (n, steps)
    and which side each drive went (n,)."""
    n = cfg.n_demos
    side = np.where(np.arange(n) % 2 == 0, -1.0, 1.0)      # the two take turns: exactly 50/50
    y = cfg.start_spread * rng.standard_normal(n)
    S, U = [], []
    for k in range(cfg.steps):
        step = np.full(n, k)
        u = demonstrator(step, y, side, cfg)
        S.append(np.stack([step, y], axis=1))
        U.append(u)
        y = move(y, u, rng, cfg)
    return np.stack(S, axis=1), np.stack(U, axis=1), side


def chunks(U: np.ndarray, horizon: int) -> np.ndarray:
    """(n, steps) commands → (n, steps, horizon): the next ``horizon`` from every step
    (past the end of the road the last command repeats)."""
    pad = np.concatenate([U, np.repeat(U[:, -1:], horizon, axis=1)], axis=1)
    return np.stack([pad[:, k:k + horizon] for k in range(U.shape[1])], axis=1)


# ---- the two policies: observation (n, 2) → chunk (n, horizon) -------------------------------

class MeanPolicy:
    """The MSE regressor: one chunk per observation."""

    def __init__(self, weights: list):
        self.net = NumpyMLP(weights)

    def __call__(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return np.minimum(np.maximum(self.net(obs), -1.0), 1.0)     # np.clip, without its wrapper


class MixturePolicy:
    """The mixture density network (``sims.learn.gmm``): per observation, pick a component by
    its weight and sample a chunk from it."""

    def __init__(self, weights: dict):
        self.mdn = NumpyMDN(weights)

    def __call__(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``clip(NumpyMDN.sample(obs, rng))`` to the bit (a test checks it), at a third of
        its cost: the component is picked in Python floats, and only the picked component's
        spread is computed."""
        mdn = self.mdn
        K, d = mdn.K, mdn.d
        noise = rng.standard_normal((len(obs), d + 1))
        out = mdn.net(obs)
        logits = out[:, :K]
        pi = np.exp(logits - logits.max(1, keepdims=True))
        pi /= pi.sum(1, keepdims=True)
        picked = []
        for w, z in zip(pi.tolist(), noise[:, 0].tolist()):
            u = 0.5 * (1 + math.erf(z / _SQRT2))      # Φ(z): the inverse CDF's uniform
            k, below = 0, 0.0
            for j in range(K - 1):                 # k = #{j < K − 1 : u > w_0 + … + w_j}
                below += w[j]
                k += u > below
            picked.append(k)
        rows, k_ = np.arange(len(obs)), np.array(picked)
        mu = out[:, K:K + K * d].reshape(-1, K, d)[rows, k_]
        raw = out[:, K + K * d:].reshape(-1, K, d)[rows, k_]
        y = mu + (np.logaddexp(0.0, raw) + mdn.min_std) * noise[:, 1:]
        return np.minimum(np.maximum(y, -1.0), 1.0)


_SQRT2 = math.sqrt(2)


class Drive:
    """A batch of cars driven by one chunk policy: re-plan every ``execute`` steps."""

    def __init__(self, policy, n: int, rng: np.random.Generator, cfg: RockConfig = CFG):
        self.policy, self.rng, self.cfg = policy, rng, cfg
        self.k = 0
        self.y = cfg.start_spread * rng.standard_normal(n)
        self.crashed = np.zeros(n, bool)
        self.stopped_at = np.full(n, -1)      # the step at which each crashed car hit the rock
        self.plan = np.zeros((n, cfg.horizon))
        self.commands = np.zeros((n, cfg.steps))

    @property
    def done(self) -> bool:
        return self.k >= self.cfg.steps

    def step(self) -> None:
        c = self.cfg
        i = self.k % c.execute
        if i == 0:
            self.plan = self.policy(observe(np.full(len(self.y), self.k), self.y, c), self.rng)
        u = np.where(self.crashed, 0.0, self.plan[:, i])
        self.commands[:, self.k] = u
        y = move(self.y, u, self.rng, c)
        self.y = np.where(self.crashed, self.y, y)       # a crashed car stays where it hit
        self.k += 1
        hit = ~self.crashed & hits_rock(self.k, self.y, c)
        self.stopped_at[hit] = self.k
        self.crashed |= hit

    def planned_path(self) -> np.ndarray:
        """(n, m): where the rest of the current plan would take each car (noise-free)."""
        c = self.cfg
        i = self.k % c.execute
        if i == 0 or self.done:
            return np.zeros((len(self.y), 0))
        rest = self.plan[:, i:c.execute]
        return self.y[:, None] + c.u_max * np.cumsum(rest, axis=1)


class LiveDrive:
    """``Drive`` for the live run's few cars, in Python floats: the same draws from ``rng``
    and the same arithmetic in the same order, so its cars follow ``Drive``'s exactly (the
    contract suite checks it) at a fraction of the cost of many tiny numpy operations. The
    policy is still asked in numpy, once per chunk."""

    def __init__(self, policy, n: int, rng: np.random.Generator, cfg: RockConfig = CFG):
        self.policy, self.rng, self.cfg = policy, rng, cfg
        self.k = 0
        self.y = (cfg.start_spread * rng.standard_normal(n)).tolist()
        self.crashed = [False] * n
        self.stopped_at = [-1] * n
        self.plan = [[0.0] * cfg.horizon for _ in range(n)]

    @property
    def done(self) -> bool:
        return self.k >= self.cfg.steps

    def step(self) -> None:
        c = self.cfg
        n, i = len(self.y), self.k % c.execute
        if i == 0:
            obs = observe(np.full(n, self.k), np.array(self.y), c)
            self.plan = self.policy(obs, self.rng).tolist()
        z = self.rng.standard_normal(n).tolist()  # drawn for every car, as ``move`` does
        self.k += 1
        near = abs(self.k - c.rock_step) <= c.rock_half_length
        reach = c.rock_half_width + c.car_half_width
        for j in range(n):
            if self.crashed[j]:              # a crashed car stays where it hit
                continue
            u = min(max(self.plan[j][i], -1.0), 1.0)
            y = min(max(self.y[j] + c.u_max * u + c.noise * z[j], -1.0), 1.0)
            self.y[j] = y
            if near and abs(y) < reach:
                self.crashed[j], self.stopped_at[j] = True, self.k

    def planned_path(self) -> list[list[float]]:
        """(n, m) as ``Drive.planned_path``, rounded to 3 places as the frame sends it."""
        c = self.cfg
        i = self.k % c.execute
        if i == 0 or self.done:
            return [[] for _ in self.y]
        out = []
        for y, plan in zip(self.y, self.plan):
            total, row = 0.0, []
            for u in plan[i:c.execute]:
                total += u
                row.append(round((y + c.u_max * total) * 1e3) / 1e3)
            out.append(row)
        return out


def rock_passes(drive: Drive | LiveDrive, cfg: RockConfig = CFG) -> dict:
    """left / right = share of cars that passed the rock on that side without crashing."""
    crashed, y = np.asarray(drive.crashed), np.asarray(drive.y)
    ok = ~crashed
    return {"crash_rate": round(float(crashed.mean()), 4),
            "left_fraction": round(float((ok & (y < 0)).mean()), 4),
            "right_fraction": round(float((ok & (y > 0)).mean()), 4)}


# ---- training -------------------------------------------------------------------------------

def train_models(cfg: RockConfig = CFG, progress: ProgressFn = no_progress) -> dict:
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    S, U, side = demonstrations(cfg, rng)
    # the driver asks for a plan every `execute` steps, so the (observation, chunk) pairs
    # are taken at those steps of every demo
    asked = np.arange(0, cfg.steps, cfg.execute)
    obs = observe(S[:, asked, 0], S[:, asked, 1], cfg).reshape(-1, 2)          # (n·|asked|, 2)
    target = chunks(U, cfg.horizon)[:, asked].reshape(-1, cfg.horizon)        # (n·|asked|, H)
    total = cfg.mse_epochs + 1
    reg = mlp(2, cfg.horizon, hidden=cfg.hidden, layers=2, seed=cfg.seed)
    fit(reg, obs, target, FitConfig(epochs=cfg.mse_epochs, lr=3e-3, seed=cfg.seed),
        on_epoch=lambda e, n: progress("train policies", e, total))
    mdn = train_mdn(obs, target, MDNConfig(components=cfg.components, hidden=cfg.hidden,
                                           layers=2, iters=cfg.mdn_iters, lr=3e-3,
                                           min_std=cfg.min_sigma, seed=cfg.seed))
    progress("train policies", total, total)
    shown = np.concatenate([np.flatnonzero(side < 0)[:6], np.flatnonzero(side > 0)[:6]])
    return {"mean": to_weights(reg), "multimodal": mdn,
            "demo_paths": [[round(float(v), 4) for v in S[i, :, 1]] for i in shown],
            "demo_sides": [int(side[i]) for i in shown],
            "demo_swerve_commands": demo_swerve_commands(U, side, cfg),
            "train_seconds": round(time.perf_counter() - t0, 2)}


def demo_swerve_commands(U: np.ndarray, side: np.ndarray, cfg: RockConfig) -> list[float]:
    """The two demonstrated swerves: each demonstrator's mean command from the fork to the rock."""
    w = U[:, cfg.fork_step:cfg.rock_step].mean(axis=1)
    return [round(float(w[side < 0].mean()), 4), round(float(w[side > 0].mean()), 4)]


# ---- the sim --------------------------------------------------------------------------------

class RockState(StateModel):
    """The cars of one run (lateral positions in road half-widths, + = left)."""
    step: int
    """steps driven (0 … steps)"""
    y: list[float]
    """lateral position of each car, (cars,)"""
    crashed: list[bool]
    """(cars,): hit the rock or left the road"""
    at: list[int]
    """(cars,): the step each car is at (a crashed car stays where it stopped)"""
    plan: list[list[float]]
    """(cars, m): where the rest of each car's current plan takes it, m < execute"""
    replanned: bool
    """the cars chose a new chunk at this step"""
    policy: str


class RockRect(StateModel):
    step: int
    half_length: float
    """in steps"""
    half_width: float
    """in road half-widths"""


class RockScene(StateModel):
    steps: int
    road_half_width: float
    car_half_width: float
    rock: RockRect
    fork_step: int
    """where the two demonstrators part"""
    horizon: int
    """steps per planned chunk"""
    execute: int
    """steps of each chunk executed before re-planning"""
    demo_paths: list[list[float]]
    """(demos, steps + 1): lateral positions of a few demonstrations"""
    demo_sides: list[int]
    """(demos,): +1 = passed left, −1 = right"""


class RockSim(Sim):
    id = "rock"
    title = "Two good demos, one rock"
    chapter = 3
    params = {
        "policy": Param("choice", "mean", choices=POLICIES, label="Policy",
                        help="mean regression (MSE) or a multimodal policy (a mixture density network)"),
        "cars": Param("int", 6, min=1, max=12, label="Cars per run"),
    }
    evaluation = Evaluate({"episodes": Param("int", 200, min=1, max=2000, label="cars")},
                          what="{episodes} cars")
    labels = {"mean": "Mean regression", "multimodal": "Multimodal"}
    State, Scene = RockState, RockScene

    @classmethod
    def config(cls) -> RockConfig:
        return CFG

    @classmethod
    def train(cls, progress: ProgressFn = no_progress) -> dict:
        return train_models(CFG, progress)

    def __init__(self, models: dict):
        super().__init__(models)
        self.cfg = CFG
        self.policies: dict[str, Callable[[np.ndarray, np.random.Generator], np.ndarray]] = {
            "mean": MeanPolicy(models["mean"]),
                         "multimodal": MixturePolicy(models["multimodal"])}

    def scene(self) -> dict:
        c = self.cfg
        return {
            "steps": c.steps, "road_half_width": 1.0, "car_half_width": c.car_half_width,
            "rock": {"step": c.rock_step, "half_length": c.rock_half_length + 0.5,
                     "half_width": c.rock_half_width},
            "fork_step": c.fork_step, "horizon": c.horizon, "execute": c.execute,
            "demo_paths": self.models["demo_paths"], "demo_sides": self.models["demo_sides"],
        }

    def start(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.running = self.p["policy"]
        # both params take effect at the next reset (a run keeps its cars and policy)
        self.drive = LiveDrive(self.policies[self.running], self.p["cars"], self.rng, self.cfg)

    def step(self) -> dict:
        if not self.done:
            self.drive.step()
        return self.state()

    def state(self) -> dict:
        d = self.drive
        k = d.k
        return {
            # round(v·10⁴)/10⁴ is numpy's rounding, so frames match the vectorised ``Drive``'s
            "step": k, "y": [round(y * 1e4) / 1e4 for y in d.y],
            "crashed": list(d.crashed),
            "at": [s if s >= 0 else k for s in d.stopped_at],
            "plan": d.planned_path(),
            "replanned": k % self.cfg.execute == 0,
            "policy": self.running,
        }

    @property
    def done(self) -> bool:
        return self.drive.done

    def summary(self) -> dict:
        s = rock_passes(self.drive, self.cfg)
        n = len(self.drive.y)
        return {"cars": n, "crashed": sum(self.drive.crashed),
                "left": int(round(s["left_fraction"] * n)),
                "right": int(round(s["right_fraction"] * n)), "policy": self.running}

    def mean_action_at_rock(self) -> float:
        """The MSE policy's mean command from the fork to the rock, planned on the centre line
        at the last re-plan before the fork (the decision the demos disagree on)."""
        c = self.cfg
        k = (c.fork_step // c.execute) * c.execute
        chunk = self.policies["mean"](observe(np.array([k]), np.zeros(1), c),
                                      np.random.default_rng(0))[0]
        lo, hi = c.fork_step - k, min(c.rock_step - k, c.horizon)
        return float(chunk[lo:hi].mean())

    def evaluate(self, *, progress: ProgressFn = no_progress, episodes: int = 200,
                 seed: int = 0, **_) -> dict:
        methods = {}
        for i, name in enumerate(POLICIES):
            drive = Drive(self.policies[name], episodes, np.random.default_rng([seed, i]),
                          self.cfg)
            while not drive.done:
                drive.step()
            w = drive.commands[:, self.cfg.fork_step:self.cfg.rock_step].mean(axis=1)
            methods[name] = {**rock_passes(drive, self.cfg),
                             "mean_abs_swerve_command": round(float(np.abs(w).mean()), 4)}
            progress("evaluate", i + 1, len(POLICIES))
        return {"episodes": episodes, "methods": methods,
                "mean_action_at_rock": round(self.mean_action_at_rock(), 4),
                "demo_modes": self.models["demo_swerve_commands"],
                "units": "steering command, ±1 = full lateral speed"}
