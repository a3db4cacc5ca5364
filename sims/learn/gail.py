"""Generative Adversarial Imitation Learning (Ho & Ermon 2016), small enough to read.

A discriminator D(s, a) ∈ (0, 1) is trained by binary cross-entropy to tell expert pairs
(label 1) from the policy's pairs (label 0). The policy never sees an expert action or an
expert reward: it is improved by a policy-gradient step on the reward −log(1 − D(s, a)) =
softplus(logit), which is high where D mistakes the policy for the expert. (The paper names
the policy class 1 and uses the cost log D; the same game with the labels swapped.)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from .nets import mlp


# ---- the discriminator ------------------------------------------------------------------------

class Discriminator:
    """D(z) = sigmoid(f(z)) on z = (s, a): a small MLP, or (``hidden=0``) a logistic regression.
    A logistic D at accuracy 0.5 says only that the two means agree; the MLP sees shapes."""

    def __init__(self, hidden: int = 32, lr: float = 3e-3, seed: int = 0,
                 scale: tuple[float, float] = (1.0, 1.0), shift: tuple[float, float] = (0.0, 0.0)):
        torch.set_num_threads(1)
        self.f = mlp(2, 1, hidden=hidden, layers=2, seed=seed) if hidden else _linear(seed)
        self.opt = torch.optim.Adam(self.f.parameters(), lr=lr)
        self.shift = torch.tensor(shift, dtype=torch.float32)
        self.scale = torch.tensor(scale, dtype=torch.float32)

    def logits(self, z: np.ndarray) -> torch.Tensor:
        """z (N, 2) → logit (N,)."""
        zt = (torch.as_tensor(z, dtype=torch.float32) - self.shift) / self.scale
        return self.f(zt)[:, 0]

    def prob(self, z: np.ndarray) -> np.ndarray:
        """D(z) (N,): the probability that each pair is the expert's."""
        with torch.no_grad():
            return torch.sigmoid(self.logits(z)).numpy().astype(float)

    def train(self, z_expert: np.ndarray, z_policy: np.ndarray, steps: int) -> float:
        """``steps`` Adam steps on the BCE loss, expert = 1, policy = 0, equal batch sizes
        (the larger set is subsampled deterministically). Returns the last loss."""
        n = min(len(z_expert), len(z_policy))
        z = np.concatenate([z_expert[:n], z_policy[:n]])
        y = torch.cat([torch.ones(n), torch.zeros(n)])
        loss = torch.tensor(float("nan"))
        for _ in range(steps):
            self.opt.zero_grad()
            loss = F.binary_cross_entropy_with_logits(self.logits(z), y)
            loss.backward()
            self.opt.step()
        return float(loss.detach())

    def accuracy(self, z_expert: np.ndarray, z_policy: np.ndarray) -> float:
        """Balanced accuracy: mean of (share of expert pairs called expert) and
        (share of policy pairs called policy)."""
        return 0.5 * float((self.prob(z_expert) > 0.5).mean() + (self.prob(z_policy) <= 0.5).mean())


def _linear(seed: int) -> nn.Sequential:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(2, 1))


def reward(logit: np.ndarray | torch.Tensor) -> np.ndarray:
    """GAIL's reward r = −log(1 − D) = softplus(logit), ≥ 0, finite for any logit."""
    return F.softplus(torch.as_tensor(logit, dtype=torch.float64)).numpy()


# ---- the policy -----------------------------------------------------------------------------

class GaussianPolicy:
    """π(a | s) = N(θ₀ + θ₁·s, σ²), parameters θ₀, θ₁, log σ (torch leaves)."""

    def __init__(self, theta0: float, theta1: float, sigma: float, lr: float):
        self.params = torch.tensor([theta0, theta1, np.log(sigma)], dtype=torch.float64,
                                   requires_grad=True)
        self.opt = torch.optim.Adam([self.params], lr=lr)

    def mean_std(self, s: np.ndarray | torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        s = torch.as_tensor(s, dtype=torch.float64)
        p = self.params
        return p[0] + p[1] * s, torch.exp(p[2]).expand_as(s)

    def sample(self, s: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        with torch.no_grad():
            mu, std = self.mean_std(s)
        return mu.numpy() + std.numpy() * rng.standard_normal(np.shape(s))

    def log_prob(self, s: np.ndarray, a: np.ndarray) -> torch.Tensor:
        mu, std = self.mean_std(s)
        return torch.distributions.Normal(mu, std).log_prob(torch.as_tensor(a, dtype=torch.float64))

    def describe(self) -> dict:
        p = self.params.detach().numpy()
        return {"theta0": float(p[0]), "theta1": float(p[1]), "sigma": float(np.exp(p[2]))}


@dataclass(frozen=True)
class PPOConfig:
    """A clipped policy-gradient step on the discriminator's reward (Schulman et al. 2017)."""
    epochs: int = 10
    """gradient steps per policy step, all on the same batch"""
    clip_coef: float = 0.2
    """ratio clipping: keeps each policy step small, as TRPO's trust region does"""
    gamma: float = 1.0
    """episodes have a fixed length, so undiscounted returns are fine"""


def returns_to_go(r: np.ndarray, gamma: float) -> np.ndarray:
    """r (E, T) per-step rewards → G (E, T), G_t = Σ_{t' ≥ t} γ^(t'−t) r_t'."""
    G = np.zeros_like(r)
    running = np.zeros(len(r))
    for t in range(r.shape[1] - 1, -1, -1):
        running = r[:, t] + gamma * running
        G[:, t] = running
    return G


def policy_gradient_step(policy: GaussianPolicy, s: np.ndarray, a: np.ndarray, r: np.ndarray,
                         cfg: PPOConfig = PPOConfig()) -> float:
    """One PPO update from a batch of E fixed-length episodes: s, a, r (E, T).

    Advantage = return-to-go minus its mean at the same time step (a per-step baseline),
    normalised. Returns the mean advantage-weighted ratio of the last epoch (for logging)."""
    G = returns_to_go(r, cfg.gamma)
    adv = G - G.mean(axis=0, keepdims=True)
    if adv.std() <= 1e-9 * (1.0 + np.abs(G).mean()):
        return 0.0  # a reward that never varies says nothing; round-off must not steer Adam
    adv = torch.as_tensor((adv / adv.std()).ravel())
    s, a = s.ravel(), a.ravel()
    with torch.no_grad():
        old = policy.log_prob(s, a)
    objective = torch.tensor(0.0)
    for _ in range(cfg.epochs):
        ratio = torch.exp(policy.log_prob(s, a) - old)
        clipped = torch.clamp(ratio, 1 - cfg.clip_coef, 1 + cfg.clip_coef)
        objective = torch.min(ratio * adv, clipped * adv).mean()
        policy.opt.zero_grad()
        (-objective).backward()
        policy.opt.step()
    return float(objective.detach())


# ---- how far apart are the two clouds? --------------------------------------------------------

def energy_distance(x: np.ndarray, y: np.ndarray) -> float:
    """Energy distance (Székely) between samples x (N, d) and y (M, d), unbiased form:
    2·E‖X − Y‖ − E‖X − X′‖ − E‖Y − Y′‖. Zero exactly when the distributions agree."""
    def mean_dist(p, q, same):
        d = np.sqrt(((p[:, None, :] - q[None, :, :]) ** 2).sum(-1))
        return d.sum() / (len(p) * (len(p) - 1)) if same else d.mean()
    return float(2 * mean_dist(x, y, False) - mean_dist(x, x, True) - mean_dist(y, y, True))
