"""Specifications of the GAIL sim (chapters 5–6): a discriminator that separates expert from
policy pairs at first, a policy that improves only through D's reward, and a game that ends
with D near a coin flip and the two clouds of (s, a) pairs on top of each other."""
import json

import numpy as np
import pytest

from sims import gail
from sims.base import CommandError
from sims.learn.gail import (Discriminator, GaussianPolicy, energy_distance, mean_distance,
                             policy_gradient_step, returns_to_go, reward)

SEEDS = (0, 1, 2, 3)


@pytest.fixture(scope="module")
def sim(make_sim):
    return make_sim("gail")


@pytest.fixture(scope="module")
def runs(sim):
    return {seed: sim.evaluate(rounds=30, seed=seed) for seed in SEEDS}


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_discriminator_first_tells_the_clouds_apart(runs, seed):
    assert runs[seed]["initial_accuracy"] >= 0.95                   # spec: ≥ 0.85


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_policy_fools_the_discriminator_after_thirty_rounds(runs, seed):
    r = runs[seed]
    assert 0.43 <= r["final_accuracy"] <= 0.62                       # spec: [0.40, 0.65]
    assert r["distance_reduction"] >= 0.95                           # spec: ≥ 0.80
    assert len(r["accuracy_history"]) == len(r["distance_history"]) == 30


@pytest.mark.slow
def test_policy_ends_close_to_the_expert(runs):
    """Not scripted, but the matched distribution is the expert's: a ≈ −s with small spread."""
    for r in runs.values():
        p = r["policy"]
        assert abs(p["theta1"] - r["expert"]["theta1"]) < 0.5
        assert abs(p["theta0"]) < 0.3
        assert p["sigma"] < 0.2   # started at 0.3


def test_evaluate_is_reproducible_and_json_ready(sim):
    a = sim.command("evaluate", {"rounds": 5, "seed": 7})
    b = sim.command("evaluate", {"rounds": 5, "seed": 7})
    assert a == b
    assert {"accuracy_history", "initial_accuracy", "final_accuracy", "distance_history",
            "distance_reduction"} <= set(a)
    json.dumps(a)
    with pytest.raises(CommandError):
        sim.command("evaluate", {"rounds": 0})
    with pytest.raises(CommandError):
        sim.command("evaluate", {"episodes": 10})


# ---- the policy learns only through the discriminator ------------------------------------------

def test_policy_step_never_reads_the_expert_data(sim, make_sim):
    """Poison every expert pair after D is trained: the policy step is unchanged, because its
    only signal is D's reward."""
    a, b = make_sim("gail"), make_sim("gail")
    for s in (a, b):
        s.reset({}, 5)
        s.train_d()
    b.z_expert = np.full_like(b.z_expert, np.nan)
    b.z_heldout = np.full_like(b.z_heldout, np.nan)
    a.policy_step()
    b.policy_step()
    assert a.policy.describe() == b.policy.describe()
    fresh = gail.GailSim(sim.models)
    fresh.reset({}, 5)
    assert a.policy.describe() != fresh.policy.describe()  # it did move


def test_constant_reward_gives_no_push():
    """With a discriminator that scores everything alike, the reward carries no information and
    the policy-gradient step leaves the policy where it was."""
    policy = GaussianPolicy(0.6, 0.0, 0.3, lr=0.05)
    before = policy.describe()
    rng = np.random.default_rng(0)
    S, A = gail.rollout(policy.sample, 25, rng, gail.GailConfig())
    policy_gradient_step(policy, S, A, np.full(S.shape, 0.7))
    after = policy.describe()
    assert all(abs(after[k] - before[k]) < 1e-9 for k in before)


def test_reward_is_minus_log_one_minus_d_and_finite():
    logits = np.array([-1e4, -30.0, -8.0, -2.0, 0.0, 2.0, 8.0, 30.0, 1e4])
    r = reward(logits)
    assert np.isfinite(r).all() and (r >= 0).all()
    D = 1 / (1 + np.exp(-logits[2:-2]))
    np.testing.assert_allclose(r[2:-2], -np.log1p(-D), rtol=1e-9)
    assert r[-2] == pytest.approx(30.0) and r[-1] == pytest.approx(1e4)  # no overflow
    assert (np.diff(r) > 0).all()  # fooling D more pays more


def test_discriminator_labels_expert_one_policy_zero():
    rng = np.random.default_rng(0)
    expert = rng.normal([0, 0], 0.1, (200, 2))
    policy = rng.normal([1, 1], 0.1, (200, 2))
    D = Discriminator(hidden=32, seed=0)
    D.train(expert, policy, 100)
    assert D.prob(expert).mean() > 0.9 and D.prob(policy).mean() < 0.1
    assert D.accuracy(expert, policy) > 0.97


def test_linear_discriminator_only_sees_the_means():
    """Same mean, different spread: a logistic D is left guessing, the MLP is not."""
    rng = np.random.default_rng(1)
    expert = rng.normal(0, 0.1, (400, 2))
    policy = rng.normal(0, 0.5, (400, 2))
    linear, net = Discriminator(hidden=0, seed=0), Discriminator(hidden=32, seed=0)
    for D in (linear, net):
        D.train(expert[:200], policy[:200], 300)
    assert linear.accuracy(expert[200:], policy[200:]) < 0.62
    assert net.accuracy(expert[200:], policy[200:]) > 0.8


def test_returns_to_go():
    r = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_allclose(returns_to_go(r, 1.0), [[6.0, 5.0, 3.0]])
    np.testing.assert_allclose(returns_to_go(r, 0.5), [[1 + 1 + 0.75, 2 + 1.5, 3.0]])


def test_energy_distance_is_zero_only_for_matching_clouds():
    rng = np.random.default_rng(2)
    x = rng.normal(0, 1, (300, 2))
    same = rng.normal(0, 1, (300, 2))
    wider = rng.normal(0, 2, (300, 2))
    shifted = rng.normal([1, 0], 1, (300, 2))
    assert abs(energy_distance(x, same)) < 0.05
    assert energy_distance(x, wider) > 0.3 and energy_distance(x, shifted) > 0.3
    # against the definition, computed directly
    y = shifted[:50]
    xs = x[:40]
    d = lambda p, q: np.linalg.norm(p[:, None] - q[None], axis=-1)
    ref = (2 * d(xs, y).mean() - d(xs, xs).sum() / (40 * 39) - d(y, y).sum() / (50 * 49))
    assert energy_distance(xs, y) == pytest.approx(ref)
    # a fixed reference sample's own spread can be computed once and passed in
    assert energy_distance(xs, y, mean_distance(y, y, same=True)) == pytest.approx(ref)


# ---- live session -----------------------------------------------------------------------------

def test_buttons_train_d_and_step_the_policy(sim):
    state = sim.reset({}, 3)
    assert state["round"] == 0 and state["accuracy"] is None and not state["d_trained"]
    assert len(state["policy"]) <= 200 and len(state["field"]) == 24 * 24
    out = sim.command("train_d", {})
    assert out["accuracy"] >= 0.9
    state = sim.state()
    assert state["d_trained"] and state["accuracy_history"] == [out["accuracy"]]
    # the field is high on the expert's side: at (1, −1) it says expert, at (1.5, 0.6) policy
    field = np.array(state["field"]).reshape(24, 24)
    s, a = np.linspace(-0.5, 2.5, 24), np.linspace(-1.5, 1.5, 24)
    at = lambda si, ai: field[np.abs(a - ai).argmin(), np.abs(s - si).argmin()]
    assert at(1.0, -1.0) > 65 and at(1.5, 0.6) < 35
    sim.command("policy_step", {})
    assert sim.state()["round"] == 1
    for bad in ({"steps": 0}, {"steps": 1.5}, {"steps": True}):
        with pytest.raises(CommandError):
            sim.command("train_d", bad)
    with pytest.raises(CommandError):
        sim.command("policy_step", {"x": 1})
    assert {n for n, c in sim.commands.items() if c.returns_state} == {"train_d", "policy_step"}


@pytest.mark.slow
def test_run_streams_rounds_until_done_with_json_frames(sim):
    sim.reset({}, 4)
    n = 0
    while not sim.done:
        state = sim.step()
        n += 1
    assert n == sim.cfg.max_rounds
    text = json.dumps(state)
    assert len(text) < 8000
    assert len(state["accuracy_history"]) == n
    assert state["accuracy_history"][0] > 0.9 and state["accuracy_history"][-1] < 0.7
    json.dumps(sim.summary())
    json.dumps(sim.scene())
    assert len(sim.scene()["expert"]) <= 200


def test_no_params_and_trains_nothing_ahead():
    assert gail.GailSim.params == {}
    assert gail.GailSim.train() == {}
