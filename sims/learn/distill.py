"""Privileged teacher → student distillation with DAgger (Chen et al. 2019; Kumar et al. 2021).

The teacher sees privileged information the deployed robot never has (here: the wind). The
student sees only what the robot senses. Because the teacher is a program, it can label any
state the student drives itself into, so the student is trained DAgger-style on its own
rollouts: execute the student (the teacher with probability ``beta``), record the student's
input and the teacher's label, aggregate, refit. Round 0 (``beta = 1``) is plain behaviour
cloning on the teacher's own rollouts.

As in RMA, the label need not be the teacher's action: the student's adaptation module
regresses the teacher's privileged latent from history, and the teacher's policy, fed the
estimate, acts.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from .dagger import beta_exponential, dagger_loop

#: collect(weights or None, beta, round) → (inputs (M, d_in), labels (M, d_out)) recorded on
#: rollouts that execute the student given by ``weights`` (the teacher with prob. ``beta``;
#: ``weights`` is None in round 0, where only the teacher drives)
Collect = Callable[[list | None, float, int], tuple[np.ndarray, np.ndarray]]


class RidgeStudent:
    """A linear student fitted by least squares with an L2 penalty on the aggregated dataset D.

    D is kept as its sufficient statistics (sums of [x, 1]ᵀ[x, 1] and [x, 1]ᵀy), so adding a
    round's pairs and refitting on all of D costs the same in round 10 as in round 1.
    """

    def __init__(self, d_in: int, d_out: int, lam: float = 1e-3):
        self.lam = lam
        self.G = np.zeros((d_in + 1, d_in + 1))   # Σ x̃ x̃ᵀ, x̃ = [x, 1]
        self.H = np.zeros((d_in + 1, d_out))      # Σ x̃ yᵀ
        self.n = 0

    def add(self, X: np.ndarray, Y: np.ndarray) -> None:
        """D ← D ∪ {(x, y)}: X (M, d_in), Y (M, d_out)."""
        Xt = np.column_stack([X, np.ones(len(X))])
        self.G += Xt.T @ Xt
        self.H += Xt.T @ Y
        self.n += len(X)

    def fit(self) -> list[torch.Tensor]:
        """Minimise mean ‖y − W x − b‖² + lam ‖W‖² → [W (d_out, d_in), b (d_out,)], the
        layout ``NumpyMLP`` reads as a single linear layer."""
        reg = self.lam * np.eye(len(self.G))
        reg[-1, -1] = 0.0  # the bias is not penalised
        theta = np.linalg.solve(self.G / self.n + reg, self.H / self.n)  # (d_in + 1, d_out)
        return [torch.tensor(theta[:-1].T.copy()), torch.tensor(theta[-1].copy())]


def dagger_distill(collect: Collect, student: RidgeStudent, rounds: int, decay: float,
                   progress: Callable[[int, int], None] | None = None) -> list[list]:
    """Train a student by DAgger against a queryable teacher (β_r = decayʳ); return its weights
    after every round (index 0 = the behaviour-cloning student, -1 = the final DAgger one)."""
    history: list[list] = []

    def refit(new, weights, r: int):
        student.add(*new)  # aggregate: every earlier round's pairs stay in D
        return student.fit()

    def record(r: int, weights, b: float, new) -> None:
        history.append(weights)
        if progress:
            progress(r + 1, rounds + 1)

    dagger_loop(collect, refit, rounds, lambda r: beta_exponential(r, decay), record)
    return history
