"""DDPM / DDIM for small vectors: the noise schedule, the reverse steps, an ε-network.

Shared by ``denoise`` (1-D actions), ``rock`` and ``bench`` (flattened action chunks,
conditioned on an observation). Written from the DDPM and DDIM papers (Ho et al. 2020, Song
et al. 2021) to match ``diffusers.DDPMScheduler(beta_schedule="squaredcos_cap_v2",
clip_sample=True, prediction_type="epsilon", variance_type="fixed_small")`` and
``DDIMScheduler`` at η = 0 with "leading" timestep spacing; tests/sims/test_ddpm.py checks
both against diffusers.

API
---
``Schedule(T=100)``
    ``.betas``, ``.alphas``, ``.alphas_cumprod`` — numpy float64, shape (T,).
    ``.timesteps`` — the T training timesteps, T−1 … 0.
    ``.set_timesteps(n)`` — the n inference timesteps, "leading" spacing (T // n apart,
    descending, ending at 0). Pure: returns the array, the schedule keeps no state.
    ``.previous_timestep(t, timesteps)`` — the next entry of ``timesteps`` after t, or −1.
    ``.add_noise(x0, noise, t)`` — forward process q(x_t | x0); t an int or (N,) ints.
    ``.ddpm_step(eps_hat, t, x, prev_t=None, rng=None, z=None)`` — one ancestral step t → prev_t
    (default t − 1); the noise is ``z`` if given, else drawn from ``rng`` (only when t > 0).
    ``.ddim_step(eps_hat, t, x, prev_t=None)`` — one deterministic DDIM step (η = 0).
``EpsNetConfig`` — width/depth of the ε-network and its training hyper-parameters.
``train_eps_net(x0 (N, d), cond (N, c) | None, cfg, schedule, progress, init=None) -> weights``
    — torch, ε-prediction MSE; returns a cache-friendly dict of tensors and numbers; ``init``
    (an earlier call's weights) warm-starts the net and its EMA.
``NumpyEpsNet(weights)`` — ``net(x (n, d), t int | (n,), cond (n, c) | None) -> ε̂ (n, d)``.
``denoise_step(net, schedule, x, t, prev_t, cond, sampler, rng)`` — one reverse step with the net.
``sample(net, schedule, cond, n, steps, sampler="ddpm"|"ddim", rng, return_trajectory=False)``
    → x0 (n, d), or (x0, trajectory (steps + 1, n, d)) with the starting noise first.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np
import torch
from torch import nn

SAMPLERS = ("ddpm", "ddim")


# ---- the noise schedule -------------------------------------------------------------------

def alpha_bar(s: float) -> float:
    """ᾱ(s) of the cosine schedule (Nichol & Dhariwal 2021), s ∈ [0, 1]."""
    return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2


def betas_squaredcos_cap_v2(T: int, max_beta: float = 0.999) -> np.ndarray:
    """βᵢ = min(1 − ᾱ((i+1)/T) / ᾱ(i/T), max_beta) for i = 0 … T−1."""
    return np.array([min(1 - alpha_bar((i + 1) / T) / alpha_bar(i / T), max_beta)
                     for i in range(T)], dtype=np.float64)


class Schedule:
    """The cosine DDPM schedule with T training steps and its two reverse steps."""

    def __init__(self, T: int = 100, clip_sample: float = 1.0):
        self.T = T
        self.clip_sample = clip_sample
        self.betas = betas_squaredcos_cap_v2(T)        # (T,)
        self.alphas = 1.0 - self.betas                 # (T,)
        self.alphas_cumprod = np.cumprod(self.alphas)  # (T,)  ᾱ_t
        self.timesteps = np.arange(T - 1, -1, -1)

    # -- timesteps --
    def set_timesteps(self, n: int) -> np.ndarray:
        """n inference timesteps, "leading" spacing: (n−1)·r, …, r, 0 with r = T // n."""
        if not 1 <= n <= self.T:
            raise ValueError(f"inference steps must be in 1..{self.T}, got {n}")
        r = self.T // n
        return np.arange(n - 1, -1, -1) * r

    @staticmethod
    def previous_timestep(t: int, timesteps: np.ndarray) -> int:
        """The timestep that follows t in ``timesteps`` (−1 after the last one)."""
        i = int(np.flatnonzero(timesteps == t)[0])
        return int(timesteps[i + 1]) if i + 1 < len(timesteps) else -1

    def _abar(self, t: int) -> float:
        return float(self.alphas_cumprod[t]) if t >= 0 else 1.0

    # -- forward process --
    def add_noise(self, x0: np.ndarray, noise: np.ndarray, t) -> np.ndarray:
        """x_t = √ᾱ_t·x0 + √(1−ᾱ_t)·noise; x0, noise (N, d); t int or (N,)."""
        ab = self.alphas_cumprod[np.asarray(t)]
        ab = ab.reshape(ab.shape + (1,) * (np.ndim(x0) - ab.ndim))
        return np.sqrt(ab) * x0 + np.sqrt(1 - ab) * noise

    def predict_x0(self, eps_hat: np.ndarray, t: int, x: np.ndarray) -> np.ndarray:
        """x̂0 = (x − √(1−ᾱ_t)·ε̂)/√ᾱ_t, clipped to [−clip, clip]."""
        ab = self._abar(t)
        x0 = (x - math.sqrt(1 - ab) * eps_hat) / math.sqrt(ab)
        return np.clip(x0, -self.clip_sample, self.clip_sample)

    # -- reverse steps --
    def ddpm_step(self, eps_hat: np.ndarray, t: int, x: np.ndarray, prev_t: int | None = None,
                  rng: np.random.Generator | None = None, z: np.ndarray | None = None) -> np.ndarray:
        """Sample x_{prev_t} ~ p(x_prev | x_t): posterior mean from x̂0 plus fixed_small noise."""
        prev_t = t - 1 if prev_t is None else prev_t
        ab_t, ab_p = self._abar(t), self._abar(prev_t)
        alpha_t = ab_t / ab_p                  # α′: the one-jump α from prev_t to t
        beta_t = 1 - alpha_t                   # β′
        x0 = self.predict_x0(eps_hat, t, x)
        mean = (math.sqrt(ab_p) * beta_t / (1 - ab_t)) * x0 \
            + (math.sqrt(alpha_t) * (1 - ab_p) / (1 - ab_t)) * x
        if t <= 0:
            return mean
        var = max((1 - ab_p) / (1 - ab_t) * beta_t, 1e-20)
        if z is None:
            z = (rng or np.random.default_rng()).standard_normal(np.shape(x))
        return mean + math.sqrt(var) * z

    def ddim_step(self, eps_hat: np.ndarray, t: int, x: np.ndarray,
                  prev_t: int | None = None) -> np.ndarray:
        """Deterministic DDIM (η = 0): x_prev = √ᾱ_p·x̂0 + √(1−ᾱ_p)·ε̂."""
        prev_t = t - 1 if prev_t is None else prev_t
        ab_p = self._abar(prev_t)
        x0 = self.predict_x0(eps_hat, t, x)
        return math.sqrt(ab_p) * x0 + math.sqrt(1 - ab_p) * eps_hat


# ---- the ε-network ------------------------------------------------------------------------

@dataclass(frozen=True)
class EpsNetConfig:
    """An MLP ε̂(x_t, emb(t), cond) and how to train it (minibatch Adam on the ε-MSE)."""
    hidden: int = 128
    """width of each hidden layer"""
    layers: int = 3
    """number of hidden layers (SiLU)"""
    t_dim: int = 16
    """size of the sinusoidal timestep embedding"""
    iters: int = 3000
    """optimizer steps"""
    batch_size: int = 256
    lr: float = 2e-3
    """peak Adam learning rate (cosine-decayed to 5 % over ``iters``)"""
    ema: float = 0.995
    """exponential moving average of the weights that is returned (0 = last weights)"""
    seed: int = 0
    """init, minibatch and noise seed"""


def timestep_embedding(t: np.ndarray, dim: int) -> np.ndarray:
    """Sinusoidal features of integer timesteps: t (n,) → (n, dim) = [sin(t·f), cos(t·f)]."""
    half = dim // 2
    freqs = np.exp(-math.log(1000.0) * np.arange(half) / max(half - 1, 1))
    ang = np.asarray(t, dtype=np.float64)[:, None] * freqs[None, :]
    return np.concatenate([np.sin(ang), np.cos(ang)], axis=1)


def _eps_mlp(n_in: int, n_out: int, cfg: EpsNetConfig) -> nn.Sequential:
    torch.manual_seed(cfg.seed)
    mods: list[nn.Module] = []
    width = n_in
    for _ in range(cfg.layers):
        mods += [nn.Linear(width, cfg.hidden), nn.SiLU()]
        width = cfg.hidden
    mods.append(nn.Linear(width, n_out))
    return nn.Sequential(*mods)


def _load_init(net: nn.Sequential, init: dict, d: int, c: int, T: int,
               cfg: EpsNetConfig) -> None:
    """Copy ``init["layers"]`` into ``net``; a clear error if it is another shape of net."""
    got = (int(init["d"]), int(init["c"]), int(init["T"]), int(init["t_dim"]))
    if got != (d, c, T, cfg.t_dim):
        raise ValueError(f"init weights are for (d, c, T, t_dim) = {got}, "
                         f"not {(d, c, T, cfg.t_dim)}")
    params = list(net.parameters())
    shapes = [tuple(p.shape) for p in params]
    if [tuple(np.shape(w)) for w in init["layers"]] != shapes:
        raise ValueError(f"init weights do not fit a net of {cfg.layers} hidden layers "
                         f"of {cfg.hidden}")
    with torch.no_grad():
        for p, w in zip(params, init["layers"]):
            p.copy_(torch.as_tensor(np.asarray(w), dtype=torch.float32))


def train_eps_net(x0: np.ndarray, cond: np.ndarray | None = None,
                  cfg: EpsNetConfig = EpsNetConfig(), schedule: Schedule | None = None,
                  progress: Callable[[int, int], None] | None = None,
                  init: dict | None = None) -> dict:
    """Fit ε̂ by minimising E‖ε − ε̂(√ᾱ_t·x0 + √(1−ᾱ_t)·ε, t, cond)‖² (Ho et al. eq. 14).

    x0 (N, d) in [−1, 1]; cond (N, c) or None. ``progress(done, total)`` every 100 steps.
    ``init``: weights returned by an earlier call (same d, c, T and net shape) to start from —
    both the network and its EMA — instead of a fresh initialisation (warm start).
    Returns {"d", "c", "T", "t_dim", "layers": [W0, b0, …]} (tensors and ints).
    """
    torch.set_num_threads(1)
    schedule = schedule or Schedule()
    x0 = np.asarray(x0, dtype=np.float64)
    N, d = x0.shape
    c = 0 if cond is None else np.asarray(cond).shape[1]
    net = _eps_mlp(d + cfg.t_dim + c, d, cfg)
    if init is not None:
        _load_init(net, init, d, c, schedule.T, cfg)
    ema = [p.detach().clone() for p in net.parameters()]
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, foreach=True)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda i: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(i / max(cfg.iters, 1), 1.0))))
    X0 = torch.as_tensor(x0, dtype=torch.float32)
    C = None if cond is None else torch.as_tensor(np.asarray(cond), dtype=torch.float32)
    sqrt_ab = torch.as_tensor(np.sqrt(schedule.alphas_cumprod), dtype=torch.float32)
    sqrt_1mab = torch.as_tensor(np.sqrt(1 - schedule.alphas_cumprod), dtype=torch.float32)
    emb_table = torch.as_tensor(timestep_embedding(np.arange(schedule.T), cfg.t_dim),
                                dtype=torch.float32)
    gen = torch.Generator().manual_seed(cfg.seed)
    for it in range(cfg.iters):
        idx = torch.randint(0, N, (cfg.batch_size,), generator=gen)
        t = torch.randint(0, schedule.T, (cfg.batch_size,), generator=gen)
        eps = torch.randn(cfg.batch_size, d, generator=gen)
        xt = sqrt_ab[t, None] * X0[idx] + sqrt_1mab[t, None] * eps      # (B, d)
        inp = [xt, emb_table[t]] + ([] if C is None else [C[idx]])
        loss = nn.functional.mse_loss(net(torch.cat(inp, dim=1)), eps)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        with torch.no_grad():
            torch._foreach_lerp_(ema, [p.detach() for p in net.parameters()], 1 - cfg.ema)
        if progress and ((it + 1) % 100 == 0 or it + 1 == cfg.iters):
            progress(it + 1, cfg.iters)
    params = ema if cfg.ema > 0 else [p.detach().clone() for p in net.parameters()]
    return {"d": d, "c": c, "T": schedule.T, "t_dim": cfg.t_dim,
            "layers": [p.clone() for p in params]}


class NumpyEpsNet:
    """Forward pass of the trained ε-network in numpy (SiLU hidden layers, linear head)."""

    def __init__(self, weights: dict):
        ws = [np.asarray(w, dtype=np.float64) for w in weights["layers"]]
        self.Ws = [w.T.copy() for w in ws[0::2]]   # (d_in, d_out) so h @ W
        self.bs = ws[1::2]
        self.d, self.c, self.T = int(weights["d"]), int(weights["c"]), int(weights["T"])
        t_dim = int(weights["t_dim"])
        # the first layer splits by input block: [x | emb(t) | cond]; emb(t)·W + b is tabulated
        W0 = self.Ws[0]
        self.W_x, self.W_c = W0[:self.d], W0[self.d + t_dim:]
        self.first_bias = timestep_embedding(np.arange(self.T), t_dim) @ W0[self.d:self.d + t_dim] \
            + self.bs[0]                                                       # (T, hidden)

    def __call__(self, x: np.ndarray, t, cond: np.ndarray | None = None) -> np.ndarray:
        """x (n, d); t int or (n,); cond (n, c), (c,) or None → ε̂ (n, d)."""
        h = np.asarray(x, dtype=np.float64) @ self.W_x + self.first_bias[t]
        if self.c:
            h = h + np.asarray(cond, dtype=np.float64) @ self.W_c
        for W, b in zip(self.Ws[1:], self.bs[1:]):
            h = (h * (0.5 + 0.5 * np.tanh(0.5 * h))) @ W + b   # SiLU (overflow-free form), next layer
        return h


# ---- sampling -----------------------------------------------------------------------------

def denoise_step(net: NumpyEpsNet, schedule: Schedule, x: np.ndarray, t: int, prev_t: int,
                 cond: np.ndarray | None, sampler: str, rng: np.random.Generator) -> np.ndarray:
    """One reverse step x_t → x_{prev_t} with the network's ε̂."""
    eps = net(x, t, cond)
    if sampler == "ddpm":
        return schedule.ddpm_step(eps, t, x, prev_t, rng=rng)
    if sampler == "ddim":
        return schedule.ddim_step(eps, t, x, prev_t)
    raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")


def sample(net: NumpyEpsNet, schedule: Schedule, cond: np.ndarray | None, n: int, steps: int,
           sampler: str = "ddpm", rng: np.random.Generator | None = None,
           return_trajectory: bool = False, x_T: np.ndarray | None = None):
    """Draw n samples (n, d) from x_T ~ N(0, I) in ``steps`` reverse steps.

    cond: (c,) shared by all samples, (n, c) one each, or None. With ``return_trajectory``
    also returns (steps + 1, n, d): the starting noise, then x after every step.
    """
    rng = rng or np.random.default_rng()
    ts = schedule.set_timesteps(steps)
    x = rng.standard_normal((n, net.d)) if x_T is None else np.array(x_T, dtype=np.float64)
    traj = [x]
    for i, t in enumerate(ts):
        prev_t = int(ts[i + 1]) if i + 1 < len(ts) else -1
        x = denoise_step(net, schedule, x, int(t), prev_t, cond, sampler, rng)
        if return_trajectory:
            traj.append(x)
    return (x, np.stack(traj)) if return_trajectory else x


class DDIMSampler:
    """``sample(net, schedule, cond, n, steps, "ddim", x_T=x_T)`` for live stepping: the same
    deterministic DDIM reverse steps (η = 0) with the per-step constants (ᾱ's square roots,
    each timestep's first-layer term) worked out once instead of at every step of every call.
    ``DDIMSampler(weights, steps)(cond (c,) or (n, c), x_T (n, d)) → x₀ (n, d)``."""

    def __init__(self, weights: dict, steps: int):
        net, schedule = NumpyEpsNet(weights), Schedule(int(weights["T"]))
        self.d = net.d
        self.W_x, self.W_c = net.W_x, (net.W_c if net.c else None)
        self.layers = list(zip(net.Ws[1:], net.bs[1:]))
        self.clip = schedule.clip_sample
        ts = [int(t) for t in schedule.set_timesteps(steps)]
        self.steps = []
        for i, t in enumerate(ts):
            ab, ab_p = schedule._abar(t), schedule._abar(ts[i + 1] if i + 1 < len(ts) else -1)
            self.steps.append((net.first_bias[t], math.sqrt(1 - ab), math.sqrt(ab),
                               math.sqrt(ab_p), math.sqrt(1 - ab_p)))

    def __call__(self, cond: np.ndarray | None, x_T: np.ndarray) -> np.ndarray:
        x = np.array(x_T, dtype=np.float64)
        cond = np.asarray(cond, dtype=np.float64) @ self.W_c if self.W_c is not None else None
        for first_bias, s_eps, s_ab, s_abp, s_eps_p in self.steps:
            h = x @ self.W_x + first_bias                           # NumpyEpsNet.__call__
            if cond is not None:
                h += cond
            for W, b in self.layers:
                h = (h * (0.5 + 0.5 * np.tanh(0.5 * h))) @ W + b
            x0 = np.minimum(np.maximum((x - s_eps * h) / s_ab, -self.clip), self.clip)
            x = s_abp * x0 + s_eps_p * h                            # Schedule.ddim_step
        return x



def config_dict(cfg: EpsNetConfig) -> dict:
    """The config as a plain dict (for caches and reports)."""
    return asdict(cfg)
