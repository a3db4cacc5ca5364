"""Generative Adversarial Imitation Learning (Ho & Ermon 2016), small enough to read.

A discriminator D(s, a) ∈ (0, 1) is trained by binary cross-entropy to tell expert pairs
(label 1) from the policy's pairs (label 0). The policy never sees an expert action or an
expert reward: it is improved by a policy-gradient step on the reward −log(1 − D(s, a)) =
softplus(logit), which is high where D mistakes the policy for the expert. (The paper names
the policy class 1 and uses the cost log D; the same game with the labels swapped.)

Everything here is plain numpy with hand-written gradients: the networks are so small that a
torch call would cost more than the arithmetic, and a live session trains them every round.
Only the discriminator's initial weights come from torch: ``nets.mlp``'s (``torch.nn.Linear``'s
initialisation, drawn from a generator of its own; a test holds them equal).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

# the definition ``mlp_init`` draws as (tests/sims/test_gail_init.py holds them equal): a change
# to it changes this sim, so it stays among the sim's sources
from .nets import mlp  # noqa: F401


# ---- the optimiser ----------------------------------------------------------------------------

class Adam:
    """Adam (Kingma & Ba 2015) with bias correction: the update ``torch.optim.Adam`` makes (no
    weight decay), applied in place to one flat parameter vector.

    The moments are kept scaled, m / (1 − β₁) and v / (1 − β₂), so that each takes one
    multiply-add a step; the scale is undone in the step size (see ``step``)."""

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
        # torch: p −= lr/(1 − β₁ᵗ) · m₁ / (√v₂ / √(1 − β₂ᵗ) + eps) with m₁ = (1 − β₁)·m and
        # v₂ = (1 − β₂)·v, i.e. p −= lr (1 − β₁)/((1 − β₁ᵗ) k) · m / (√v + eps/k),
        # k = √((1 − β₂)/(1 − β₂ᵗ))
        k = math.sqrt((1 - b2) / (1 - b2 ** self.t))
        rate, eps = self.lr * (1 - b1) / ((1 - b1 ** self.t) * k), self.eps / k
        m, v, tmp = self.m, self.v, self._tmp
        if len(m) <= SMALL and m.dtype == np.float64:
            self._step_floats(grad, b1, b2, rate, eps)
            return
        m *= b1
        m += grad                       # m = Σ β₁ᵏ g: the first moment / (1 − β₁)
        np.multiply(grad, grad, out=tmp)
        v *= b2
        v += tmp                        # v = Σ β₂ᵏ g²: the second moment / (1 − β₂)
        np.sqrt(v, out=tmp)
        tmp += eps
        np.divide(m, tmp, out=tmp)
        tmp *= rate
        self.params -= tmp

    def _step_floats(self, grad: np.ndarray, b1: float, b2: float, rate: float,
                     eps: float) -> None:
        """``step``'s arithmetic, the same operations in the same order, on Python floats: for
        a few parameters (the policy's three) numpy's cost per call is all there is."""
        m, v, p = [], [], []
        for g, m0, v0, p0 in zip(np.asarray(grad).tolist(), self.m.tolist(), self.v.tolist(),
                                 self.params.tolist()):
            m1, v1 = m0 * b1 + g, v0 * b2 + g * g
            m.append(m1)
            v.append(v1)
            p.append(p0 - m1 / (math.sqrt(v1) + eps) * rate)
        self.m[:], self.v[:], self.params[:] = m, v, p


#: up to this many (float64) parameters, Adam steps on Python floats
SMALL = 8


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
    as float64 here), layer after layer, each as W (d_in, d_out) followed by b (d_out,); those
    d_in + 1 rows are also one block (W over b) that multiplies a layer input with a row of ones
    appended, so every layer is a single matrix product and its gradient one more.
    ``layers`` holds (W, b) views into ``theta``; gradients use the same layout.

    The passes work feature by pair ((d, N) arrays, one column a pair): a layer's output rows
    are then the first rows of the next layer's input, written in place above its row of
    ones. Training on N pairs reuses those arrays from step to step (allocating them afresh
    costs about as much as the arithmetic done in them)."""

    def __init__(self, hidden: int = 32, lr: float = 3e-3, seed: int = 0,
                 scale: tuple[float, float] = (1.0, 1.0), shift: tuple[float, float] = (0.0, 0.0)):
        self.shapes = [(2, hidden), (hidden, hidden), (hidden, 1)] if hidden else [(2, 1)]
        init = mlp_init(self.shapes, seed)
        self.theta = np.zeros(sum((i + 1) * o for i, o in self.shapes), dtype=np.float32)
        self._blocks = self._views(self.theta)
        self.layers = [(B[:-1], B[-1]) for B in self._blocks]
        for (W, b), w0, b0 in zip(self.layers, init[0::2], init[1::2]):
            W[...], b[...] = w0, b0
        self._grad = np.zeros_like(self.theta)          # reused by every backward pass
        self._grad_blocks = self._views(self._grad)
        self._work: dict[int, _Work] = {}
        self.opt = Adam(self.theta, lr)
        self.shift = np.asarray(shift, dtype=np.float32)[:, None]
        self.scale = np.asarray(scale, dtype=np.float32)[:, None]

    def _views(self, flat: np.ndarray) -> list[np.ndarray]:
        """Each layer's (d_in + 1, d_out) block [W; b] of a flat parameter (or gradient) vector."""
        out, at = [], 0
        for i, o in self.shapes:
            out.append(flat[at:at + (i + 1) * o].reshape(i + 1, o))
            at += (i + 1) * o
        return out

    def _scratch(self, n: int) -> _Work:
        """The work arrays for passes over n pairs, kept per n (a live round uses three sizes)."""
        work = self._work.get(n)
        if work is None:
            work = self._work[n] = _Work(self._blocks, self._grad_blocks, n)
        return work

    def _load(self, work: _Work, *zs: np.ndarray) -> None:
        """Normalised pairs (each z (N_k, 2), side by side) into the input rows of ``work``."""
        x, at = work.inputs[0][:-1], 0
        for z in zs:
            np.subtract(np.asarray(z).T, self.shift, out=x[:, at:at + len(z)], casting="same_kind")
            at += len(z)
        x /= self.scale

    def _forward(self, work: _Work) -> np.ndarray:
        """The logits (1, N) of the pairs loaded into ``work``; every layer's output stays
        in ``work.inputs`` for the backward pass."""
        for BT, x, h in work.hidden:
            np.matmul(BT, x, out=h)
            np.tanh(h, out=h)
        BT, x, logit = work.head
        return np.matmul(BT, x, out=logit)

    def _backward(self, work: _Work, g: np.ndarray) -> np.ndarray:
        """The gradient (``self._grad``, overwritten next call) of a loss whose gradient with
        respect to the logits is g = ``work.g`` (1, N), after ``_forward`` on the same work
        arrays."""
        assert g is work.g
        for x, gT, grad, through in work.down:        # from the head down; x: the layer's input
            np.matmul(x, gT, out=grad)                # [W; b] at once
            if through is not None:
                # back through W (a broadcast when g has one row: numpy's k = 1 matmul is
                # slow), then through tanh: tanh' = 1 − tanh²
                W, g, back, d_tanh, h = through
                if len(g) == 1:
                    np.multiply(W, g, out=back)
                else:
                    np.matmul(W, g, out=back)
                np.multiply(h, h, out=d_tanh)
                np.subtract(1.0, d_tanh, out=d_tanh)
                back *= d_tanh
        return self._grad

    def logits(self, z: np.ndarray) -> np.ndarray:
        """z (N, 2) → logit (N,)."""
        work = self._scratch(len(z))
        self._load(work, z)
        return self._forward(work)[0].copy()

    def prob(self, z: np.ndarray) -> np.ndarray:
        """D(z) (N,): the probability that each pair is the expert's."""
        return sigmoid(self.logits(z).astype(np.float64))

    def loss_grad(self, z: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray]:
        """Binary cross-entropy of D on pairs z (N, 2) with labels y (N,) (1 = expert), averaged,
        and its gradient with respect to ``theta`` (backpropagation through the MLP)."""
        work = self._scratch(len(z))
        self._load(work, z)
        y = np.asarray(y, dtype=np.float32)
        logit = self._forward(work)
        loss = _bce(logit[0], y)
        return loss, self._backward(work, _bce_grad(logit, 1 - 2 * y, work.g)).copy()

    def train(self, z_expert: np.ndarray, z_policy: np.ndarray, steps: int) -> float:
        """``steps`` Adam steps on the BCE loss, expert = 1, policy = 0, equal batch sizes
        (the larger set is subsampled deterministically). Returns the last loss."""
        n = min(len(z_expert), len(z_policy))
        work = self._scratch(2 * n)
        self._load(work, z_expert[:n], z_policy[:n])
        y = np.concatenate([np.ones(n, np.float32), np.zeros(n, np.float32)])
        signs = 1 - 2 * y
        loss = float("nan")
        for step in range(steps):
            logit = self._forward(work)
            if step == steps - 1:
                loss = _bce(logit[0], y)   # the loss before this step, as an optimiser reports it
            self.opt.step(self._backward(work, _bce_grad(logit, signs, work.g)))
        return loss

    def accuracy(self, z_expert: np.ndarray, z_policy: np.ndarray) -> float:
        """Balanced accuracy: mean of (share of expert pairs called expert) and
        (share of policy pairs called policy)."""
        work = self._scratch(len(z_expert) + len(z_policy))
        self._load(work, z_expert, z_policy)
        logit = self._forward(work)[0]
        # both sets in one pass, decided as ``prob`` decides
        expert = sigmoid(logit[:len(z_expert)].astype(np.float64)) > 0.5
        policy = sigmoid(logit[len(z_expert):].astype(np.float64)) <= 0.5
        return 0.5 * float(expert.mean() + policy.mean())


def mlp_init(shapes: list[tuple[int, int]], seed: int) -> list[np.ndarray]:
    """[W0ᵀ, b0, W1ᵀ, b1, ...] (float32) of layers (d_in, d_out): the weights that
    ``nets.mlp(..., seed=seed)`` starts from — ``torch.nn.Linear``'s initialisation (weight
    then bias, layer by layer, U(±1/√d_in) each), drawn from a generator of its own: a seventh
    of the cost of building the torch modules, and torch's global generator is left alone."""
    gen = torch.Generator().manual_seed(seed)
    out = []
    for d_in, d_out in shapes:
        W, b = torch.empty(d_out, d_in), torch.empty(d_out)
        torch.nn.init.kaiming_uniform_(W, a=math.sqrt(5), generator=gen)   # as Linear does
        bound = 1 / math.sqrt(d_in)
        torch.nn.init.uniform_(b, -bound, bound, generator=gen)
        out += [W.numpy().T, b.numpy()]
    return out


class _Work:
    """A discriminator's work arrays for passes over n pairs: each layer's input (d_in + 1, n)
    whose last row is ones, the logits and their gradient, and per layer above the first the
    backward pass's buffers; and the passes' operands, in order, as views of these arrays and
    of the weight and gradient blocks (views made once, not every step)."""

    def __init__(self, blocks: list[np.ndarray], grad_blocks: list[np.ndarray], n: int):
        self.inputs = [np.ones((B.shape[0], n), np.float32) for B in blocks]
        self.logit = np.empty((1, n), np.float32)
        self.g = np.empty((1, n), np.float32)
        last = len(blocks) - 1
        #: forward: (Bᵀ, the layer's input, its output) of each tanh layer, then of the head
        self.hidden = [(blocks[i].T, self.inputs[i], self.inputs[i + 1][:-1]) for i in range(last)]
        self.head = (blocks[last].T, self.inputs[last], self.logit)
        #: backward, from the head down: (the layer's input, its output's gradient transposed,
        #: its block's gradient, and above the first layer what the gradient flows back
        #: through: (W, the output's gradient, the input's gradient, tanh' buffer, the input))
        self.down: list[tuple] = []
        g = self.g
        for i in range(last, -1, -1):
            through = None
            if i:
                back = np.empty((blocks[i].shape[0] - 1, n), np.float32)
                through = (blocks[i][:-1], g, back, np.empty_like(back), self.inputs[i][:-1])
            self.down.append((self.inputs[i], g.T, grad_blocks[i], through))
            if i:
                g = back


def _bce_grad(logit: np.ndarray, signs: np.ndarray, out: np.ndarray) -> np.ndarray:
    """d mean BCE / d logit = (sigmoid(logit) − y) / N for logits (1, N) and ``signs`` = 1 − 2y,
    written into ``out``: sigmoid(x) − y = (tanh(x / 2) + 1 − 2y) / 2."""
    np.multiply(logit, 0.5, out=out)
    np.tanh(out, out=out)
    out += signs
    out *= 0.5 / logit.shape[1]
    return out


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
        theta0, theta1, log_sigma = self.params.tolist()   # floats: numpy scalars are slow
        return (theta0 + theta1 * np.asarray(s, dtype=np.float64)) \
            + math.exp(log_sigma) * rng.standard_normal(np.shape(s))

    def log_prob(self, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        """log π(a | s) (N,): ``log_prob_grad``'s first value, the same operations, without
        the gradient."""
        s = np.asarray(s, dtype=np.float64)
        theta0, theta1, log_sigma = self.params
        u = (np.asarray(a, dtype=np.float64) - (theta0 + theta1 * s)) * np.exp(-log_sigma)
        return -0.5 * (u * u) - (log_sigma + LOG_SQRT_2PI)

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
    if gamma == 1.0:   # the same sums in the same order, without a loop
        return np.cumsum(r[:, ::-1], axis=1)[:, ::-1]
    G = np.zeros_like(r)
    running = np.zeros(len(r))
    for t in range(r.shape[1] - 1, -1, -1):
        running = r[:, t] + gamma * running
        G[:, t] = running
    return G


def clipped_objective(policy: GaussianPolicy, s: np.ndarray, a: np.ndarray, adv: np.ndarray,
                      old_log_prob: np.ndarray, clip_coef: float) -> tuple[float, np.ndarray]:
    """PPO's surrogate mean(min(ρ·A, clip(ρ, 1 ± ε)·A)), ρ = π(a|s) / π_old(a|s), on flat
    arrays (N,), and its gradient with respect to ``policy.params``."""
    return ClippedObjective(s, a, adv, old_log_prob, clip_coef)(policy)


class ClippedObjective:
    """``clipped_objective`` on one batch, with what its epochs share worked out once.

    min(ρA, clip(ρ)A) = |A|·min(σ_A ρ, c) with σ_A = sign(A) and c = 1 + ε where A > 0, else
    −(1 − ε): the clip that binds depends only on A's sign. The plain term is the smaller
    (so the sample's gradient is A·ρ·∇log π, else 0: ρ is outside the clip range) exactly
    where σ_A ρ ≤ c."""

    def __init__(self, s: np.ndarray, a: np.ndarray, adv: np.ndarray, old_log_prob: np.ndarray,
                 clip_coef: float):
        s, a, adv = (np.asarray(x, dtype=np.float64) for x in (s, a, adv))
        n = len(adv)
        self.sa = np.stack([np.ones(n), s, a])                # u = (a − θ₀ − θ₁s)/σ = c · sa
        self.s = s
        positive = adv > 0
        self.sign = np.where(positive, 1.0, -1.0)
        self.cap = np.where(positive, 1 + clip_coef, -(1 - clip_coef))
        self.abs_adv = np.abs(adv)
        self.base = -(np.asarray(old_log_prob, dtype=np.float64) + LOG_SQRT_2PI)
        self.jac = np.empty((3, n))                           # rows u, u·s, u² − 1
        self.tmp = np.empty(n)
        self.n = n

    def __call__(self, policy: GaussianPolicy) -> tuple[float, np.ndarray]:
        theta0, theta1, log_sigma = policy.params.tolist()
        inv_sigma = math.exp(-log_sigma)
        jac, tmp = self.jac, self.tmp
        u = np.matmul((-theta0 * inv_sigma, -theta1 * inv_sigma, inv_sigma), self.sa, out=jac[0])
        np.multiply(u, self.s, out=jac[1])
        u2 = np.multiply(u, u, out=jac[2])
        # ρ = exp(log π − log π_old) = exp(−u²/2 − log π_old − log √(2π)) / σ
        np.multiply(u2, -0.5, out=tmp)
        tmp += self.base
        ratio = np.exp(tmp, out=tmp)
        ratio *= inv_sigma
        q = np.multiply(ratio, self.sign, out=ratio)         # σ_A ρ
        inside = q <= self.cap
        objective = float(self.abs_adv @ np.minimum(q, self.cap))
        q *= self.abs_adv                                     # = A·ρ
        q *= inside                                           # w: A·ρ where it is inside
        u2 -= 1.0
        # ∂ log π / ∂(θ₀, θ₁, log σ) = (u/σ, u·s/σ, u² − 1): the gradient is w's weighted sums
        g0, g1, g2 = (jac @ q).tolist()
        n = self.n
        return objective / n, np.array([g0 * inv_sigma / n, g1 * inv_sigma / n, g2 / n])


def policy_gradient_step(policy: GaussianPolicy, s: np.ndarray, a: np.ndarray, r: np.ndarray,
                         cfg: PPOConfig = PPOConfig()) -> float:
    """One PPO update from a batch of E fixed-length episodes: s, a, r (E, T).

    Advantage = return-to-go minus its mean at the same time step (a per-step baseline),
    normalised. Returns the surrogate objective of the last epoch (for logging)."""
    G = returns_to_go(r, cfg.gamma)
    adv = G - G.mean(axis=0, keepdims=True)
    spread = adv.std()
    if spread <= 1e-9 * (1.0 + np.abs(G).mean()):
        return 0.0  # a reward that never varies says nothing; round-off must not steer Adam
    adv = (adv / spread).ravel()
    s, a = s.ravel(), a.ravel()
    surrogate = ClippedObjective(s, a, adv, policy.log_prob(s, a), cfg.clip_coef)
    objective = 0.0
    for _ in range(cfg.epochs):
        objective, grad = surrogate(policy)
        grad *= -1.0
        policy.opt.step(grad)   # ascend the objective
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
    so the N zero distances of each row to itself are left out.

    The N·M distances are worked out in float32 (each within about 1e-7 of its float64 value,
    at a third of the cost), row by row against all of q (a contiguous, vectorised loop; an
    ``outer`` is not), each row of M summed in float32 and the N row sums in float64."""
    # (d, N), (d, M), each coordinate contiguous: the loops below then run vectorised
    p32, q32 = (np.ascontiguousarray(np.asarray(x, np.float32).T) for x in (p, q))
    sq = np.subtract(p32[0][:, None], q32[0])   # squared distances, one coordinate at a time
    sq *= sq
    d = np.empty_like(sq)
    for k in range(1, len(p32)):
        np.subtract(p32[k][:, None], q32[k], out=d)
        d *= d
        sq += d
    total = float(np.sqrt(sq, out=sq).sum(axis=1).sum(dtype=np.float64))
    return total / (len(p) * (len(p) - 1) if same else len(p) * len(q))
