"""Chapters 5–6 — GAIL: imitation as matching the expert's distribution of (s, a) pairs.

A 1-D world with fixed-length episodes: a point starts near s = 1 and each action moves it,
s' = s + dt·a. The expert steers home, a = −s plus a little noise, so its pairs z = (s, a)
lie along a diagonal line. The policy, a Gaussian π(a | s) = N(θ₀ + θ₁·s, σ²), starts out
pushing the wrong way with a wide spread. Nobody tells it the expert's actions or any task
reward: each round a discriminator learns to tell expert pairs from the policy's, and the
policy takes one policy-gradient (PPO) step on the reward −log(1 − D(s, a)). As the policy's
pairs come to look like the expert's, the discriminator's accuracy falls towards a coin flip.

Distance between the two clouds is the energy distance (``sims.learn.gail.energy_distance``)
between the policy's pairs and a held-out set of expert pairs: zero only when the two
distributions agree, not merely their means.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from pydantic import BaseModel, ConfigDict, Field

from .base import Command, Evaluate, Param, ProgressFn, Sim, StateModel, no_progress
from .learn.gail import (Discriminator, GaussianPolicy, PPOConfig, energy_distance,
                         mean_distance, policy_gradient_step, reward)


@dataclass(frozen=True)
class GailConfig:
    """World, expert and learning settings."""
    horizon: int = 8
    """steps per episode (fixed: a positive reward would otherwise pay for surviving)"""
    dt: float = 0.25
    start: tuple[float, float] = (1.0, 0.15)
    """mean and std of the starting state"""
    expert_gain: float = 1.0
    """the expert's action is −expert_gain · s ..."""
    expert_noise: float = 0.1
    """... plus Gaussian noise of this std"""
    expert_episodes: int = 50
    """the fixed batch of expert demonstrations (400 pairs) the discriminator learns from"""
    heldout_episodes: int = 25
    """more expert episodes, never trained on, for measuring accuracy and distance"""
    expert_seed: int = 2016
    policy_init: tuple[float, float, float] = (0.6, 0.0, 0.3)
    """θ₀, θ₁, σ of the initial policy"""
    policy_lr: float = 0.03
    episodes_per_round: int = 25
    """policy rollouts per round (200 pairs, the dots)"""
    d_hidden: int = 32
    d_lr: float = 3e-3
    d_steps: int = 20
    """discriminator Adam steps per Train D"""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    s_range: tuple[float, float] = (-0.5, 2.5)
    a_range: tuple[float, float] = (-1.5, 1.5)
    grid: int = 24
    """the discriminator's field is sent on a grid × grid lattice"""
    max_rounds: int = 40
    """a live run stops after this many rounds"""


def rollout(act, n: int, rng: np.random.Generator, cfg: GailConfig) -> tuple[np.ndarray, np.ndarray]:
    """n fixed-length episodes of ``act(s (n,), rng) → a (n,)`` → states, actions (n, horizon)."""
    s = cfg.start[0] + cfg.start[1] * rng.standard_normal(n)
    states, actions = [], []
    for _ in range(cfg.horizon):
        a = act(s, rng)
        states.append(s)
        actions.append(a)
        s = s + cfg.dt * a
    return np.column_stack(states), np.column_stack(actions)


def policy_rollout(policy: GaussianPolicy, n: int, rng: np.random.Generator,
                   cfg: GailConfig) -> tuple[np.ndarray, np.ndarray]:
    """``rollout(policy.sample, n, rng, cfg)``, the same numbers at a third of the cost: the
    normals that the start and then each step draw, n at a time, come from one draw (the same
    stream in the same order), and each step's arithmetic is ``sample``'s."""
    T = cfg.horizon
    noise = rng.standard_normal((T + 1, n))
    theta0, theta1, log_sigma = policy.params.tolist()
    spread = noise[1:]
    spread *= math.exp(log_sigma)        # σ·ε of every step
    states, actions = np.empty((T, n)), np.empty((T, n))
    s = cfg.start[0] + cfg.start[1] * noise[0]
    for t in range(T):
        states[t] = s
        a = np.add(theta0 + theta1 * s, spread[t], out=actions[t])
        s = s + cfg.dt * a
    return states.T.copy(), actions.T.copy()


def expert(cfg: GailConfig):
    return lambda s, rng: -cfg.expert_gain * s + cfg.expert_noise * rng.standard_normal(len(s))


def pairs(S: np.ndarray, A: np.ndarray) -> np.ndarray:
    """(E, T) states and actions → z (E·T, 2)."""
    return np.column_stack([S.ravel(), A.ravel()])


def r4(v: float) -> float:
    return round(float(v), 4)


class GailState(StateModel):
    """One round of the adversarial loop (states s and actions a are dimensionless)."""
    round: int
    """policy steps taken"""
    policy: list[list[float]]
    """(pairs, 2): the current policy's (s, a) pairs, the warm dots"""
    field: list[int]
    """(grid·grid,): D(s, a) in percent, row-major, rows = actions from low to high"""
    d_trained: bool
    accuracy: float | None
    """D's accuracy on fresh policy and held-out expert pairs (0–1), None before Train D"""
    distance: float | None
    """energy distance between the two clouds, None before Train D"""
    accuracy_history: list[float]
    distance_history: list[float]
    theta: dict[str, float]
    """the policy's θ₀, θ₁ and σ: a ~ N(θ₀ + θ₁·s, σ²)"""


class GailScene(StateModel):
    s_range: list[float]
    """[low, high] of the state axis"""
    a_range: list[float]
    """[low, high] of the action axis"""
    grid: int
    """D's field is sampled on grid × grid points"""
    expert: list[list[float]]
    """(pairs, 2): the expert's demonstrated (s, a) pairs, the teal dots"""
    max_rounds: int


class TrainDArgs(BaseModel):
    model_config = ConfigDict(extra="forbid")
    steps: int = Field(GailConfig().d_steps, ge=1, le=500, strict=True,
                       description="Adam steps of the discriminator")


class GailSim(Sim):
    id = "gail"
    title = "GAIL: the discriminator and the adversarial loop"
    chapter = 5
    params: ClassVar[dict[str, Param]] = {}
    commands = {
        "train_d": Command("Train D", help="fit the discriminator to expert vs policy pairs",
                           args=TrainDArgs, returns_state=True),
        "policy_step": Command("Policy step", help="one PPO step on the reward −log(1 − D)",
                               returns_state=True),
    }
    evaluation = Evaluate({"rounds": Param("int", 30, min=1, max=200, label="rounds")},
                          what="{rounds} rounds")
    labels = {"gail": "GAIL"}
    State, Scene = GailState, GailScene
    threaded_step = True   # a round trains D and takes a PPO step: milliseconds

    @classmethod
    def config(cls) -> GailConfig:
        return GailConfig()

    def __init__(self, models: Any):
        super().__init__(models)
        self.cfg = cfg = self.config()
        rng = np.random.default_rng(cfg.expert_seed)
        self.z_expert = pairs(*rollout(expert(cfg), cfg.expert_episodes, rng, cfg))
        self.z_heldout = pairs(*rollout(expert(cfg), cfg.heldout_episodes, rng, cfg))
        self.heldout_spread = mean_distance(self.z_heldout, self.z_heldout, same=True)
        S, A = np.meshgrid(np.linspace(*cfg.s_range, cfg.grid), np.linspace(*cfg.a_range, cfg.grid))
        self.grid_pairs = np.column_stack([S.ravel(), A.ravel()])
        """where D's field is sampled: rows = actions (bottom to top), columns = states"""
        # D sees the pairs centred on the plot and scaled to ±1 on it
        self.d_shift = (sum(cfg.s_range) / 2, sum(cfg.a_range) / 2)
        self.d_scale = ((cfg.s_range[1] - cfg.s_range[0]) / 2, (cfg.a_range[1] - cfg.a_range[0]) / 2)

    def scene(self) -> dict:
        cfg = self.cfg
        show = self.z_expert[::2]  # 200 of the 400 demonstrated pairs
        return {"s_range": list(cfg.s_range), "a_range": list(cfg.a_range), "grid": cfg.grid,
                "expert": [[round(float(s), 3), round(float(a), 3)] for s, a in show],
                "max_rounds": cfg.max_rounds}

    # ---- the adversarial loop, one piece at a time ----
    def start(self, seed: int) -> None:
        cfg = self.cfg
        self.rng = np.random.default_rng(seed)
        self.D = Discriminator(cfg.d_hidden, cfg.d_lr, seed=seed % (2**31), scale=self.d_scale,
                               shift=self.d_shift)
        self.policy = GaussianPolicy(*cfg.policy_init, lr=cfg.policy_lr)
        self.round = 0
        self.d_trained = False
        self.accuracy_history: list[float] = []
        self.distance_history: list[float] = []
        self._sample()

    def _sample(self) -> None:
        """Roll out the current policy: the batch the dots show and the next steps use."""
        S, A = policy_rollout(self.policy, self.cfg.episodes_per_round, self.rng, self.cfg)
        self.S, self.A = S, A

    def train_d(self, steps: int | None = None) -> dict:
        """Fit D to the expert pairs vs the current policy pairs; measure on fresh pairs."""
        cfg = self.cfg
        pick = self.rng.permutation(len(self.z_expert))
        z_policy = pairs(self.S, self.A)
        # D trains on as many expert pairs as there are policy pairs: the first of ``pick``
        self.D.train(self.z_expert[pick[:len(z_policy)]], z_policy, steps or cfg.d_steps)
        self.d_trained = True
        fresh = pairs(*policy_rollout(self.policy, cfg.heldout_episodes, self.rng, cfg))
        acc = self.D.accuracy(self.z_heldout, fresh)
        dist = energy_distance(fresh, self.z_heldout, self.heldout_spread)
        self.accuracy_history.append(r4(acc))
        self.distance_history.append(r4(dist))
        return {"accuracy": r4(acc), "distance": r4(dist)}

    def policy_step(self) -> dict:
        """One PPO step on the reward −log(1 − D) of the current pairs, then re-sample."""
        z = pairs(self.S, self.A)
        r = reward(self.D.logits(z)).reshape(self.S.shape)
        policy_gradient_step(self.policy, self.S, self.A, r, self.cfg.ppo)
        self.round += 1
        self._sample()
        return {"mean_reward": r4(r.mean()), **{k: r4(v) for k, v in self.policy.describe().items()}}

    def step(self) -> dict:
        """Run / Auto: one full round — train D, then one policy step."""
        if not self.done:
            self.train_d()
            self.policy_step()
        return self.state()

    def state(self) -> dict:
        cfg = self.cfg
        field_ = self.D.prob(self.grid_pairs)
        z = pairs(self.S, self.A)
        return {
            "round": self.round,
            "policy": np.round(z, 2).tolist(),
            "field": np.rint(100 * field_).astype(int).tolist(),   # D(s, a) in percent, row-major
            "d_trained": self.d_trained,
            "accuracy": self.accuracy_history[-1] if self.accuracy_history else None,
            "distance": self.distance_history[-1] if self.distance_history else None,
            "accuracy_history": self.accuracy_history[-cfg.max_rounds:],
            "distance_history": self.distance_history[-cfg.max_rounds:],
            "theta": {k: round(v, 3) for k, v in self.policy.describe().items()},
        }

    @property
    def done(self) -> bool:
        return self.round >= self.cfg.max_rounds

    def summary(self) -> dict:
        return {"rounds": self.round, "accuracy_history": self.accuracy_history,
                "distance_history": self.distance_history}

    def cmd_train_d(self, args: dict, progress: ProgressFn = no_progress) -> dict:
        return self.train_d(args["steps"])

    def cmd_policy_step(self, args: dict, progress: ProgressFn = no_progress) -> dict:
        return self.policy_step()

    # ---- evaluate: a fresh run of ``rounds`` rounds, nothing streamed ----
    def evaluate(self, *, progress: ProgressFn = no_progress, rounds: int = 30, seed: int = 0,
                 **_: Any) -> dict:
        run = type(self)(self.models)
        run.reset(dict(self.p), seed)
        for i in range(rounds):
            run.train_d()
            run.policy_step()
            progress("evaluate", i + 1, rounds)
        acc, dist = run.accuracy_history, run.distance_history
        tail = max(1, min(10, rounds))
        final_distance = float(np.mean(dist[-tail:]))
        return {
            "accuracy_history": acc,
            "initial_accuracy": acc[0],
            "final_accuracy": r4(float(np.mean(acc[-tail:]))),
            "distance_history": dist,
            "initial_distance": dist[0],
            "final_distance": r4(final_distance),
            # the unbiased estimate can dip just below 0 once the clouds match: count that as 0
            "distance_reduction": r4(1 - max(final_distance, 0.0) / dist[0]) if dist[0] > 0 else 0.0,
            "policy": {k: r4(v) for k, v in run.policy.describe().items()},
            "expert": {"theta0": 0.0, "theta1": -self.cfg.expert_gain,
                       "sigma": self.cfg.expert_noise},
            "rounds": rounds,
        }
