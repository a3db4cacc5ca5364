"""rock (SPEC §6): trained on the same two-way demos, the MSE policy averages into the rock
while the generative policy picks a side and goes around."""
from __future__ import annotations

import inspect
import json

import numpy as np
import pytest

import sims.rock as rock


@pytest.fixture
def sim(make_sim):
    return make_sim("rock")


@pytest.fixture(scope="module")
def results(make_sim):
    s = make_sim("rock")
    return {seed: s.evaluate(episodes=300, seed=seed) for seed in (0, 1)}


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_mean_regression_drives_into_the_rock(results, seed):
    m = results[seed]
    assert m["methods"]["mean"]["crash_rate"] >= 0.93                # SPEC: ≥ 0.90
    lo, hi = m["demo_modes"]
    swerve = (hi - lo) / 2
    assert abs(m["mean_action_at_rock"]) <= 0.15 * swerve            # SPEC: ≤ 25 %


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_multimodal_policy_picks_a_side_and_goes_around(results, seed):
    m = results[seed]["methods"]["multimodal"]
    assert m["crash_rate"] <= 0.03                                   # SPEC: ≤ 5 %
    assert 0.35 <= m["left_fraction"] <= 0.65                        # SPEC: 30–70 %
    assert 0.35 <= m["right_fraction"] <= 0.65


@pytest.mark.slow
def test_demo_modes_are_the_two_opposite_swerves(results):
    lo, hi = results[0]["demo_modes"]
    assert lo < -0.3 and hi > 0.3 and abs(lo + hi) < 0.1 * (hi - lo)
    json.dumps(results[0])


def test_demonstrators_never_crash_and_split_evenly():
    S, U, side = rock.demonstrations(rock.CFG, np.random.default_rng(3))
    y_at_rock = S[:, rock.CFG.rock_step, 1]
    assert np.all(np.abs(y_at_rock) > rock.CFG.rock_half_width + rock.CFG.car_half_width)
    assert np.all(np.sign(y_at_rock) == side)
    assert 0.4 < (side < 0).mean() < 0.6


def test_the_driver_never_branches_on_the_policy_name():
    src = inspect.getsource(rock.Drive) + inspect.getsource(rock.move) + \
        inspect.getsource(rock.hits_rock) + inspect.getsource(rock.observe)
    for name in rock.POLICIES:
        assert f'"{name}"' not in src and f"'{name}'" not in src


def test_a_run_sends_every_car_to_the_end(sim):
    s0 = sim.reset({"policy": "multimodal", "cars": 5}, seed=2)
    assert s0["step"] == 0 and len(s0["y"]) == 5
    frames = []
    while not sim.done:
        frames.append(sim.step())
    assert frames[-1]["step"] == rock.CFG.steps
    assert all(len(json.dumps(f)) < 2048 for f in frames)
    summary = sim.summary()
    assert summary["cars"] == 5 and summary["crashed"] + summary["left"] + summary["right"] == 5

