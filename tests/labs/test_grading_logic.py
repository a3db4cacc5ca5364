"""The labs' grading logic (in-process fake runner): the reference scores full marks, the
starter does not, and the classic wrong answers earn partial credit with feedback that names
the mistake."""
from __future__ import annotations

import json

import pytest

from server.labs import driver
from tests.labs.conftest import source

SEED = 7


def grade(lab, code, runner, **kw):
    """The driver's grade with a fixed hidden-input seed, so every test here is reproducible."""
    kw.setdefault("seed", SEED)
    return driver.grade(lab, code, runner, **kw)

LAB_IDS = ["dagger-aggregate", "mean-vs-mode", "gail-reward"]


def feedback(result) -> str:
    return " ".join(t.output for t in result.tests)


def failing(result) -> dict[str, str]:
    return {t.name: t.output for t in result.tests if t.score < t.max_score}


@pytest.mark.parametrize("lab_id", LAB_IDS)
def test_reference_scores_full_marks(labs, fake, lab_id):
    lab = labs.get(lab_id)
    result = grade(lab, source(lab_id, "reference.py"), fake)
    assert result.status == "graded"
    assert result.score == result.max_score == 10, failing(result)
    assert result.outcome is not None
    json.dumps(result.model_dump(mode="json"))     # storable as is


@pytest.mark.parametrize("lab_id", LAB_IDS)
def test_starter_runs_but_scores_below_full_marks(labs, fake, lab_id):
    lab = labs.get(lab_id)
    result = grade(lab, lab.starter_code, fake)
    assert result.status == "graded"
    assert 0 <= result.score < result.max_score
    assert all(t.output for t in result.tests)


@pytest.mark.parametrize("lab_id", LAB_IDS)
def test_every_test_has_points_and_teaching_feedback(labs, fake, lab_id):
    lab = labs.get(lab_id)
    result = grade(lab, lab.starter_code, fake)
    assert [t.name for t in result.tests] == [t.name for t in lab.tests]
    for t in result.tests:
        assert t.max_score > 0 and 0 <= t.score <= t.max_score
        assert len(t.output) > 20 and t.visibility == "visible"


# ---- dagger-aggregate ----------------------------------------------------------------------

REPLACE = "def aggregate(D_obs, D_act, new_obs, new_act):\n    return new_obs, new_act\n"


def test_dagger_replacing_instead_of_appending_gets_partial_credit(labs, fake):
    result = grade(labs.get("dagger-aggregate"), REPLACE, fake)
    assert 0 < result.score < result.max_score
    wrong = failing(result)
    assert "dropped the old pairs" in wrong["keeps every old pair"]
    assert "replaced D" in wrong["keeps every old pair"]
    grows = wrong["the dataset grows by each round's pairs"]
    assert "50 pairs after round 1; it should have 100" in grows and "dropped" in grows


def test_dagger_prepending_loses_only_the_order_point(labs, fake):
    code = ("import numpy as np\ndef aggregate(a, b, c, d):\n"
            "    return np.vstack([c, a]), np.vstack([d, b])\n")
    result = grade(labs.get("dagger-aggregate"), code, fake)
    assert result.score == result.max_score - 1
    assert "new ones come first" in failing(result)["old pairs first, then the new ones, in order"]


def test_dagger_outcome_has_drift_per_round_against_bc(labs, fake):
    result = grade(labs.get("dagger-aggregate"), source("dagger-aggregate", "reference.py"), fake)
    o = result.outcome
    assert o["kind"] == "dagger" and len(o["drift"]) == 6 and o["drift"][0] == o["bc_drift"]
    assert o["drift"][-1] < 0.3 * o["bc_drift"]
    assert o["dataset_sizes"] == o["expected_sizes"] == [50, 100, 150, 200, 250, 300]


def test_dagger_function_that_raises_is_explained_in_every_test(labs, fake):
    code = "def aggregate(a, b, c, d):\n    raise ValueError('not yet')\n"
    result = grade(labs.get("dagger-aggregate"), code, fake)
    assert result.status == "graded" and result.score == 0
    assert all("ValueError: not yet" in t.output for t in result.tests)


# ---- mean-vs-mode --------------------------------------------------------------------------

def test_median_instead_of_mean_gets_partial_credit(labs, fake):
    code = source("mean-vs-mode", "reference.py").replace(
        "np.mean(np.asarray(actions, dtype=float))", "np.median(actions)")
    result = grade(labs.get("mean-vs-mode"), code, fake)
    assert 0 < result.score < result.max_score
    wrong = failing(result)
    lopsided = wrong["mean_action: one swerve three times as common"]
    assert "is the median" in lopsided and "regressor outputs" in lopsided


def test_signed_distance_and_mode_index_are_named(labs, fake):
    code = source("mean-vs-mode", "reference.py").replace(
        "np.min(np.abs(np.asarray(actions, dtype=float) - float(action)))",
        "np.min(np.asarray(actions) - action)").replace(
        "float(modes[np.argmin(np.abs(modes - float(action)))])",
        "float(np.argmin(np.abs(modes - float(action))))")
    wrong = failing(grade(labs.get("mean-vs-mode"), code, fake))
    assert "cannot be negative" in wrong["miss_distance: distance to the nearest demo"]
    assert "looks like an index" in wrong["nearest_mode: commit to the closest mode"]


def test_mean_vs_mode_outcome_shows_the_mean_between_the_modes(labs, fake):
    o = grade(labs.get("mean-vs-mode"), source("mean-vs-mode", "reference.py"), fake).outcome
    assert o["kind"] == "mean_vs_mode" and o["modes"] == [-0.6, 0.6]
    assert abs(o["mean"]) < o["rock"] and o["mean_miss"] > 0.4 and o["mode_miss"] < 0.05
    assert len(o["demos"]) == 40


def test_mean_vs_mode_grading_is_cheap(labs, fake):
    lab = labs.get("mean-vs-mode")
    grade(lab, source("mean-vs-mode", "reference.py"), fake)
    assert fake.sessions == 1 and len(fake.last_child.calls) <= 12


# ---- gail-reward ---------------------------------------------------------------------------

def _gail_variant(old: str, new: str) -> str:
    code = source("gail-reward", "reference.py")
    assert old in code
    return code.replace(old, new)


def test_log_d_reward_gets_partial_credit(labs, fake):
    code = _gail_variant("return -np.log1p(-D)", "return np.log(D)")
    result = grade(labs.get("gail-reward"), code, fake)
    assert 0 < result.score < result.max_score
    assert "log D" in failing(result)["reward: equals −log(1 − D)"]
    assert "log D" in failing(result)["reward: finite at D = 0 and at D = 1"]


GAIL_ROUNDS = "adversarial rounds: your reward teaches the policy to stay and imitate"
CORRECT_D = ("import numpy as np\n"
             "def discriminator(z, w, b):\n"
             "    return 1 / (1 + np.exp(-np.clip(np.asarray(z) @ w + b, -500, 500)))\n")
GAIL_WRONG = {
    "starter": None,
    "log D": CORRECT_D + "def reward(D):\n    return np.log(np.clip(D, 1e-6, 1))\n",
    "unclipped": CORRECT_D + "def reward(D):\n    return -np.log(1 - D)\n",
    "flipped D": CORRECT_D.replace("np.exp(-np.clip", "np.exp(np.clip")
    + "def reward(D):\n    return -np.log1p(-np.clip(D, 0, 1 - 1e-6))\n",
}


@pytest.mark.parametrize("wrong", list(GAIL_WRONG))
def test_gail_wrong_answers_never_score_like_the_reference(labs, fake, wrong):
    lab = labs.get("gail-reward")
    code = GAIL_WRONG[wrong] or lab.starter_code
    for seed in (1, 2):
        ref = grade(lab, source("gail-reward", "reference.py"), fake, seed=seed)
        got = grade(lab, code, fake, seed=seed)
        assert got.score < ref.score == ref.max_score, (wrong, seed, failing(got))


def test_gail_log_d_with_a_correct_discriminator_loses_the_adversarial_rounds(labs, fake):
    """Kostrikov et al. 2019's termination bias: a reward below 0 at every step teaches the
    policy to end its episodes, however well the discriminator works."""
    lab = labs.get("gail-reward")
    for seed in (1, 2, 3):
        result = grade(lab, GAIL_WRONG["log D"], fake, seed=seed)
        wrong = failing(result)
        assert "discriminator: the logistic of z·w + b" not in wrong
        assert GAIL_ROUNDS in wrong and "step off the platform" in wrong[GAIL_ROUNDS]
        assert "termination bias" in wrong[GAIL_ROUNDS]


def test_gail_starter_raw_logits_lose_the_adversarial_rounds(labs, fake):
    lab = labs.get("gail-reward")
    wrong = failing(grade(lab, lab.starter_code, fake))
    assert GAIL_ROUNDS in wrong and "negative" in wrong[GAIL_ROUNDS]


def test_flipped_discriminator_is_named_and_the_policy_does_not_imitate(labs, fake):
    code = _gail_variant("+ float(b)\n", "+ float(b)\n    logits = -logits\n")
    wrong = failing(grade(labs.get("gail-reward"), code, fake))
    assert "sign is flipped" in wrong["discriminator: the logistic of z·w + b"]
    assert GAIL_ROUNDS in wrong


def test_unclipped_reward_gets_partial_credit(labs, fake):
    code = _gail_variant("D = np.clip(np.asarray(D, dtype=float), 0.0, 1.0 - EPS)",
                         "D = np.asarray(D, dtype=float)")
    result = grade(labs.get("gail-reward"), code, fake)
    assert 0 < result.score < result.max_score
    wrong = failing(result)
    assert "reward: finite at D = 0 and at D = 1" in wrong
    assert "inf" in wrong["reward: finite at D = 0 and at D = 1"]
    assert "Clip" in wrong["reward: finite at D = 0 and at D = 1"]


def _late(o: dict, key: str) -> float:
    return sum(o[key][-5:]) / 5


def test_gail_outcome_shows_what_each_reward_taught(labs, fake):
    """The plot data a student sees: the reference's policy lasts the episodes and closes on
    the expert; log D's walks off within a few steps; the starter's does neither."""
    lab = labs.get("gail-reward")
    rounds = len(ref_rounds := grade(lab, source("gail-reward", "reference.py"), fake).outcome["rounds"])
    assert rounds >= 20 and ref_rounds == list(range(1, rounds + 1))
    ref = grade(lab, source("gail-reward", "reference.py"), fake).outcome
    assert ref["kind"] == "gail" and len(ref["rounds"]) == rounds and ref["horizon"] == 20
    assert len(ref["accuracy"]) == len(ref["reward"]) == len(ref["steps"]) == rounds
    assert len(ref["distance"]) == rounds + 1
    assert ref["accuracy"][0] > 0.9 and _late(ref, "accuracy") < 0.85
    assert _late(ref, "steps") >= 18 and _late(ref, "distance") < 0.5 * ref["distance"][0]
    assert min(ref["reward"]) >= 0
    log_d = grade(lab, GAIL_WRONG["log D"], fake).outcome
    assert _late(log_d, "steps") < 6 and max(log_d["reward"]) < 0
    assert _late(log_d, "distance") > 0.8 * log_d["distance"][0]
    starter = grade(lab, lab.starter_code, fake).outcome
    assert _late(starter, "steps") < 12 and _late(starter, "distance") > ref["distance"][0]


# ---- the driver ----------------------------------------------------------------------------

def test_syntax_error_is_an_error_result_with_the_reason(labs, fake):
    result = grade(labs.get("mean-vs-mode"), "def mean_action(:\n", fake)
    assert result.status == "error" and result.score == 0
    assert "could not read your code" in result.message
    assert all(t.score == 0 for t in result.tests)


def test_code_over_64_kib_is_rejected_without_running(labs, fake):
    result = grade(labs.get("mean-vs-mode"), "#" * (64 * 1024 + 1), fake)
    assert result.status == "rejected" and result.score == 0 and fake.sessions == 0
    assert "64 KiB" in result.message


def test_missing_function_is_named(labs, fake):
    result = grade(labs.get("mean-vs-mode"), "def mean_action(a):\n    return 0.0\n", fake)
    assert "does not define `miss_distance`" in failing(result)[
        "miss_distance: distance to the nearest demo"]


def test_public_view_never_contains_reference_or_tests(labs):
    for lab in labs.all():
        public = json.dumps(lab.public())
        assert set(lab.public()) == {"id", "title", "chapter", "max_score", "instructions",
                                     "starter_code", "functions"}
        ref = source(lab.id, "reference.py")
        body = [l for l in ref.splitlines() if l.strip().startswith("return")]
        assert not any(json.dumps(l)[1:-1] in public for l in body if len(l) > 30)
        assert "suite" not in public and "def test" not in public
