"""A conditional VAE over action chunks, as in ACT (Zhao et al. 2023), with MLPs.

Encoder q(z | o, a_{1:H}) → (μ, log σ²); decoder p(a_{1:H} | o, z) → the chunk. Trained on the
ELBO: reconstruction MSE + β·KL(q ‖ N(0, I)). At run time the decoder alone is used: ACT's
reference code sets z = 0 (deterministic; on two-mode data it can land between the modes);
sampling z ~ N(0, I) picks a mode.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from .nets import NumpyMLP, mlp, to_weights


@dataclass(frozen=True)
class CVAEConfig:
    """Size and training of the chunk CVAE."""
    z_dim: int = 2
    hidden: int = 64
    layers: int = 2
    kl_weight: float = 0.02
    """β on the KL term (ACT uses 10 on a summed loss; this is per-dimension mean MSE)"""
    iters: int = 2000
    batch_size: int = 256
    lr: float = 3e-3
    seed: int = 0


def train_cvae(obs: np.ndarray, chunks: np.ndarray, cfg: CVAEConfig = CVAEConfig()) -> dict:
    """Fit q(z | o, a) and p(a | o, z) on obs (N, c) and chunks (N, d). Returns decoder weights."""
    torch.set_num_threads(1)
    c, d = obs.shape[1], chunks.shape[1]
    enc = mlp(c + d, 2 * cfg.z_dim, cfg.hidden, cfg.layers, cfg.seed)
    dec = mlp(c + cfg.z_dim, d, cfg.hidden, cfg.layers, cfg.seed + 1)
    O = torch.as_tensor(obs, dtype=torch.float32)
    A = torch.as_tensor(chunks, dtype=torch.float32)
    opt = torch.optim.Adam(list(enc.parameters()) + list(dec.parameters()), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    for _ in range(cfg.iters):
        idx = torch.randint(0, len(O), (min(cfg.batch_size, len(O)),), generator=gen)
        o, a = O[idx], A[idx]
        mu, log_var = enc(torch.cat([o, a], 1)).chunk(2, dim=1)            # (B, z) each
        z = mu + torch.exp(0.5 * log_var) * torch.randn(mu.shape, generator=gen)
        recon = nn.functional.mse_loss(dec(torch.cat([o, z], 1)), a)
        kl = 0.5 * (mu ** 2 + log_var.exp() - 1 - log_var).sum(1).mean()
        loss = recon + cfg.kl_weight * kl
        opt.zero_grad()
        loss.backward()
        opt.step()
    return {"z_dim": cfg.z_dim, "decoder": to_weights(dec)}


class NumpyCVAE:
    """The decoder p(a | o, z) in numpy."""

    def __init__(self, weights: dict):
        self.dec = NumpyMLP(weights["decoder"])
        self.z_dim = int(weights["z_dim"])

    def decode(self, obs: np.ndarray, z: np.ndarray) -> np.ndarray:
        return self.dec(np.concatenate([obs, z], axis=1))

    def sample(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One chunk per row with z ~ N(0, I) (the prior): picks a mode."""
        return self.decode(obs, rng.standard_normal((len(obs), self.z_dim)))

    def mean_latent(self, obs: np.ndarray) -> np.ndarray:
        """ACT's deterministic inference, z = 0."""
        return self.decode(obs, np.zeros((len(obs), self.z_dim)))
