"""Specifications of the chapter-0 road: BC is right on the expert's states yet crashes after
its first slip; DAgger, trained on its own slipped states, stays on the road."""
import json

import numpy as np
import pytest

from sims import road

SEEDS = (0, 1)


@pytest.fixture(scope="module")
def sim(make_sim):
    return make_sim("road")


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_bc_crashes_where_dagger_recovers(sim, seed):
    data = sim.evaluate(epsilon=0.06, episodes=200, seed=seed)
    bc, dagger = data["methods"]["bc"], data["methods"]["dagger"]
    assert bc["crash_rate"] >= 0.7            # spec: ≥ 0.5
    assert bc["expert_state_error"] <= 0.03   # spec: ≤ 0.05
    assert dagger["crash_rate"] <= 0.05       # spec: ≤ 0.10
    assert dagger["mean_off_road_steps"] < bc["mean_off_road_steps"]


def test_evaluate_compares_both_methods_and_is_reproducible(sim):
    a = sim.command("evaluate", {"episodes": 50, "seed": 3})
    b = sim.command("evaluate", {"episodes": 50, "seed": 3})
    assert a == b
    assert set(a["methods"]) == {"bc", "dagger"}
    for m in a["methods"].values():
        assert {"crash_rate", "mean_off_road_steps", "expert_state_error"} <= set(m)
    json.dumps(a)


def test_clean_demonstrations_never_leave_the_centre_line():
    states = road.rollout(road.expert, 0.0, 1, 500, np.random.default_rng(0),
                          keep_states=True)["states"]
    assert (states[:, 0] == 0).all() and (states[:, 1] == 0).all()


def test_expert_recovers_from_any_offset_and_heading_error():
    E, Psi = np.meshgrid(np.arange(-60, 61), np.arange(-8, 9), indexing="ij")
    E, Psi = E.ravel(), Psi.ravel()
    s = np.zeros_like(E)
    for _ in range(80):
        a = road.expert(np.stack([E, Psi, s], axis=1))
        E, Psi, s = road.advance(E, Psi, s, a)
    assert (E == 0).all() and (Psi == 0).all()


def test_tabulated_policies_match_their_nets(sim):
    rng = np.random.default_rng(0)
    states = np.stack([rng.integers(-80, 81, 5000), rng.integers(-12, 13, 5000),
                       rng.integers(0, 3000, 5000)], axis=1)
    for policy in sim.policies.values():
        net = np.argmax(policy.net(road.features(states)), axis=-1)
        assert (policy(states) == net).all()
    assert (road.EXPERT_TABLE_ARRAY[road.observation_index(states)] == road.expert(states)).all()
    for E, Psi, s in states[:200].tolist():
        assert road.observation_index1(E, Psi, s) == road.observation_index(
            np.array([[E, Psi, s]]))[0]


def test_episode_ends_on_crash_or_at_the_horizon(sim):
    sim.reset({"epsilon": 0.3, "method": "bc"}, 0)
    while not sim.done:
        sim.step()
    summary = sim.summary()
    assert summary["crashed"] and summary["steps"] < sim.cfg.horizon
    sim.reset({"epsilon": 0.0, "method": "bc"}, 0)
    while not sim.done:
        sim.step()
    assert sim.summary() == {"crashed": False, "steps": sim.cfg.horizon, "off_road_steps": 0,
                             "slips": 0, "mistakes": 0, "method": "bc"}

