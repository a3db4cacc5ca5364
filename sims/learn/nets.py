"""Small MLPs: built and trained with torch, run step-by-step with numpy.

A live session steps a policy thousands of times a second; a numpy forward pass of a tiny
MLP costs a few microseconds where a torch call costs tens, so sims train with torch and
serve with ``NumpyMLP``. Weights travel through the model cache as plain tensors.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch import nn


def mlp(n_in: int, n_out: int, hidden: int = 64, layers: int = 2, seed: int = 0) -> nn.Sequential:
    """``layers`` hidden layers of width ``hidden`` with tanh, then a linear head."""
    torch.manual_seed(seed)
    mods: list[nn.Module] = []
    width = n_in
    for _ in range(layers):
        mods += [nn.Linear(width, hidden), nn.Tanh()]
        width = hidden
    mods.append(nn.Linear(width, n_out))
    return nn.Sequential(*mods)


@dataclass(frozen=True)
class FitConfig:
    """Plain minibatch Adam on a loss; defaults suit a few thousand low-dimensional pairs."""
    epochs: int = 200
    """passes over the data"""
    batch_size: int = 256
    lr: float = 3e-3
    weight_decay: float = 0.0
    seed: int = 0
    """shuffling seed (the net's init seed is given to ``mlp``)"""


def fit(model: nn.Module, X: np.ndarray, Y: np.ndarray, cfg: FitConfig = FitConfig(),
        loss: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
        on_epoch: Callable[[int, int], None] | None = None) -> float:
    """Train ``model`` to map X (N, d_in) → Y (N, d_out); return the last epoch's mean loss.

    ``loss(pred, target)`` defaults to MSE; pass cross-entropy for class labels (Y int64 (N,)).
    """
    torch.set_num_threads(1)
    loss = loss or nn.functional.mse_loss
    Xt = torch.as_tensor(X, dtype=torch.float32)
    Yt = torch.as_tensor(Y)
    if Yt.dtype == torch.float64:
        Yt = Yt.float()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    n = len(Xt)
    last = float("nan")
    for epoch in range(cfg.epochs):
        perm = torch.randperm(n, generator=gen)
        total = 0.0
        for i in range(0, n, cfg.batch_size):
            idx = perm[i:i + cfg.batch_size]
            opt.zero_grad()
            value = loss(model(Xt[idx]), Yt[idx])
            value.backward()
            opt.step()
            total += float(value.detach()) * len(idx)
        last = total / n
        if on_epoch:
            on_epoch(epoch + 1, cfg.epochs)
    return last


def to_weights(model: nn.Sequential) -> list[torch.Tensor]:
    """The Linear layers' [W0, b0, W1, b1, ...] as detached tensors (cache-friendly)."""
    out = []
    for m in model:
        if isinstance(m, nn.Linear):
            out += [m.weight.detach().clone(), m.bias.detach().clone()]
    return out


class NumpyMLP:
    """Forward pass of an ``mlp`` (tanh hidden layers, linear head) in numpy."""

    def __init__(self, weights: list):
        ws = [np.asarray(w, dtype=np.float64) for w in weights]
        self.Ws = [w.T.copy() for w in ws[0::2]]  # (d_in, d_out) so x @ W
        self.bs = ws[1::2]

    @classmethod
    def from_torch(cls, model: nn.Sequential) -> "NumpyMLP":
        return cls(to_weights(model))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """x: (d_in,) or (N, d_in) → (d_out,) or (N, d_out)."""
        h = np.asarray(x, dtype=np.float64)
        last = len(self.Ws) - 1
        for i, (W, b) in enumerate(zip(self.Ws, self.bs)):
            h = h @ W + b
            if i < last:
                h = np.tanh(h)
        return h
