"""Reference solution for the gail-reward lab (stays on the server)."""
import numpy as np

EPS = 1e-6


def discriminator(z, w, b):
    # Logistic regression on the pair z = (s, a): the probability that z came from the expert.
    logits = np.asarray(z, dtype=float) @ np.asarray(w, dtype=float) + float(b)
    # sigmoid written so that neither branch can overflow
    return np.where(logits >= 0, 1.0 / (1.0 + np.exp(-np.abs(logits))),
                    np.exp(-np.abs(logits)) / (1.0 + np.exp(-np.abs(logits))))


def reward(D):
    # GAIL's reward -log(1 - D): 0 for a sample D is sure came from the policy, large for one
    # it takes for the expert's. Clipping keeps it finite when D reaches exactly 1.
    D = np.clip(np.asarray(D, dtype=float), 0.0, 1.0 - EPS)
    return -np.log1p(-D)
