"""A mixture density network (Bishop 1994): p(y | x) = Σ_k π_k(x) N(y; μ_k(x), diag σ_k(x)²).

The "Gaussian mixture" row of the generative-policy table: a fixed number K of modes, each a
Gaussian, with weights, means and spreads predicted from the observation. Trained by the
negative log-likelihood with torch; sampled with numpy.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from .nets import NumpyMLP, mlp, to_weights


@dataclass(frozen=True)
class MDNConfig:
    """Size and training of a mixture density network."""
    components: int = 2
    """K, the number of Gaussian modes (fixed in advance: the GMM's weakness)"""
    hidden: int = 64
    layers: int = 2
    iters: int = 1500
    """Adam steps on minibatches"""
    batch_size: int = 256
    lr: float = 3e-3
    min_std: float = 0.01
    """floor on σ_k so the likelihood cannot collapse onto single points"""
    seed: int = 0


def mdn_split(out: torch.Tensor, K: int, d: int):
    """Head (N, K + 2·K·d) → logits (N, K), μ (N, K, d), log σ (N, K, d)."""
    logits = out[:, :K]
    mu = out[:, K:K + K * d].reshape(-1, K, d)
    log_std = out[:, K + K * d:].reshape(-1, K, d)
    return logits, mu, log_std


def mdn_nll(out: torch.Tensor, y: torch.Tensor, K: int, min_std: float) -> torch.Tensor:
    """Mean of −log Σ_k π_k N(y; μ_k, σ_k²) over the batch; y (N, d)."""
    d = y.shape[1]
    logits, mu, log_std = mdn_split(out, K, d)
    std = nn.functional.softplus(log_std) + min_std
    z = (y[:, None, :] - mu) / std                                       # (N, K, d)
    log_n = -0.5 * (z ** 2).sum(-1) - torch.log(std).sum(-1) - 0.5 * d * math.log(2 * math.pi)
    return -(torch.logsumexp(torch.log_softmax(logits, -1) + log_n, dim=-1)).mean()


def train_mdn(X: np.ndarray, Y: np.ndarray, cfg: MDNConfig = MDNConfig()) -> dict:
    """Fit an MDN to pairs X (N, d_in) → Y (N, d). Returns {"K", "d", "min_std", "layers"}."""
    torch.set_num_threads(1)
    K, d = cfg.components, Y.shape[1]
    model = mlp(X.shape[1], K + 2 * K * d, cfg.hidden, cfg.layers, cfg.seed)
    with torch.no_grad():   # spread the initial means so the modes start apart, and start
        # narrow-ish (σ ≈ 0.1): wide initial Gaussians let the NLL settle on one broad blob
        head = model[-1]
        assert isinstance(head, nn.Linear)  # mlp ends in its linear head
        head.bias[K:K + K * d].copy_(torch.linspace(-0.5, 0.5, K).repeat_interleave(d))
        head.bias[K + K * d:].fill_(math.log(math.expm1(0.1)))
    Xt = torch.as_tensor(X, dtype=torch.float32)
    Yt = torch.as_tensor(Y, dtype=torch.float32)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    for _ in range(cfg.iters):
        idx = torch.randint(0, len(Xt), (min(cfg.batch_size, len(Xt)),), generator=gen)
        loss = mdn_nll(model(Xt[idx]), Yt[idx], K, cfg.min_std)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return {"K": K, "d": d, "min_std": cfg.min_std, "layers": to_weights(model)}


class NumpyMDN:
    """Sample y ~ p(y | x) from a trained MDN with numpy."""

    def __init__(self, weights: dict):
        self.net = NumpyMLP(weights["layers"])
        self.K, self.d, self.min_std = int(weights["K"]), int(weights["d"]), float(weights["min_std"])

    def params(self, x: np.ndarray):
        """x (n, d_in) → weights π (n, K), means (n, K, d), stds (n, K, d)."""
        out = self.net(x)
        K, d = self.K, self.d
        logits = out[:, :K]
        pi = np.exp(logits - logits.max(1, keepdims=True))
        pi /= pi.sum(1, keepdims=True)
        mu = out[:, K:K + K * d].reshape(-1, K, d)
        std = np.logaddexp(0.0, out[:, K + K * d:].reshape(-1, K, d)) + self.min_std
        return pi, mu, std

    def sample(self, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One y per row of x: pick a component k ~ π, then y ~ N(μ_k, σ_k²). (n, d)."""
        return self.sample_from(x, rng.standard_normal((len(x), self.d + 1)))

    def sample_from(self, x: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """The same draw from given standard normals (n, d + 1): Φ(noise[:, 0]) picks the
        component by inverse CDF, noise[:, 1:] places y inside it."""
        pi, mu, std = self.params(x)
        n = len(x)
        u = 0.5 * (1 + np.vectorize(math.erf)(noise[:, 0] / math.sqrt(2)))   # uniform (n,)
        k = (u[:, None] > np.cumsum(pi, 1)[:, :-1]).sum(1)                  # (n,)
        rows = np.arange(n)
        return mu[rows, k] + std[rows, k] * noise[:, 1:]
