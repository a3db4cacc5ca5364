"""Specifications of the chapter-2 bounds: measured on the road, BC's imitation cost grows
like ε·H² and DAgger's like ε·H, while εH ≪ 1."""
import json

import numpy as np
import pytest

from sims import bounds, road
from sims.base import CommandError


@pytest.fixture(scope="module")
def sim(make_sim):
    return make_sim("bounds")


@pytest.mark.slow
@pytest.mark.parametrize("seed", (0, 1))
def test_bc_cost_grows_quadratically_and_daggers_linearly(sim, seed):
    data = sim.evaluate(epsilon=0.005, max_horizon=80, episodes=1000, seed=seed)
    assert data["horizons"][0] == 10 and data["horizons"][-1] == 80 and len(data["horizons"]) >= 5
    assert 1.65 <= data["bc_slope"] <= 2.15       # spec: [1.6, 2.2]
    assert 0.8 <= data["dagger_slope"] <= 1.25    # spec: [0.75, 1.3]
    assert all(b > d for b, d in zip(data["bc_cost"], data["dagger_cost"]))


@pytest.mark.slow
@pytest.mark.parametrize("seed", (0, 1))
def test_the_lesson_shows_at_the_widgets_defaults(sim, seed):
    """What a student sees pressing Measure without touching a slider: ε·H ≪ 1 over the whole
    chart, so BC's slope is near 2 and DAgger's near 1 (1000 episodes per horizon)."""
    defaults = {name: p.default for name, p in sim.params.items()}
    assert defaults["epsilon"] * defaults["max_horizon"] <= 0.5
    sim.reset({}, 0)
    data = sim.command("measure", {"seed": seed})
    assert data["epsilon"] == defaults["epsilon"] and data["max_horizon"] == defaults["max_horizon"]
    assert data["episodes"] >= 200
    assert 1.65 <= data["bc_slope"] <= 2.15       # spec: [1.6, 2.2]
    assert 0.8 <= data["dagger_slope"] <= 1.25    # spec: [0.75, 1.3]


@pytest.mark.slow
def test_the_lesson_holds_at_the_defaults_over_200_episodes(sim):
    sim.reset({}, 0)
    data = sim.command("measure", {"episodes": 200, "seed": 0})
    assert 1.6 <= data["bc_slope"] <= 2.2
    assert 0.75 <= data["dagger_slope"] <= 1.3


def test_cost_counts_mistakes_against_the_expert_and_slips():
    """The expert itself only ever errs by slipping; at ε = 0 nobody errs on the clean road."""
    r = road.rollout(road.expert, 0.05, 500, 60, np.random.default_rng(0), stop_on_crash=False)
    assert (r["cost"] == r["slips"]).all()
    assert bounds.imitation_cost(road.expert, 0.0, 60, 20, np.random.default_rng(0))[0] == 0.0


def test_uses_the_roads_trained_policies(sim, make_sim):
    roadsim = make_sim("road")
    for name in ("bc", "dagger"):
        assert (sim.policies[name].table == roadsim.policies[name].table).all()
    from sims.cache import source_modules
    assert "sims.road" in source_modules(bounds.BoundsSim)  # road's source keys the cache


def test_measure_streams_points_as_they_are_computed(sim):
    sim.reset({"epsilon": 0.02, "max_horizon": 60}, 0)
    seen = []
    result = sim.command("measure", {"episodes": 100},
                         progress=lambda task, done, total, data=None: seen.append((task, done, total, data)))
    assert [s[1] for s in seen] == list(range(1, len(result["horizons"]) + 1))
    assert all(task == "measure" for task, *_ in seen)
    assert [len(d["horizons"]) for *_, d in seen] == [s[1] for s in seen]
    assert seen[-1][3]["bc_cost"] == result["bc_cost"]
    assert result["epsilon"] == 0.02 and result["horizons"][-1] == 60   # the sliders' values
    assert result == sim.evaluate(epsilon=0.02, max_horizon=60, episodes=100, seed=0)
    json.dumps(result)


def test_live_run_sweeps_the_horizon(sim):
    frames = [sim.reset({"epsilon": 0.05, "max_horizon": 40}, 3)]
    while not sim.done:
        frames.append(sim.step())
    assert [f["h"] for f in frames] == list(range(41))
    last = frames[-1]
    assert last["bc_bound"] == pytest.approx(40)            # ε·H² = 80, capped at H
    assert frames[10]["bc_bound"] == pytest.approx(0.05 * 10 * 10)
    assert last["dagger_bound"] == pytest.approx(0.05 * 40)
    assert last["bc_cost"] > last["dagger_cost"]
    assert all(len(json.dumps(f)) < 2000 for f in frames)
    again = [sim.reset({"epsilon": 0.05, "max_horizon": 40}, 3)]
    while not sim.done:
        again.append(sim.step())
    assert again == frames


def test_horizons_are_geometric_and_whole():
    assert bounds.horizons(80) == [10, 15, 23, 35, 53, 80]
    assert bounds.horizons(20)[0] == 10 and bounds.horizons(20)[-1] == 20


def test_evaluate_accepts_up_to_2000_episodes(sim):
    with pytest.raises(CommandError):
        sim.command("evaluate", {"episodes": 2001})
    data = sim.command("evaluate", {"episodes": 2000, "max_horizon": 20, "epsilon": 0.01})
    assert data["episodes"] == 2000


@pytest.mark.parametrize("seed, epsilon, later", [(0, 0.002, 0.2), (1, 0.05, 0.001),
                                                  (2, 0.2, 0.2), (3, 0.001, 0.05)])
def test_the_live_step_is_the_vectorised_fleet_step(sim, seed, epsilon, later):
    """``BoundsSim.step`` looks the policies up by curvature: driving ``fleet_step`` (the
    vectorised road functions) with the same seed gives the same cars, costs and frames at
    every step, also after ε moves mid-run."""
    sim.reset({"epsilon": epsilon, "max_horizon": 400}, seed)
    rng = np.random.default_rng(seed)
    n2 = 2 * bounds.CFG.live_cars
    E, Psi, cost = np.zeros(n2, np.int64), np.zeros(n2, np.int64), np.zeros(n2, np.int64)
    eps = epsilon
    while not sim.done:
        if sim.h == 150:
            sim.set_params({"epsilon": later})
            eps = later
        h = sim.h
        frame = sim.step()
        E, Psi, paid = bounds.fleet_step(sim.policies, E, Psi, h, eps, rng)
        cost += paid
        assert np.array_equal(sim.E, E) and np.array_equal(sim.Psi, Psi), f"step {h + 1}"
        assert np.array_equal(sim.cost, cost)
        half = n2 // 2
        assert frame["bc_cost"] == round(float(cost[:half].mean()), 4)
        assert frame["dagger_cost"] == round(float(cost[half:].mean()), 4)
    assert sim.h == 400 and cost[: n2 // 2].sum() > 0
