"""Chapter 7 — denoising into a mode: a DDPM over a two-peaked demonstrated action.

The scene is a single decision (the car at the rock, say): half the demonstrators steer
left, half steer right, so the demonstrated steering has two narrow peaks at ±18° (±0.6 once
normalised by the 30° steering range into [−1, 1], where DDPM clips x̂₀). Two models are
trained on the same demos:

* a diffusion model: ε-prediction with the cosine schedule (T = 100, ``sims/learn/ddpm.py``);
  sampling starts each candidate from pure noise and denoises it step by step (DDPM's
  ancestral sampler, or deterministic DDIM in fewer steps);
* a mean-regression policy: a small MLP fitted by MSE to the same (observation, action)
  pairs. The observation is the scene, identical for every demo, so MSE can only learn the
  demos' average — the blue line, between the peaks, where no demonstrator ever steered.

Live: every episode drops ``count`` candidates at x_T ~ N(0, 1) and streams one frame per
reverse step until they have landed; the landed batch rests for ``HOLD_FRAMES`` frames
(1.5 s at the widget's 30 frames a second), then the next batch drops. ``sample`` drops one
at once and the page plays it (``then_run``). Nothing here knows where the peaks are except
the demo generator and the metrics.

Metrics (``evaluate``): *near mode* = within 0.2 of a demonstrated peak (|a ∓ 0.6| < 0.2);
*valley* = |a| < 0.2, the dead zone around the mean between the peaks; left / right = the
share of samples that landed left / right of the valley (a ≤ −0.2 / a ≥ 0.2), so an action
in the valley — the mean regressor's — counts as neither. Every run is seeded by the seed,
the sampler and the step count alone: the same settings give the same numbers in any row.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .base import Command, Evaluate, Param, ProgressFn, Sim, StateModel, no_progress
from .learn import ddpm
from .learn.nets import FitConfig, NumpyMLP, fit, mlp, to_weights

HOLD_FRAMES = 45                 # frames a landed batch rests before the next one drops
DEFAULT_STEPS = {"ddpm": 100, "ddim": 10}
NEAR = 0.2                       # "near a mode": within this of a demonstrated peak
VALLEY = 0.2                     # "in the valley": |a| below this (around the mean, 0)


@dataclass(frozen=True)
class DenoiseConfig:
    """The demonstrations and the training recipe (its repr keys the model cache)."""
    n_demos: int = 2000
    """demonstrated actions (one decision each)"""
    max_steer_deg: float = 30.0
    """steering range: actions are normalised by it into [−1, 1]"""
    mode_deg: float = 18.0
    """the two demonstrators steer −mode / +mode degrees (±0.6 normalised)"""
    spread_deg: float = 1.5
    """each demonstrator's jitter (σ, degrees; 0.05 normalised)"""
    T: int = 100
    """diffusion training steps"""
    net: ddpm.EpsNetConfig = field(default_factory=lambda: ddpm.EpsNetConfig(
        hidden=64, layers=3, iters=2500, batch_size=512, lr=3e-3, seed=0))
    """the ε-network and its training"""
    mse_epochs: int = 40
    """epochs of the mean-regression fit"""
    kde_bandwidth: float = 0.03
    """smoothing of the drawn demo density (normalised units)"""
    seed: int = 0


CFG = DenoiseConfig()


# ---- the demonstrations ---------------------------------------------------------------------

def demo_actions(cfg: DenoiseConfig, rng: np.random.Generator) -> np.ndarray:
    """(N,) normalised steering: each demo comes from the left or the right demonstrator."""
    side = np.where(rng.random(cfg.n_demos) < 0.5, -1.0, 1.0)
    deg = side * cfg.mode_deg + cfg.spread_deg * rng.standard_normal(cfg.n_demos)
    return np.clip(deg / cfg.max_steer_deg, -1.0, 1.0)


def modes(cfg: DenoiseConfig = CFG) -> tuple[float, float]:
    m = cfg.mode_deg / cfg.max_steer_deg
    return -m, m


def kde(samples: np.ndarray, grid: np.ndarray, bandwidth: float) -> np.ndarray:
    """Gaussian kernel density estimate of 1-D samples on a grid (integrates to ~1)."""
    z = (grid[:, None] - samples[None, :]) / bandwidth
    return np.exp(-0.5 * z * z).sum(axis=1) / (len(samples) * bandwidth * np.sqrt(2 * np.pi))


def landing_counts(a: np.ndarray, cfg: DenoiseConfig = CFG) -> dict:
    """How many final actions a (n,) are near a mode, in the valley, left, right."""
    lo, hi = modes(cfg)
    near = np.minimum(np.abs(a - lo), np.abs(a - hi)) < NEAR
    return {"near_mode": int(near.sum()), "valley": int((np.abs(a) < VALLEY).sum()),
            "left": int((a <= -VALLEY).sum()), "right": int((a >= VALLEY).sum())}


def landing_stats(a: np.ndarray, cfg: DenoiseConfig = CFG) -> dict:
    """The same as shares: {near_mode_fraction, valley_fraction, left_fraction, right_fraction}."""
    return {f"{k}_fraction": round(v / len(a), 4) for k, v in landing_counts(a, cfg).items()}


# ---- training -------------------------------------------------------------------------------

def train_models(cfg: DenoiseConfig = CFG, progress: ProgressFn = no_progress) -> dict:
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    a = demo_actions(cfg, rng)                                   # (N,)
    schedule = ddpm.Schedule(cfg.T)
    total = cfg.net.iters + cfg.mse_epochs
    eps_net = ddpm.train_eps_net(a[:, None], None, cfg.net, schedule,
                                 progress=lambda i, n: progress("train denoiser", i, total))
    # mean regression: observation (the scene, the same for every demo) → action, by MSE
    obs = np.ones((len(a), 1))
    reg = mlp(1, 1, hidden=8, layers=1, seed=cfg.seed)
    fit(reg, obs, a[:, None], FitConfig(epochs=cfg.mse_epochs, lr=1e-2, seed=cfg.seed),
        on_epoch=lambda e, n: progress("train denoiser", cfg.net.iters + e, total))
    grid = np.linspace(-1, 1, 161)
    return {"eps_net": eps_net, "mse": to_weights(reg),
            "demo_mean": float(a.mean()),
            "density": [round(float(v), 4) for v in kde(a, grid, cfg.kde_bandwidth)],
            "grid": [round(float(v), 4) for v in grid],
            "train_seconds": round(time.perf_counter() - t0, 2)}


# ---- the live batch: ``ddpm.denoise_step`` with its constants worked out once ------------------

class LiveSteps:
    """The reverse steps of one live batch: ``ddpm.denoise_step`` (the ε-network, then
    ``Schedule.ddpm_step`` or ``ddim_step``) with every per-step scalar worked out once per
    batch and the arrays updated in place — the same operations on the same values in the
    same order, so the same numbers (a test checks it), at a fraction of the numpy calls.
    Read-only once built: one per net, sampler and timesteps serves every episode
    (``live_steps``)."""

    def __init__(self, net: ddpm.NumpyEpsNet, schedule: ddpm.Schedule, timesteps: np.ndarray,
                 sampler: str):
        if sampler not in ddpm.SAMPLERS:
            raise ValueError(f"sampler must be one of {ddpm.SAMPLERS}, got {sampler!r}")
        assert net.c == 0, "the live batch has no conditioning"
        self.net, self.schedule = net, schedule      # what it was built from
        self.sampler, self.clip = sampler, schedule.clip_sample
        # SiLU(h) = h·(½ + ½·tanh(½h)) = u·(1 + tanh u) with u = ½h, exactly (halving is
        # exact in binary floating point), so every layer but the head is built to give u:
        # its weights and bias halved, which halves each product and sum exactly
        self.w_x = net.W_x[0] * 0.5 if net.d == 1 else None  # x (n, 1) @ W_x is x · W_x[0]
        self.W_x = net.W_x * 0.5
        self.layers = [(W * 0.5, b * 0.5) for W, b in zip(net.Ws[1:-1], net.bs[1:-1])]
        self.head = (net.Ws[-1], net.bs[-1])
        ts = [int(t) for t in timesteps]
        self.steps = []
        for i, t in enumerate(ts):
            prev_t = ts[i + 1] if i + 1 < len(ts) else -1
            ab_t, ab_p = schedule._abar(t), schedule._abar(prev_t)
            if sampler == "ddpm":                            # Schedule.ddpm_step's scalars
                alpha_t = ab_t / ab_p
                beta_t = 1 - alpha_t
                coef = ((math.sqrt(ab_p) * beta_t / (1 - ab_t)),
                        (math.sqrt(alpha_t) * (1 - ab_p) / (1 - ab_t)),
                        math.sqrt(max((1 - ab_p) / (1 - ab_t) * beta_t, 1e-20)) if t > 0 else None)
            else:                                            # Schedule.ddim_step's
                coef = (math.sqrt(ab_p), math.sqrt(1 - ab_p), None)
            self.steps.append((net.first_bias[t] * 0.5, math.sqrt(1 - ab_t), math.sqrt(ab_t),
                               coef))

    def __call__(self, k: int, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """x_t → x_prev at the batch's step ``k`` (x (n, d) float64, not changed)."""
        half_bias, s_eps, s_ab, (c0, c1, sd) = self.steps[k]
        u = x * self.w_x if self.w_x is not None else x @ self.W_x
        u += half_bias                                       # NumpyEpsNet.__call__, halved
        for W, b in self.layers:
            a = np.tanh(u)
            a += 1.0
            a *= u                                           # SiLU of the layer's input
            u = a @ W
            u += b
        a = np.tanh(u)
        a += 1.0
        a *= u
        W, b = self.head
        eps = a @ W
        eps += b                                             # ε̂ (n, d)
        x0 = eps * s_eps                                     # Schedule.predict_x0
        np.subtract(x, x0, out=x0)
        x0 /= s_ab
        np.maximum(x0, -self.clip, out=x0)
        np.minimum(x0, self.clip, out=x0)
        if self.sampler == "ddim":                           # √ᾱ_p·x̂0 + √(1−ᾱ_p)·ε̂
            x0 *= c0
            eps *= c1
            x0 += eps
            return x0
        x0 *= c0                                             # the posterior mean ...
        x0 += c1 * x
        if sd is None:
            return x0
        z = rng.standard_normal(np.shape(x))                 # ... plus fixed_small noise
        z *= sd
        x0 += z
        return x0


_live: dict[tuple, tuple[list[int], LiveSteps, list[float]]] = {}


def live_steps(net: ddpm.NumpyEpsNet, schedule: ddpm.Schedule, steps: int,
               sampler: str) -> tuple[list[int], LiveSteps, list[float]]:
    """A live batch's timesteps, ``LiveSteps`` and noise level per step, built once per net,
    schedule, steps and sampler (read-only; a class's batches land and drop all the time)."""
    key = (id(net), id(schedule), steps, sampler)
    held = _live.get(key)
    if held is None or held[1].net is not net or held[1].schedule is not schedule:
        timesteps = schedule.set_timesteps(steps)
        live = LiveSteps(net, schedule, timesteps, sampler)
        levels = [round(math.sqrt(1 - float(schedule.alphas_cumprod[int(t)])), 4)
                  for t in timesteps]
        if len(_live) > 1024:
            _live.clear()
        held = _live[key] = ([int(t) for t in timesteps], live, levels)
    return held


_models: list[tuple[dict, tuple[ddpm.Schedule, ddpm.NumpyEpsNet, float]]] = []


def _live_models(models: dict) -> tuple[ddpm.Schedule, ddpm.NumpyEpsNet, float]:
    """The schedule, the numpy ε-network and the mean-regression action of trained
    ``models``, built once per models (read-only; a class opens 200 sockets at once)."""
    for held, built in _models:
        if held is models:
            return built
    built = (ddpm.Schedule(CFG.T), ddpm.NumpyEpsNet(models["eps_net"]),
             float(NumpyMLP(models["mse"])(np.ones((1, 1)))[0, 0]))
    _models.append((models, built))
    del _models[:-4]
    return built


# ---- the sim --------------------------------------------------------------------------------

class Tally(StateModel):
    left: int
    right: int
    valley: int
    near_mode: int
    total: int


class DenoiseState(StateModel):
    """A batch of candidate actions being denoised (actions in units of full steer, ±1)."""
    candidates: list[float]
    """(count,): the current noisy actions x_t"""
    step: int
    """reverse steps taken in this batch"""
    steps: int
    """reverse steps of the sampler"""
    t: int
    """the diffusion timestep being removed, −1 once landed"""
    noise_level: float
    """√(1 − ᾱ_t): the share of x_t that is still noise"""
    landed: bool
    batch: int
    sampler: str
    tally: Tally
    """landings counted over every batch of the episode"""


class DenoiseScene(StateModel):
    grid: list[float]
    """(n,): action grid of the demonstrations' density"""
    density: list[float]
    """(n,): the demonstrations' density on the grid"""
    mean_action: float
    mean_action_note: str
    demo_mean: float
    modes: list[float]
    """the two demonstrated peaks [left, right]"""
    near: float
    valley: float
    max_steer_deg: float
    T: int
    """training timesteps of the DDPM"""


class DenoiseSim(Sim):
    id = "denoise"
    title = "Denoising into a mode"
    chapter = 7
    params = {
        "sampler": Param("choice", "ddpm", choices=ddpm.SAMPLERS, label="Sampler",
                         help="DDPM adds fresh noise each step; DDIM is deterministic"),
        "steps": Param("int", 100, min=2, max=100, label="Denoising steps",
                       help="DDPM was trained with 100; DDIM does well with about 10"),
        "count": Param("int", 24, min=1, max=64, label="Candidates per sample"),
    }
    commands = {"sample": Command("Sample", help="drop a fresh batch of noisy candidates and "
                                                 "watch it denoise",
                                  with_params=True, returns_state=True, then_run=True)}
    evaluation = Evaluate({"samples": Param("int", 1000, min=10, max=20000, label="samples")},
                          what="{samples} samples", verb="Draw")
    labels = {"ddpm": "DDPM", "ddim": "DDIM", "mean": "Mean regression"}
    State, Scene = DenoiseState, DenoiseScene

    @classmethod
    def config(cls) -> DenoiseConfig:
        return CFG

    @classmethod
    def train(cls, progress: ProgressFn = no_progress) -> dict:
        return train_models(CFG, progress)

    def __init__(self, models: dict):
        super().__init__(models)
        self.cfg = CFG
        self.schedule, self.net, self.mean_action = _live_models(models)

    def scene(self) -> dict:
        lo, hi = modes(self.cfg)
        return {
            "grid": self.models["grid"], "density": self.models["density"],
            "mean_action": round(self.mean_action, 4),
            "mean_action_note": "an MLP fitted by MSE to the demos (it learns their mean)",
            "demo_mean": round(float(self.models["demo_mean"]), 4),
            "modes": [round(lo, 4), round(hi, 4)], "near": NEAR, "valley": VALLEY,
            "max_steer_deg": self.cfg.max_steer_deg, "T": self.cfg.T,
        }

    # -- episode --
    def start(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.batch = 0
        self.tally = {"left": 0, "right": 0, "valley": 0, "near_mode": 0, "total": 0}
        # sampler, steps and count apply from the next batch (a batch keeps its timesteps)
        self._drop()

    def _drop(self) -> None:
        """A fresh batch of candidates at pure noise, with the current params."""
        self.batch += 1
        self.sampler = self.p["sampler"]
        self.timesteps, self.live, self.noise_levels = live_steps(
            self.net, self.schedule, self.p["steps"], self.sampler)
        self.x = self.rng.standard_normal((self.p["count"], 1))   # (count, 1) x_T
        self.candidates: list[float] | None = None   # the frame's x, rounded (once per x)
        self.k = 0               # reverse steps taken in this batch
        self.hold = 0

    @property
    def landed(self) -> bool:
        return self.k >= len(self.timesteps)

    def step(self) -> dict:
        if self.landed:
            self.hold += 1
            if self.hold >= HOLD_FRAMES:
                self._drop()
            return self.state()
        self.x = self.live(self.k, self.x, self.rng)   # ddpm.denoise_step, precomputed
        self.candidates = None
        self.k += 1
        if self.landed:
            for key, v in landing_counts(self.x[:, 0], self.cfg).items():
                self.tally[key] += v
            self.tally["total"] += len(self.x)
        return self.state()

    def state(self) -> dict:
        k, n = self.k, len(self.timesteps)
        landed = k >= n
        if self.candidates is None:          # a landed batch rests: the same list, not redone
            self.candidates = self.x[:, 0].round(4).tolist()
        return {
            "candidates": self.candidates, "step": k, "steps": n,
            "t": -1 if landed else self.timesteps[k],
            "noise_level": 0.0 if landed else self.noise_levels[k],
            "landed": landed, "batch": self.batch, "sampler": self.sampler,
            "tally": dict(self.tally),
        }

    @property
    def done(self) -> bool:
        """Never: batch after batch drops until the student pauses."""
        return False

    def summary(self) -> dict:
        return {"batches": self.batch, **self.tally}

    def cmd_sample(self, args: dict, progress: ProgressFn = no_progress) -> dict:
        """A new batch, with any params given (the sliders' values otherwise)."""
        self.p.update({k: args[k] for k in self.params})
        self._drop()
        return {"batch": self.batch, "count": len(self.x), "sampler": self.sampler,
                    "steps": len(self.timesteps)}

    # -- evaluation --
    def sample_actions(self, n: int, sampler: str, steps: int, rng: np.random.Generator):
        return ddpm.sample(self.net, self.schedule, None, n, steps, sampler, rng)[:, 0]

    def evaluate(self, *, progress: ProgressFn = no_progress, sampler: str = "ddpm",
                 steps: int = 100, samples: int = 1000, seed: int = 0, **_) -> dict:
        runs = [(sampler, steps)] + [(s, DEFAULT_STEPS[s]) for s in ddpm.SAMPLERS]
        results = []
        for i, (sm, st) in enumerate(runs):
            # seeded by the settings, not the row: "Your DDIM" at 10 steps is the DDIM row
            rng = np.random.default_rng([seed, ddpm.SAMPLERS.index(sm), st])
            results.append(landing_stats(self.sample_actions(samples, sm, st, rng), self.cfg))
            progress("evaluate", i + 1, len(runs) + 1)
        methods = {f"{sm}": {"steps": st, **r} for (sm, st), r in zip(runs[1:], results[1:])}
        methods["mean"] = {"steps": 0, **landing_stats(np.full(samples, self.mean_action),
                                                       self.cfg)}
        progress("evaluate", len(runs) + 1, len(runs) + 1)
        return {**results[0], "sampler": sampler, "steps": steps, "samples": samples,
                "mean_action": round(self.mean_action, 4), "methods": methods}
