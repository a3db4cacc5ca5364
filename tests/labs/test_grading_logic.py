"""The labs' grading logic (in-process fake runner): the reference scores full marks, the
starter does not, and the classic wrong answers earn partial credit with feedback that names
the mistake."""
from __future__ import annotations

import json

import pytest

from server.labs.driver import grade
from tests.labs.conftest import source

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
    assert "is the median" in lopsided and "0.2941" in lopsided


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


def test_unclipped_reward_gets_partial_credit(labs, fake):
    code = _gail_variant("D = np.clip(np.asarray(D, dtype=float), 0.0, 1.0 - EPS)",
                         "D = np.asarray(D, dtype=float)")
    result = grade(labs.get("gail-reward"), code, fake)
    assert 0 < result.score < result.max_score
    wrong = failing(result)
    assert list(wrong) == ["reward: finite at D = 0 and at D = 1"]
    assert "inf" in wrong["reward: finite at D = 0 and at D = 1"]
    assert "Clip" in wrong["reward: finite at D = 0 and at D = 1"]


def test_flipped_discriminator_is_named_and_the_policy_runs_away(labs, fake):
    code = _gail_variant("+ float(b)\n", "+ float(b)\n    logits = -logits\n")
    wrong = failing(grade(labs.get("gail-reward"), code, fake))
    assert "sign is flipped" in wrong["discriminator: the logistic of z·w + b"]
    assert "adversarial rounds: your reward pulls the policy onto the expert" in wrong


def test_gail_outcome_has_per_round_accuracy_reward_distance(labs, fake):
    o = grade(labs.get("gail-reward"), source("gail-reward", "reference.py"), fake).outcome
    assert o["kind"] == "gail" and len(o["rounds"]) == 30
    assert len(o["accuracy"]) == len(o["reward"]) == 30 and len(o["distance"]) == 31
    assert o["accuracy"][0] > 0.9 and 0.3 < sum(o["accuracy"][-10:]) / 10 < 0.75
    assert o["reward"][-1] > o["reward"][0]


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
