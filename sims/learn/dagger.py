"""DAgger (Ross, Gordon & Bagnell 2011): roll out the learner, let the expert label the states
it visits, aggregate, retrain.

Everything here is environment-agnostic. A sim supplies three callables:

* ``rollout_fn(act, rng) → states (M, ...)``: run some episodes in which ``act(states (N, ...))
  → actions (N, ...)`` chooses what to execute (the env may still perturb it); return every
  state at which ``act`` was queried.
* ``expert_fn(states (N, ...)) → actions (N, ...)``: the queryable expert.
* ``fit_fn(states, labels, warm_start_policy | None) → policy``: supervised learning
  (see ``bc.py``); a policy is again ``states → actions``.

``dagger_loop`` is the loop itself, shared by every DAgger here (this module's ``dagger``, the
teacher–student distillation in ``distill.py`` and the bench's chunk policies): each caller
brings its own collection and its own fit.

Conventions follow the ``imitation`` library: round 0 (β = 1) is behaviour cloning on the
expert's own states; in later rounds the collector executes the learner with probability
1 − β per step, but always stores the expert's action as the label.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from .bc import FitFn, bc

Policy = Callable[[np.ndarray], np.ndarray]
RolloutFn = Callable[[Policy, np.random.Generator], np.ndarray]


def beta(round_: int, rampdown_rounds: int = 15) -> float:
    """Linear schedule β_i = max(0, 1 − i / rampdown): β_0 = 1 (pure expert, i.e. BC)."""
    return min(1.0, max(0.0, (rampdown_rounds - round_) / rampdown_rounds))


def beta_exponential(round_: int, p: float = 0.5) -> float:
    """Exponential schedule β_i = pⁱ."""
    return p ** round_


def mixture(learner: Policy, expert_fn: Policy, beta_i: float, rng: np.random.Generator) -> Policy:
    """π_i = β_i π* + (1 − β_i) π̂_i, mixed independently at every step of every episode."""

    def act(states: np.ndarray) -> np.ndarray:
        a_learner = np.asarray(learner(states))
        if beta_i <= 0.0:
            return a_learner
        a_expert = np.asarray(expert_fn(states))
        use_expert = rng.random(len(a_learner)) < beta_i                 # (N,)
        use_expert = use_expert.reshape((-1,) + (1,) * (a_learner.ndim - 1))
        return np.where(use_expert, a_expert, a_learner)

    return act


def collect(rollout_fn: RolloutFn, act: Policy, expert_fn: Policy,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Drive with ``act``; label every visited state with the expert's action (never ``act``'s)."""
    states = rollout_fn(act, rng)   # (M, ...) the states the executing policy visited
    labels = expert_fn(states)      # (M, ...) a* = π*(s)
    return states, labels


def aggregate(dataset: tuple[np.ndarray, np.ndarray] | None,
              new: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """D ← D ∪ D_i (D only grows)."""
    if dataset is None:
        return new
    return (np.concatenate([dataset[0], new[0]]), np.concatenate([dataset[1], new[1]]))


@dataclass
class DaggerRound:
    """What one round did: its β, how many pairs it added, and the dataset size after it."""
    round: int
    beta: float
    new_pairs: int
    dataset_size: int
    extra: dict = field(default_factory=dict)


def dagger_loop(collect_round: Callable[[Any, float, int], Any],
                refit: Callable[[Any, Any, int], Any], rounds: int,
                beta_fn: Callable[[int], float],
                on_round: Callable[[int, Any, float, Any], None] | None = None):
    """The DAgger loop: round 0 collects with the expert alone (β = 1, no learner yet), round
    i ≥ 1 with β_i and the current learner; after each collection ``refit(new, learner, i)``
    aggregates the new data and refits. ``collect_round(learner | None, β, i) → new data``;
    ``on_round(i, learner, β, new)`` after every fit. Returns the final learner."""
    learner = None
    for i in range(rounds + 1):
        b = 1.0 if i == 0 else beta_fn(i)
        new = collect_round(learner, b, i)
        learner = refit(new, learner, i)
        if on_round:
            on_round(i, learner, b, new)
    return learner


def dagger(rollout_fn: RolloutFn, expert_fn: Policy, fit_fn: FitFn, rounds: int, *,
           demos: tuple[np.ndarray, np.ndarray] | None = None,
           beta_fn: Callable[[int], float] = beta,
           rng: np.random.Generator | None = None,
           on_round: Callable[[int, Any, DaggerRound], None] | None = None):
    """Run DAgger for ``rounds`` rounds after round 0; return (final policy, [DaggerRound]).

    Round 0 fits BC on ``demos`` (the expert's clean demonstrations) or, if none are given,
    on a rollout of the expert itself (β_0 = 1). Round i ≥ 1 collects with the mixture
    β_i π* + (1 − β_i) π̂, aggregates, and retrains warm-started from π̂.
    ``on_round(i, policy, info)`` is called after every fit (round 0 included), so a caller
    can keep the BC policy or record learning curves.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    data: tuple[np.ndarray, np.ndarray] | None = None
    history: list[DaggerRound] = []

    def collect_round(policy, b: float, i: int):
        if i == 0:
            return demos if demos is not None else collect(rollout_fn, expert_fn, expert_fn, rng)
        return collect(rollout_fn, mixture(policy, expert_fn, b, rng), expert_fn, rng)

    def refit(new, policy, i: int):
        nonlocal data
        data = aggregate(data, new)
        return bc(*data, fit_fn) if policy is None else fit_fn(*data, policy)

    def record(i: int, policy, b: float, new) -> None:
        assert data is not None  # refit aggregated this round's data first
        history.append(DaggerRound(i, b, len(new[0]), len(data[0])))
        if on_round:
            on_round(i, policy, history[-1])

    policy = dagger_loop(collect_round, refit, rounds, beta_fn, record)
    return policy, history
