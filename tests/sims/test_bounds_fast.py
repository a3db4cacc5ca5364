"""bounds' live step is table lookups tuned for 200 sessions at 30 fps: over many seeded runs
its frames must be, exactly, those of the vectorised reference step (``fleet_step``, the road's
own functions) with the frame computed as first defined."""
from __future__ import annotations

import numpy as np
import pytest

from sims import bounds


def reference_frames(policies, epsilon: float, max_horizon: int, seed: int,
                     changes: dict[int, float]):
    """(h, frame) after reset and after every step, ε changed to ``changes[h]`` before the
    step from h."""
    rng = np.random.default_rng(seed)
    n2 = 2 * bounds.CFG.live_cars
    E, Psi, cost = (np.zeros(n2, np.int64) for _ in range(3))

    def frame(h, eps):
        return {"h": h, "epsilon": eps, "max_horizon": max_horizon,
                "bc_bound": round(min(eps * h * h, h), 4), "dagger_bound": round(eps * h, 4),
                "bc_cost": round(float(cost[:n2 // 2].mean()), 4),
                "dagger_cost": round(float(cost[n2 // 2:].mean()), 4)}

    eps = epsilon
    yield frame(0, eps)
    for h in range(max_horizon):
        eps = changes.get(h, eps)
        E, Psi, paid = bounds.fleet_step(policies, E, Psi, h, eps, rng)
        cost = cost + paid
        yield frame(h + 1, eps)


@pytest.fixture(scope="module")
def sim(make_sim):
    return make_sim("bounds")


@pytest.mark.parametrize("epsilon", [0.001, 0.002, 0.01, 0.05, 0.2])
def test_the_live_frames_are_the_reference_frames(sim, epsilon):
    for seed in range(6):
        max_horizon = (40, 200, 400)[seed % 3]
        later = {} if seed % 2 == 0 else {max_horizon // 2: round(0.2 - epsilon + 0.001, 4)}
        frames = [sim.reset({"epsilon": epsilon, "max_horizon": max_horizon}, seed)]
        while not sim.done:
            if sim.h in later:
                sim.set_params({"epsilon": later[sim.h]})
            frames.append(sim.step())
        expected = list(reference_frames(sim.policies, epsilon, max_horizon, seed, later))
        assert frames == expected, f"seed {seed}"
        assert sim.step() == expected[-1]            # a step past the end changes nothing


def test_the_cars_are_the_reference_cars(sim):
    """Not just the frame: every car's offset, heading and cost, step by step."""
    sim.reset({"epsilon": 0.03, "max_horizon": 300}, 9)
    rng = np.random.default_rng(9)
    n2 = 2 * bounds.CFG.live_cars
    E, Psi, cost = (np.zeros(n2, np.int64) for _ in range(3))
    while not sim.done:
        E, Psi, paid = bounds.fleet_step(sim.policies, E, Psi, sim.h, 0.03, rng)
        cost += paid
        sim.step()
        assert np.array_equal(sim.E, E) and np.array_equal(sim.Psi, Psi)
        assert np.array_equal(sim.cost, cost)
    assert np.abs(sim.E).max() > 2 * 32     # some cars left the sensors' range (saturation)
