"""The bench's policies and how each is learned from the two demonstrators.

Two kinds of policy drive the same car through the same ``drive`` loop:

* ``SteeringPolicy`` — an MSE regressor obs → steering, one decision per step (BC, DAgger);
* ``ChunkPolicy`` — a generative model obs → a chunk of future positions (the lane-frame
  offsets at the next H stations), sampled, then followed by the car's position servo for
  ``n_exec`` steps before re-planning (Diffusion Policy / ACT position control). The sampler
  is a mixture density net (``gmm``), a CVAE decoder with z ~ N(0, I) (``cvae``) or a DDIM
  sampler of a DDPM ε-network (``diffusion``, ``diffusion_dagger``).

Nothing here knows which method it is training beyond the model it fits and the data it
fits on: BC sees only the clean demonstrations (perceived with a little noise); the chunk
learners (BC over chunks and the generative policies) the demonstrated states moved a little
off the path and labelled by both demonstrators (``asked_both``); the two DAgger variants also
the states their own driving reached, labelled by a queried demonstrator.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from . import bench_world as bw
from .learn import ddpm
from .learn.cvae import CVAEConfig, NumpyCVAE, train_cvae
from .learn.dagger import aggregate, beta, dagger, dagger_loop
from .learn.gmm import MDNConfig, NumpyMDN, train_mdn
from .learn.nets import FitConfig, NumpyMLP, fit, mlp, to_weights


# ---- driving a batch of cars ---------------------------------------------------------------

@dataclass
class Episodes:
    """The outcome of n episodes driven side by side (arrays of shape (n,))."""
    success: np.ndarray
    departed: np.ndarray
    hit: np.ndarray
    fork: np.ndarray
    """+1 passed the rock on the left, −1 on the right, 0 never reached it"""
    states: np.ndarray | None = None
    """(M, 3) every (x, y, θ) at which a live car was steered, if recorded"""


def start_states(n: int):
    x = np.zeros(n)
    return x, bw.centre(x), np.arctan(bw.centre_slope(x))


def drive(policy, n: int, noise, seed, record: bool = False) -> Episodes:
    """Drive n cars with ``policy`` (``begin(n)``, ``act(x, y, θ, rng) → u``) to the end of the
    lane or their first failure. ``noise``: a number or (n,). The skid noise and the policy's
    own sampling draw from separate streams of ``seed``, so every method meets the same skids."""
    w = bw.W0
    noise_rng, policy_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    x, y, th = start_states(n)
    alive = np.ones(n, bool)
    departed, hit, fork = np.zeros(n, bool), np.zeros(n, bool), np.zeros(n)
    noise = np.broadcast_to(np.asarray(noise, dtype=np.float64), (n,))
    policy.begin(n)
    seen = []
    for _ in range(w.max_steps):
        if record:
            seen.append(np.stack([x, y, th], 1)[alive])
        u = policy.act(x, y, th, policy_rng)
        xn, yn, thn = bw.step_cars(x, y, th, u, noise, noise_rng)
        passing = alive & (x < w.rock_x) & (xn >= w.rock_x)
        fork = np.where(passing, np.sign(yn - bw.centre(xn)), fork)
        x, y, th = np.where(alive, xn, x), np.where(alive, yn, y), np.where(alive, thn, th)
        d, h = bw.failures(x, y)
        departed |= d & alive
        hit |= h & alive
        alive &= ~(d | h) & (x < w.length)
        if not alive.any():
            break
    success = (x >= w.length) & ~departed & ~hit
    return Episodes(success, departed, hit, np.where(hit, 0.0, fork),
                    np.concatenate(seen) if record else None)


class FnPolicy:
    """Wrap ``f(states (n, 3)) → u`` (the form ``learn.dagger`` works with) as a drivable policy."""

    def __init__(self, f):
        self.f = f

    def begin(self, n):
        pass

    def act(self, x, y, th, rng):
        return self.f(np.stack([x, y, th], 1))


def demonstrations():
    """The clean demonstrations: each demonstrator drives the lane once without noise.
    Returns states (N, 3) and which demonstrator drove each (N,) ±1 (left, right)."""
    states, sides = [], []
    for side in (1.0, -1.0):
        ep = drive(FnPolicy(lambda s, side=side: bw.expert_steer(side, *s.T)), 1, 0.0, 0, True)
        states.append(ep.states)
        sides.append(np.full(len(ep.states), side))
    return np.concatenate(states), np.concatenate(sides)


def jitter(obs: np.ndarray, rng: np.random.Generator, copies: int, cfg: "TrainConfig"):
    """``copies`` noisy copies of observations (N, 7) → (copies·N, 7): the car's own offset and
    heading are perceived with a little noise (the same for every learner; it plays the role of
    Diffusion Policy's observation augmentation). Pair with ``np.tile(labels, (copies, 1))``."""
    out = np.tile(obs, (copies, 1))
    out[:, 0] += cfg.jitter_e * rng.standard_normal(len(out))
    out[:, 1] += 4 * cfg.jitter_psi * rng.standard_normal(len(out))
    return out


def asked_both(states: np.ndarray, rng: np.random.Generator, cfg: "TrainConfig"):
    """The chunk learners' data, DART-style (Laskey et al. 2017): ``jitter_copies`` copies of
    the demonstrated states (N, 3), each moved off the path by the same noise as ``jitter``
    (offset ``jitter_e``, heading ``jitter_psi``), and every one labelled by *both*
    demonstrators with the chunk each would drive from there. Where the car is still in the
    middle of the lane the data says "from here, one went left and one went right"; once it is
    out on one side, both answers are that side's (``bench_world.chunk_labeller``).
    Returns observations (2·copies·N, 7) and chunks (2·copies·N, H)."""
    S = np.tile(states, (cfg.jitter_copies, 1))
    S[:, 1] += cfg.jitter_e * rng.standard_normal(len(S))
    S[:, 2] += cfg.jitter_psi * rng.standard_normal(len(S))
    S = np.concatenate([S, S])
    sides = bw.chunk_labeller(np.repeat([1.0, -1.0], len(S) // 2), S[:, 0], S[:, 1])
    return bw.observe(*S.T), bw.expert_chunk(sides, *S.T)


def random_demonstrator(rng):
    """DAgger's queryable expert: each query goes to one of the two demonstrators at random."""
    return lambda n: np.where(rng.random(n) < 0.5, 1.0, -1.0)


# ---- steering policies (BC, DAgger) ----------------------------------------------------------

class SteeringPolicy:
    """u = MLP(observe(s)), clipped to the steering range."""

    def __init__(self, weights):
        self.net = NumpyMLP(weights)

    def __call__(self, states):
        return self.act(*states.T, None)

    def begin(self, n):
        pass

    def act(self, x, y, th, rng):
        return bw._clip1(self.net(bw.observe(x, y, th))[:, 0])


class _Regressor:
    """A fit-able steering regressor for ``learn.dagger`` (keeps its torch module)."""

    def __init__(self, model):
        self.model = model
        self.policy = SteeringPolicy(to_weights(model))

    def __call__(self, states):
        return self.policy(states)


def steering_fit_fn(cfg: "TrainConfig", rng: np.random.Generator):
    """MSE regression of the expert's steering on jittered observations; weight decay keeps
    the response to what the data never varies (in clean demos: the offset and heading error)
    near zero."""

    def fit_fn(states, labels, prev):
        model = prev.model if prev is not None else mlp(bw.OBS_DIM, 1, 64, 2, seed=0)
        k = cfg.jitter_copies if prev is None else 1
        X = jitter(bw.observe(*states.T), rng, k, cfg)
        fit(model, X, np.tile(labels, k)[:, None], cfg.dagger_warm if prev is not None else cfg.bc)
        return _Regressor(model)

    return fit_fn


def rollout_fn(episodes: int, noise_range=(0.0, 0.15)):
    """DAgger's collector: drive ``episodes`` cars with ``act`` at noise levels spread over the
    range; return every state they were steered in."""

    def run(act, rng):
        noise = rng.uniform(*noise_range, episodes)
        return drive(FnPolicy(act), episodes, noise, int(rng.integers(2**31)), record=True).states

    return run


# ---- chunk policies (GMM, CVAE, Diffusion) ---------------------------------------------------

class ChunkPolicy:
    """Sample a chunk of positions, follow it with the servo for ``n_exec`` steps, re-plan.

    Every re-plan draws a fresh sample: new noise for the diffusion's x_T, a new z for the
    CVAE, a new uniform for the mixture's component (as Diffusion Policy and ACT do at run
    time). Nothing is fixed once per episode; what keeps successive chunks on one fork is the
    model itself, which has only seen a car left of the rock drive left. A deterministic
    ``sampler`` (``latent_dim`` 0, the MSE chunk regressor) is the same loop without a sample.
    """

    def __init__(self, sampler, latent_dim: int, n_exec: int = 8):
        self.sampler = sampler          # sampler(obs (n, c), latent (n, k)) → chunks (n, H)
        self.latent_dim = latent_dim
        self.n_exec = n_exec

    def begin(self, n):
        self.plan = np.zeros((n, bw.CHUNK_H))
        self.plan_x0 = np.zeros(n)
        self.age = np.full(n, self.n_exec)

    def act(self, x, y, th, rng):
        due = self.age >= self.n_exec
        if due.any():
            latent = rng.standard_normal((int(due.sum()), self.latent_dim))
            self.plan[due] = self.sampler(bw.observe(x[due], y[due], th[due]), latent)
            self.plan_x0[due] = x[due]
            self.age[due] = 0
        self.age += 1
        return bw.servo(x, y, th, bw.chunk_path(self.plan, self.plan_x0))


def diffusion_policy(weights, steps: int, n_exec: int) -> ChunkPolicy:
    """DDIM from a fresh x_T ~ N(0, I) per chunk (deterministic given that x_T)."""
    net, schedule = ddpm.NumpyEpsNet(weights), ddpm.Schedule(int(weights["T"]))
    sampler = lambda obs, xT: ddpm.sample(net, schedule, obs, len(obs), steps, "ddim",  # noqa: E731
                                          x_T=xT)
    return ChunkPolicy(sampler, net.d, n_exec)


def gmm_policy(weights, n_exec: int) -> ChunkPolicy:
    mdn = NumpyMDN(weights)
    return ChunkPolicy(mdn.sample_from, mdn.d + 1, n_exec)


def mse_chunk_policy(layers, n_exec: int) -> ChunkPolicy:
    """BC over chunks: the MSE regressor's one chunk per observation (its mean), then the
    same servo and re-planning as the generative policies."""
    net = NumpyMLP(layers)
    return ChunkPolicy(lambda obs, _latent: net(obs), 0, n_exec)


def cvae_policy(weights, n_exec: int) -> ChunkPolicy:
    cvae = NumpyCVAE(weights)
    return ChunkPolicy(cvae.decode, cvae.z_dim, n_exec)


# ---- training ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class TrainConfig:
    """How the bench's seven policies are trained (all from the same two demonstrators)."""
    bc: FitConfig = FitConfig(epochs=400, batch_size=1024, lr=3e-3, weight_decay=1e-3)
    """BC and DAgger's round 0: full-batch Adam on the clean demonstrations"""
    bc_chunks: FitConfig = FitConfig(epochs=400, batch_size=2048, lr=3e-3, weight_decay=1e-4)
    """BC over chunks: MSE regression of the demonstrators' position chunks"""
    dagger_warm: FitConfig = FitConfig(epochs=10, batch_size=2048, lr=2e-3, weight_decay=1e-3)
    """each DAgger round: warm-started, a few passes over the aggregate"""
    dagger_rounds: int = 8
    dagger_episodes: int = 16
    """cars driven per DAgger round (noise spread over 0–0.15)"""
    mdn: MDNConfig = MDNConfig(iters=750, batch_size=512)
    """the module's default samples (1500 × 256) in half the steps"""
    cvae: CVAEConfig = CVAEConfig()
    """(at 1000 × 512 it hits the rock about twice as often)"""
    eps: ddpm.EpsNetConfig = ddpm.EpsNetConfig(hidden=96, layers=3, iters=8000)
    """trained to convergence: at 2000 steps its samples still ignored much of the car's
    offset (from a car well out on the right branch, one chunk in ten went left); 4000 steps
    of 512 (the same samples) leave it hitting the rock about twice as often"""
    eps_round: ddpm.EpsNetConfig = ddpm.EpsNetConfig(hidden=96, layers=3, iters=1000,
                                                     batch_size=512)
    """each diffusion+DAgger round: the previous round's ε-net (round 0: ``eps``'s), trained
    further on the aggregate (warm start, as DAgger's steering rounds are)"""
    chunk_dagger_rounds: int = 3
    jitter_e: float = 0.1
    """std of the noise on the lateral offset (lane units): the steering learners perceive the
    clean demonstrations with it (``jitter``); the chunk learners are shown demonstrated states
    moved off the path by it, labelled by both demonstrators (``asked_both``)"""
    jitter_psi: float = 0.03
    """... and on the heading (rad)"""
    jitter_copies: int = 8
    """noisy copies of each clean demonstration"""
    ddim_steps: int = 8
    n_exec: int = 8
    """steps of a chunk executed before re-planning (T_a)"""


def train_chunk_regressor(obs: np.ndarray, chunks: np.ndarray, cfg: TrainConfig) -> dict:
    """BC over chunks: MSE regression obs (N, 7) → chunk (N, H); a ``models`` entry."""
    net = mlp(bw.OBS_DIM, bw.CHUNK_H, 64, 2, seed=0)
    fit(net, obs, chunks, cfg.bc_chunks)
    return {"kind": "chunk_mse", "layers": to_weights(net)}


def _beta(rounds):
    """Linear β reaching 0 halfway through ``rounds``."""
    return lambda i: beta(i, max(1, rounds // 2))


def train_all(cfg: TrainConfig, progress=lambda task, done, total: None) -> dict:
    """Train every method; ``progress(method id, done, total)`` counts the whole job (one share
    per DAgger round, per plain method and per Diffusion + DAgger round), so it keeps moving."""
    torch.set_num_threads(1)
    per = 100                                                             # units per share
    total = per * (cfg.dagger_rounds + 1 + 4 + cfg.chunk_dagger_rounds)
    share = {"dagger": 0, "bc_chunks": cfg.dagger_rounds + 1}
    for k, name in enumerate(("gmm", "cvae", "diffusion", "diffusion_dagger")):
        share[name] = share["bc_chunks"] + 1 + k

    def tell(task, within=0.0, offset=0):
        progress(task, min(total, per * (share[task] + offset) + int(per * within)), total)

    rng = np.random.default_rng(0)
    S, sides = demonstrations()                                           # (N, 3), (N,)
    U = bw.expert_steer(sides, *S.T)                                      # (N,) steering labels
    models = {}

    # BC is DAgger's round 0; DAgger then aggregates states its own driving reached.
    query = random_demonstrator(rng)
    expert = lambda st: bw.expert_steer(query(len(st)), *st.T)            # noqa: E731
    fit_fn = steering_fit_fn(cfg, rng)

    def on_round(i, policy, info):
        if i == 0:
            models["bc"] = {"kind": "steer", "layers": to_weights(policy.model)}
        tell("dagger", offset=i + 1)

    policy, _ = dagger(rollout_fn(cfg.dagger_episodes), expert, fit_fn, cfg.dagger_rounds,
                       demos=(S, U), beta_fn=_beta(cfg.dagger_rounds), rng=rng, on_round=on_round)
    models["dagger"] = {"kind": "steer", "layers": to_weights(policy.model)}

    Oj, Cj = asked_both(S, rng, cfg)                      # the chunk learners' (obs, chunks)
    tell("bc_chunks")
    models["bc_chunks"] = train_chunk_regressor(Oj, Cj, cfg)
    tell("gmm")
    models["gmm"] = {"kind": "gmm", "weights": train_mdn(Oj, Cj, cfg.mdn)}
    tell("cvae")
    models["cvae"] = {"kind": "cvae", "weights": train_cvae(Oj, Cj, cfg.cvae)}
    tell("diffusion")
    eps = ddpm.train_eps_net(Cj, Oj, cfg.eps, progress=lambda i, n: tell("diffusion", i / n))
    models["diffusion"] = {"kind": "diffusion", "weights": eps}

    # Diffusion + DAgger: the diffusion policy drives, a queried demonstrator (either one at
    # random, as for DAgger, answering as for every chunk learner: ``chunk_labeller``) labels
    # the states with the chunk of positions it would drive from there; retrain on the aggregate.
    data = (Oj, Cj)
    rounds = cfg.chunk_dagger_rounds

    def collect_round(learner, b, i):
        if i == 0:
            return None            # the diffusion policy above is round 0, trained on (Oj, Cj)
        tell("diffusion_dagger", offset=i - 1)
        pol = MixedChunkPolicy(diffusion_policy(learner, cfg.ddim_steps, cfg.n_exec), b)
        noise = rng.uniform(0.0, 0.15, cfg.dagger_episodes)
        st = drive(pol, cfg.dagger_episodes, noise, int(rng.integers(2**31)), record=True).states
        labeller = bw.chunk_labeller(query(len(st)), st[:, 0], st[:, 1])
        return (jitter(bw.observe(*st.T), rng, 1, cfg), bw.expert_chunk(labeller, *st.T))

    def refit(new, learner, i):
        nonlocal data
        if new is None:
            return eps
        data = aggregate(data, new)
        return ddpm.train_eps_net(data[1], data[0], cfg.eps_round, init=learner)

    learner = dagger_loop(collect_round, refit, rounds, _beta(2 * rounds))
    models["diffusion_dagger"] = {"kind": "diffusion", "weights": learner}
    tell("diffusion_dagger", offset=rounds)
    return models


class MixedChunkPolicy:
    """β·expert + (1 − β)·learner, mixed per step (the demonstrator drives its own fork)."""

    def __init__(self, learner: ChunkPolicy, beta: float):
        self.learner, self.beta = learner, beta

    def begin(self, n):
        self.learner.begin(n)
        self.side = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)

    def act(self, x, y, th, rng):
        u = self.learner.act(x, y, th, rng)
        if self.beta <= 0:
            return u
        return np.where(rng.random(len(x)) < self.beta, bw.expert_steer(self.side, x, y, th), u)


def make_policy(entry: dict, ddim_steps: int = 8, n_exec: int = 8):
    """A drivable policy from one trained ``models`` entry."""
    kind = entry["kind"]
    if kind == "steer":
        return SteeringPolicy(entry["layers"])
    if kind == "gmm":
        return gmm_policy(entry["weights"], n_exec)
    if kind == "chunk_mse":
        return mse_chunk_policy(entry["layers"], n_exec)
    if kind == "cvae":
        return cvae_policy(entry["weights"], n_exec)
    if kind == "diffusion":
        return diffusion_policy(entry["weights"], ddim_steps, n_exec)
    raise ValueError(f"unknown policy kind {kind!r}")
