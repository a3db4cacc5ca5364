"""Behaviour cloning (BC): supervised learning of the expert's action from the expert's states.

BC is one call of a fit function on demonstration pairs; DAgger (``dagger.py``) calls the same
fit function on a growing dataset. Discrete-action sims fit a classifier by cross-entropy,
whose natural test metric is the 0–1 imitation loss of Ross & Bagnell.
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np
from torch import nn

from .nets import FitConfig, NumpyMLP, fit, mlp

#: fit_fn(states (N, ...), labels (N, ...), warm_start policy or None) → policy
FitFn = Callable[[np.ndarray, np.ndarray, Any], Any]  # any policy type


def bc(states: np.ndarray, labels: np.ndarray, fit_fn: FitFn):
    """Behaviour cloning: fit a fresh policy to the expert's labels on the expert's states."""
    return fit_fn(states, labels, None)


def zero_one_loss(actions: np.ndarray, expert_actions: np.ndarray) -> np.ndarray:
    """1 where the action differs from the expert's, else 0 (elementwise, discrete actions)."""
    return (np.asarray(actions) != np.asarray(expert_actions)).astype(np.int64)


class Classifier:
    """A discrete-action policy: features(states) → MLP logits → argmax, served with numpy.

    Keeps its torch module so DAgger can warm-start the next round from it.
    """

    def __init__(self, model: nn.Sequential, features: Callable[[np.ndarray], np.ndarray]):
        self.model = model
        self.features = features
        self.net = NumpyMLP.from_torch(model)

    def logits(self, states: np.ndarray) -> np.ndarray:
        return self.net(self.features(states))  # (N, n_actions)

    def __call__(self, states: np.ndarray) -> np.ndarray:
        return np.argmax(self.logits(states), axis=-1)  # (N,) int action indices


def classifier_fit_fn(features: Callable[[np.ndarray], np.ndarray], n_in: int, n_actions: int,
                      cfg: FitConfig, warm_cfg: FitConfig | None = None, hidden: int = 64,
                      layers: int = 2, init_seed: int = 0,
                      on_epoch: Callable[[int, int], None] | None = None) -> FitFn:
    """A fit_fn for ``bc``/``dagger``: cross-entropy on integer action labels.

    A cold fit builds a new ``mlp`` and trains ``cfg.epochs``; a warm start continues the
    previous policy's weights for ``warm_cfg.epochs`` (DAgger's "train a few epochs more").
    """

    def fit_fn(states: np.ndarray, labels: np.ndarray, warm: Classifier | None) -> Classifier:
        model = warm.model if warm is not None else mlp(n_in, n_actions, hidden, layers, init_seed)
        X = features(states)                       # (N, n_in) float
        y = np.asarray(labels, dtype=np.int64)     # (N,) class indices
        fit(model, X, y, warm_cfg if (warm is not None and warm_cfg) else cfg,
            loss=nn.functional.cross_entropy, on_epoch=on_epoch)
        return Classifier(model, features)

    return fit_fn
