"""Generative Adversarial Imitation Learning (Ho & Ermon 2016), small enough to read.

A discriminator D(s, a) ∈ (0, 1) is trained by binary cross-entropy to tell expert pairs
(label 1) from the policy's pairs (label 0). The policy never sees an expert action or an
expert reward: it is improved by a policy-gradient step on the reward −log(1 − D(s, a)) =
softplus(logit), which is high where D mistakes the policy for the expert. (The paper names
the policy class 1 and uses the cost log D; the same game with the labels swapped.)

Everything here is plain numpy with hand-written gradients: the networks are so small that a
torch call would cost more than the arithmetic, and a live session trains them every round.
Only the discriminator's initial weights come from torch (``nets.mlp``), so the architecture
and its initialisation have one definition.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .nets import mlp, to_weights


# ---- the optimiser ----------------------------------------------------------------------------

class Adam:
    """Adam (Kingma & Ba 2015) with bias correction: the update ``torch.optim.Adam`` makes (no
    weight decay), applied in place to one flat parameter vector."""

    def __init__(self, params: np.ndarray, lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8):
        self.params, self.lr, self.betas, self.eps = params, lr, betas, eps
        self.m = np.zeros_like(params)
        self.v = np.zeros_like(params)
        self._tmp = np.zeros_like(params)
        self.t = 0

    def step(self, grad: np.ndarray) -> None:
        """One descent step along ``grad`` (the gradient of the loss to minimise)."""
        b1, b2 = self.betas
        self.t += 1
        m, v, tmp = self.m, self.v, self._tmp
        m *= b1
        np.multiply(grad, 1 - b1, out=tmp)
        m += tmp
        v *= b2
        np.multiply(grad, grad, out=tmp)
        tmp *= 1 - b2
        v += tmp
        # p −= lr/(1 − b1ᵗ) · m / (√v / √(1 − b2ᵗ) + eps), with √(1 − b2ᵗ) moved to the top
        root_c2 = np.sqrt(1 - b2 ** self.t)
        np.sqrt(v, out=tmp)
        tmp += self.eps * root_c2
        np.divide(m, tmp, out=tmp)
        tmp *= self.lr * root_c2 / (1 - b1 ** self.t)
        self.params -= tmp


# ---- the discriminator ------------------------------------------------------------------------

def sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))   # no overflow for any x


def softplus(x: np.ndarray) -> np.ndarray:
    """log(1 + eˣ), without overflow for any x."""
    return np.maximum(x, 0.0) + np.log1p(np.exp(-np.abs(x)))


class Discriminator:
    """D(z) = sigmoid(f(z)) on z = (s, a): a small MLP (two tanh layers of width ``hidden``,
    linear head), or (``hidden=0``) a logistic regression.
    A logistic D at accuracy 0.5 says only that the two means agree; the MLP sees shapes.

    All weights live in one flat float32 vector ``theta`` (torch's precision, and twice as fast
    as float64 here); ``layers`` holds (W (d_in, d_out), b) views into it, and gradients use the
    same layout."""

    def __init__(self, hidden: int = 32, lr: float = 3e-3, seed: int = 0,
                 scale: tuple[float, float] = (1.0, 1.0), shift: tuple[float, float] = (0.0, 0.0)):
        init = [w.numpy().astype(np.float32)
                for w in to_weights(mlp(2, 1, hidden=hidden, layers=2 if hidden else 0, seed=seed))]
        shapes = [w.T.shape for w in init[0::2]]   # torch stores (d_out, d_in)
        self.theta = np.zeros(sum(i * o + o for i, o in shapes), dtype=np.float32)
        self.layers = self._views(self.theta, shapes)
        for (W, b), w0, b0 in zip(self.layers, init[0::2], init[1::2]):
            W[...], b[...] = w0.T, b0
        self._grad = np.zeros_like(self.theta)          # reused by every backward pass
        self._grad_layers = self._views(self._grad, shapes)
        self._work: dict[str, list[np.ndarray]] | None = None
        self.opt = Adam(self.theta, lr)
        self.shift = np.asarray(shift, dtype=np.float32)
        self.scale = np.asarray(scale, dtype=np.float32)

    @staticmethod
    def _views(flat: np.ndarray, shapes: list[tuple[int, int]]) -> list[tuple[np.ndarray, np.ndarray]]:
        """(W, b) views of each layer's stretch of a flat parameter (or gradient) vector."""
        out, at = [], 0
        for i, o in shapes:
            W = flat[at:at + i * o].reshape(i, o)
            b = flat[at + i * o:at + i * o + o]
            out.append((W, b))
            at += i * o + o
        return out

    def _normalise(self, z: np.ndarray) -> np.ndarray:
        return (np.asarray(z, dtype=np.float32) - self.shift) / self.scale

    def _forward(self, x: np.ndarray, out: list[np.ndarray] | None = None) -> list[np.ndarray]:
        """x (N, 2) normalised → [x, every layer's output]; the last is the logit (N, 1).
        ``out``: arrays to write the layers' outputs into (training reuses them every step)."""
        hs = [x]
        last = len(self.layers) - 1
        for i, (W, b) in enumerate(self.layers):
            h = np.matmul(hs[-1], W, out=None if out is None else out[i])
            h += b
            hs.append(np.tanh(h, out=h) if i < last else h)
        return hs

    def _scratch(self, n: int) -> dict[str, list[np.ndarray]]:
        """Work arrays for training on n pairs: allocating them afresh each step costs about as
        much as the arithmetic done in them."""
        if self._work is None or len(self._work["ones"][0]) != n:
            widths = [W.shape[1] for W, _ in self.layers]
            self._work = {"act": [np.empty((n, w), np.float32) for w in widths],
                          "back": [np.empty((n, w), np.float32) for w in widths[:-1]],
                          "tanh'": [np.empty((n, w), np.float32) for w in widths[:-1]],
                          "ones": [np.ones(n, np.float32)]}
        return self._work

    def logits(self, z: np.ndarray) -> np.ndarray:
        """z (N, 2) → logit (N,)."""
        return self._forward(self._normalise(z))[-1][:, 0]

    def prob(self, z: np.ndarray) -> np.ndarray:
        """D(z) (N,): the probability that each pair is the expert's."""
        return sigmoid(self.logits(z).astype(np.float64))

    def loss_grad(self, z: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray]:
        """Binary cross-entropy of D on pairs z (N, 2) with labels y (N,) (1 = expert), averaged,
        and its gradient with respect to ``theta`` (backpropagation through the MLP)."""
        y = np.asarray(y, dtype=np.float32)
        logit, grad = self._logit_grad(self._normalise(z), y)
        return _bce(logit, y), grad.copy()

    def _logit_grad(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The logits (N,) and the BCE's gradient (in ``self._grad``, overwritten next call)."""
        work = self._scratch(len(y))
        hs = self._forward(x, work["act"])
        logit = hs[-1][:, 0]
        g = ((sigmoid(logit) - y) / len(y))[:, None]                  # d loss / d logit
        for i in range(len(self.layers) - 1, -1, -1):                 # hs[i] is layer i's input
            gW, gb = self._grad_layers[i]
            np.matmul(hs[i].T, g, out=gW)
            np.matmul(work["ones"][0], g, out=gb)                      # = g.sum(0), faster
            if i:
                # back through W (a broadcast when g has one column: numpy's k = 1 matmul is
                # slow), then through tanh: tanh' = 1 − tanh²
                W, back, d_tanh = self.layers[i][0], work["back"][i - 1], work["tanh'"][i - 1]
                if g.shape[1] == 1:
                    np.multiply(g, W[:, 0], out=back)
                else:
                    np.matmul(g, W.T, out=back)
                np.multiply(hs[i], hs[i], out=d_tanh)
                np.subtract(1.0, d_tanh, out=d_tanh)
                back *= d_tanh
                g = back
        return logit, self._grad

    def train(self, z_expert: np.ndarray, z_policy: np.ndarray, steps: int) -> float:
        """``steps`` Adam steps on the BCE loss, expert = 1, policy = 0, equal batch sizes
        (the larger set is subsampled deterministically). Returns the last loss."""
        n = min(len(z_expert), len(z_policy))
        x = self._normalise(np.concatenate([z_expert[:n], z_policy[:n]]))
        y = np.concatenate([np.ones(n, np.float32), np.zeros(n, np.float32)])
        loss = float("nan")
        for step in range(steps):
            logit, grad = self._logit_grad(x, y)
            if step == steps - 1:
                loss = _bce(logit, y)   # the loss before this step, as an optimiser reports it
            self.opt.step(grad)
        return loss

    def accuracy(self, z_expert: np.ndarray, z_policy: np.ndarray) -> float:
        """Balanced accuracy: mean of (share of expert pairs called expert) and
        (share of policy pairs called policy)."""
        return 0.5 * float((self.prob(z_expert) > 0.5).mean() + (self.prob(z_policy) <= 0.5).mean())


def _bce(logit: np.ndarray, y: np.ndarray) -> float:
    """Mean binary cross-entropy of sigmoid(logit) against labels y, from the logits."""
    return float(np.mean(softplus(logit) - y * logit))


def reward(logit: np.ndarray) -> np.ndarray:
    """GAIL's reward r = −log(1 − D) = softplus(logit), ≥ 0, finite for any logit."""
    return softplus(np.asarray(logit, dtype=np.float64))


# ---- the policy -----------------------------------------------------------------------------

LOG_SQRT_2PI = 0.5 * np.log(2 * np.pi)


class GaussianPolicy:
    """π(a | s) = N(θ₀ + θ₁·s, σ²), parameters ``params`` = [θ₀, θ₁, log σ]."""

    def __init__(self, theta0: float, theta1: float, sigma: float, lr: float):
        self.params = np.array([theta0, theta1, np.log(sigma)], dtype=np.float64)
        self.opt = Adam(self.params, lr)

    def mean_std(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = np.asarray(s, dtype=np.float64)
        p = self.params
        return p[0] + p[1] * s, np.full_like(s, np.exp(p[2]))

    def sample(self, s: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        p = self.params
        return (p[0] + p[1] * np.asarray(s, dtype=np.float64)) \
            + np.exp(p[2]) * rng.standard_normal(np.shape(s))

    def log_prob(self, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        return self.log_prob_grad(s, a)[0]

    def log_prob_grad(self, s: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """log π(a | s) (N,) and its gradient with respect to ``params`` (3, N)."""
        s = np.asarray(s, dtype=np.float64)
        theta0, theta1, log_sigma = self.params
        inv_sigma = np.exp(-log_sigma)
        u = (np.asarray(a, dtype=np.float64) - (theta0 + theta1 * s)) * inv_sigma   # (a − μ)/σ
        u2 = u * u
        logp = -0.5 * u2 - (log_sigma + LOG_SQRT_2PI)
        d_mu = u * inv_sigma                                          # ∂ log π / ∂μ = (a − μ)/σ²
        return logp, np.stack([d_mu, d_mu * s, u2 - 1.0])            # ∂ / ∂(θ₀, θ₁, log σ)

    def describe(self) -> dict:
        p = self.params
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


def clipped_objective(policy: GaussianPolicy, s: np.ndarray, a: np.ndarray, adv: np.ndarray,
                      old_log_prob: np.ndarray, clip_coef: float) -> tuple[float, np.ndarray]:
    """PPO's surrogate mean(min(ρ·A, clip(ρ, 1 ± ε)·A)), ρ = π(a|s) / π_old(a|s), on flat
    arrays (N,), and its gradient with respect to ``policy.params``. Where the clipped term is
    the smaller one ρ is outside the clip range, so that sample contributes no gradient."""
    logp, dlogp = policy.log_prob_grad(s, a)
    ratio = np.exp(logp - old_log_prob)
    plain = ratio * adv
    clipped = np.minimum(np.maximum(ratio, 1 - clip_coef), 1 + clip_coef) * adv
    d_ratio = np.where(plain <= clipped, adv, 0.0)                    # ∂ min(·) / ∂ρ
    n = len(adv)
    return float(np.add.reduce(np.minimum(plain, clipped))) / n, dlogp @ (d_ratio * ratio) / n


def policy_gradient_step(policy: GaussianPolicy, s: np.ndarray, a: np.ndarray, r: np.ndarray,
                         cfg: PPOConfig = PPOConfig()) -> float:
    """One PPO update from a batch of E fixed-length episodes: s, a, r (E, T).

    Advantage = return-to-go minus its mean at the same time step (a per-step baseline),
    normalised. Returns the surrogate objective of the last epoch (for logging)."""
    G = returns_to_go(r, cfg.gamma)
    adv = G - G.mean(axis=0, keepdims=True)
    if adv.std() <= 1e-9 * (1.0 + np.abs(G).mean()):
        return 0.0  # a reward that never varies says nothing; round-off must not steer Adam
    adv = (adv / adv.std()).ravel()
    s, a = s.ravel(), a.ravel()
    old = policy.log_prob(s, a)
    objective = 0.0
    for _ in range(cfg.epochs):
        objective, grad = clipped_objective(policy, s, a, adv, old, cfg.clip_coef)
        policy.opt.step(-grad)   # ascend the objective
    return objective


# ---- how far apart are the two clouds? --------------------------------------------------------

def energy_distance(x: np.ndarray, y: np.ndarray, y_spread: float | None = None) -> float:
    """Energy distance (Székely) between samples x (N, d) and y (M, d), unbiased form:
    2·E‖X − Y‖ − E‖X − X′‖ − E‖Y − Y′‖. Zero exactly when the distributions agree.
    ``y_spread``: E‖Y − Y′‖ (``mean_distance(y, y, same=True)``) when y is a fixed sample."""
    if y_spread is None:
        y_spread = mean_distance(y, y, same=True)
    return float(2 * mean_distance(x, y) - mean_distance(x, x, same=True) - y_spread)


def mean_distance(p: np.ndarray, q: np.ndarray, same: bool = False) -> float:
    """Mean Euclidean distance between the rows of p (N, d) and of q (M, d); ``same``: p is q,
    so the N zero distances of each row to itself are left out."""
    sq = np.zeros((len(p), len(q)))        # squared distances, one coordinate at a time
    for k in range(p.shape[1]):
        d = np.subtract.outer(p[:, k], q[:, k])
        d *= d
        sq += d
    dist = np.sqrt(sq, out=sq)
    return float(dist.sum() / (len(p) * (len(p) - 1)) if same else dist.mean())
