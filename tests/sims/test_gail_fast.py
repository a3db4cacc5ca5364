"""The live round's fast paths give exactly the numbers of the plain definitions they stand
for (same seed, same frames): each is held to a plain reference kept here, and whole seeded
episodes, frame for frame, to a round built from those references."""
import numpy as np
import pytest

from sims import gail
from sims.learn.gail import (ClippedObjective, GaussianPolicy, PPOConfig, mean_distance,
                             policy_gradient_step, returns_to_go, reward)


def ref_mean_distance(p: np.ndarray, q: np.ndarray, same: bool = False) -> float:
    """The definition: float32 distances row by row, from strided views of the coordinates."""
    p32, q32 = np.asarray(p, np.float32).T, np.asarray(q, np.float32).T
    sq = np.subtract(p32[0][:, None], q32[0])
    sq *= sq
    d = np.empty_like(sq)
    for k in range(1, len(p32)):
        np.subtract(p32[k][:, None], q32[k], out=d)
        d *= d
        sq += d
    total = float(np.sqrt(sq, out=sq).sum(axis=1).sum(dtype=np.float64))
    return total / (len(p) * (len(p) - 1) if same else len(p) * len(q))


def ref_policy_gradient_step(policy: GaussianPolicy, s, a, r, cfg: PPOConfig) -> float:
    G = returns_to_go(r, cfg.gamma)
    adv = G - G.mean(axis=0, keepdims=True)
    if adv.std() <= 1e-9 * (1.0 + np.abs(G).mean()):
        return 0.0
    adv = (adv / adv.std()).ravel()
    s, a = s.ravel(), a.ravel()
    surrogate = ClippedObjective(s, a, adv, policy.log_prob_grad(s, a)[0], cfg.clip_coef)
    objective = 0.0
    for _ in range(cfg.epochs):
        objective, grad = surrogate(policy)
        grad *= -1.0
        policy.opt.step(grad)
    return objective


class ReferenceGail(gail.GailSim):
    """The round as defined: rollouts one ``policy.sample`` call a step, D trained on every
    permuted expert pair (``train`` takes the first as many as the policy has), the
    references above."""

    def __init__(self, models):
        super().__init__(models)
        self.heldout_spread = ref_mean_distance(self.z_heldout, self.z_heldout, same=True)

    def _sample(self) -> None:
        self.S, self.A = gail.rollout(self.policy.sample, self.cfg.episodes_per_round,
                                      self.rng, self.cfg)

    def train_d(self, steps=None) -> dict:
        cfg = self.cfg
        pick = self.rng.permutation(len(self.z_expert))
        self.D.train(self.z_expert[pick], gail.pairs(self.S, self.A), steps or cfg.d_steps)
        self.d_trained = True
        fresh = gail.pairs(*gail.rollout(self.policy.sample, cfg.heldout_episodes, self.rng, cfg))
        acc = self.D.accuracy(self.z_heldout, fresh)
        dist = float(2 * ref_mean_distance(fresh, self.z_heldout)
                     - ref_mean_distance(fresh, fresh, same=True) - self.heldout_spread)
        self.accuracy_history.append(gail.r4(acc))
        self.distance_history.append(gail.r4(dist))
        return {"accuracy": gail.r4(acc), "distance": gail.r4(dist)}

    def policy_step(self) -> dict:
        z = gail.pairs(self.S, self.A)
        r = reward(self.D.logits(z)).reshape(self.S.shape)
        ref_policy_gradient_step(self.policy, self.S, self.A, r, self.cfg.ppo)
        self.round += 1
        self._sample()
        return {"mean_reward": gail.r4(r.mean()),
                **{k: gail.r4(v) for k, v in self.policy.describe().items()}}


def episode(sim: gail.GailSim, seed: int) -> list:
    """A live episode's frames, then the commands' answers on a second seed."""
    sim.reset({}, seed)
    frames = [sim.state()]
    while not sim.done:
        frames.append(sim.step())
    sim.reset({}, seed + 1)
    for steps in (1, 7, 20, 33):
        frames += [sim.cmd_train_d({"steps": steps}), sim.cmd_policy_step({}), sim.state()]
    return frames + [sim.D.theta.tobytes(), sim.policy.params.tobytes()]


@pytest.mark.parametrize("seeds", [range(0, 6), range(6, 12), [2**31 - 1, 2**32 - 1, 12345]])
def test_episodes_equal_the_reference_frame_for_frame(seeds):
    fast, ref = gail.GailSim(None), ReferenceGail(None)
    assert fast.heldout_spread == ref.heldout_spread
    for seed in seeds:
        want = episode(ref, seed)
        got = episode(fast, seed)
        assert len(got) == len(want) > 50
        for i, (g, w) in enumerate(zip(got, want)):
            assert g == w, (seed, i)


def test_evaluate_equals_the_reference():
    fast, ref = gail.GailSim(None), ReferenceGail(None)
    for sim in (fast, ref):
        sim.reset({}, 0)
    assert fast.evaluate(rounds=12, seed=5) == ref.evaluate(rounds=12, seed=5)


@pytest.mark.parametrize("seed", range(40))
def test_policy_rollout_is_rollout_of_sample(seed):
    """The same states and actions, and the generator left where the plain rollout leaves it."""
    rng = np.random.default_rng(seed)
    cfg = gail.GailConfig(horizon=int(rng.integers(1, 12)), dt=float(rng.uniform(0.05, 0.5)),
                          start=(float(rng.normal()), float(rng.uniform(0.01, 1))))
    policy = GaussianPolicy(*rng.normal(0, 1, 2), float(rng.uniform(0.01, 2)), lr=0.03)
    n = int(rng.integers(1, 40))
    r1, r2 = np.random.default_rng(seed + 100), np.random.default_rng(seed + 100)
    S, A = gail.rollout(policy.sample, n, r1, cfg)
    S2, A2 = gail.policy_rollout(policy, n, r2, cfg)
    assert S2.shape == A2.shape == (n, cfg.horizon)
    np.testing.assert_array_equal(S2, S)
    np.testing.assert_array_equal(A2, A)
    assert r1.standard_normal() == r2.standard_normal()


@pytest.mark.parametrize("seed", range(20))
def test_log_prob_is_log_prob_grads_value(seed):
    rng = np.random.default_rng(seed)
    policy = GaussianPolicy(*rng.normal(0, 1, 2), float(rng.uniform(0.01, 2)), lr=0.03)
    s, a = rng.normal(1, 1, 200), rng.normal(-1, 1, 200)
    np.testing.assert_array_equal(policy.log_prob(s, a), policy.log_prob_grad(s, a)[0])


@pytest.mark.parametrize("seed", range(30))
def test_mean_distance_is_the_definition(seed):
    rng = np.random.default_rng(seed)
    d = int(rng.integers(1, 4))
    p = rng.normal(1, rng.uniform(0.05, 2), (int(rng.integers(2, 300)), d))
    q = rng.normal(0, rng.uniform(0.05, 2), (int(rng.integers(1, 300)), d))
    assert mean_distance(p, q) == ref_mean_distance(p, q)
    assert mean_distance(p, p, same=True) == ref_mean_distance(p, p, same=True)


def test_policy_step_equals_the_reference_for_flat_and_varied_rewards():
    rng = np.random.default_rng(3)
    s, a = rng.normal(1, 0.3, (25, 8)), rng.normal(-1, 0.3, (25, 8))
    for r in (rng.gamma(1.0, 1.0, (25, 8)), np.full((25, 8), 0.7)):
        p1, p2 = GaussianPolicy(0.6, 0.0, 0.3, 0.03), GaussianPolicy(0.6, 0.0, 0.3, 0.03)
        for _ in range(5):
            assert policy_gradient_step(p1, s, a, r) == ref_policy_gradient_step(p2, s, a, r,
                                                                                 PPOConfig())
            np.testing.assert_array_equal(p1.params, p2.params)
