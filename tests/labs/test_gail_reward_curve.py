"""The GAIL lab's result panel draws the student's reward over all of D ∈ [0, 1] beside
GAIL's clipped −log(1 − D), so a reward that is right almost everywhere but infinite at D = 1
(no clipping) looks different from the reference even though its adversarial rounds go the
same way (an honest discriminator never scores a policy sample exactly 1)."""
from __future__ import annotations

import math

import pytest

from server.labs import driver
from tests.labs.conftest import source

CORRECT_D = ("import numpy as np\n"
             "def discriminator(z, w, b):\n"
             "    return 1 / (1 + np.exp(-np.clip(np.asarray(z) @ w + b, -500, 500)))\n")
REWARDS = {
    "unclipped": "def reward(D):\n    return -np.log(1 - D)\n",
    "log D": "def reward(D):\n    return np.log(D)\n",
    "D itself": "def reward(D):\n    return D\n",
    "broken": "def reward(D):\n    return D[:3]\n",
}


def curve(labs, fake, code):
    return driver.grade(labs.get("gail-reward"), code, fake, seed=3).outcome["curve"]


def test_the_reference_curve_is_finite_everywhere_and_is_its_own_reference(labs, fake):
    c = curve(labs, fake, source("gail-reward", "reference.py"))
    assert c["D"][0] == 0.0 and c["D"][-1] == 1.0 and len(c["D"]) >= 40
    assert c["marks"] == [] and c["yours"] == c["reference"]
    assert c["reference"][0] == 0.0 and 10 < c["reference"][-1] < math.inf
    assert all(b > a for a, b in zip(c["reference"], c["reference"][1:]))


def test_an_unclipped_reward_is_marked_infinite_at_d_1_and_matches_elsewhere(labs, fake):
    c = curve(labs, fake, CORRECT_D + REWARDS["unclipped"])
    assert c["marks"] == [{"D": 1.0, "value": "+∞"}]
    assert c["yours"][-1] is None
    assert c["yours"][:-2] == pytest.approx(c["reference"][:-2], abs=1e-3)


def test_log_d_is_marked_minus_infinity_at_d_0_and_negative_elsewhere(labs, fake):
    c = curve(labs, fake, CORRECT_D + REWARDS["log D"])
    assert c["marks"] == [{"D": 0.0, "value": "−∞"}]
    assert all(v <= 0 for v in c["yours"][1:])


def test_the_raw_score_as_reward_is_drawn_as_the_straight_line_it_is(labs, fake):
    c = curve(labs, fake, CORRECT_D + REWARDS["D itself"])
    assert c["marks"] == [] and c["yours"] == pytest.approx(c["D"])


def test_a_reward_of_the_wrong_shape_draws_no_curve(labs, fake):
    result = driver.grade(labs.get("gail-reward"), CORRECT_D + REWARDS["broken"], fake, seed=3)
    assert result.outcome is None or result.outcome.get("curve") is None
