"""The labs graded through the real sandbox (server.grader.Grader), end to end."""
from __future__ import annotations

import io
import json
from contextlib import contextmanager

import pytest

from server.labs.cli import grade_file
from server.labs.driver import grade
from tests.labs.conftest import LABS, source

LAB_IDS = ["dagger-aggregate", "mean-vs-mode", "gail-reward"]


@pytest.mark.parametrize("lab_id", LAB_IDS)
def test_reference_full_marks_and_starter_below_in_the_sandbox(labs, real_grader, lab_id):
    lab = labs.get(lab_id)
    ref = grade(lab, source(lab_id, "reference.py"), real_grader)
    assert ref.status == "graded" and ref.score == ref.max_score, \
        {t.name: t.output for t in ref.tests if t.score < t.max_score}
    starter = grade(lab, lab.starter_code, real_grader)
    assert starter.status == "graded" and starter.score < starter.max_score


class _OneByOne:
    """The real grader, but every call its own round trip (no call_many)."""

    def __init__(self, grader):
        self.grader, self.limits = grader, grader.limits

    def status(self):
        return self.grader.status()

    @contextmanager
    def session(self, code):
        with self.grader.session(code) as child:
            yield type("Child", (), {"call": staticmethod(child.call)})()


MEAN_VS_MODE_VARIANTS = {
    "reference": source("mean-vs-mode", "reference.py"),
    "starter": source("mean-vs-mode", "starter.py"),
    "median and an error": (
        "import numpy as np\ndef mean_action(a):\n    return float(np.median(a))\n"
        "def miss_distance(a, d):\n    if a > 1:\n        raise ValueError('far')\n"
        "    return float(np.min(np.abs(np.asarray(d) - a)))\n"
        "def nearest_mode(a, m):\n    return 'left'\n"),
    "stateful": (
        "n = 0\ndef mean_action(a):\n    global n\n    n += 1\n    return float(n)\n"
        "def miss_distance(a, d):\n    return float(n)\n"
        "def nearest_mode(a, m):\n    global n\n    n += 10\n    return float(m[0])\n"),
    "exits in nearest_mode": (
        source("mean-vs-mode", "reference.py")
        + "\ndef nearest_mode(action, modes):\n    import os\n    os._exit(1)\n"),
}


@pytest.mark.parametrize("variant", sorted(MEAN_VS_MODE_VARIANTS))
def test_announced_calls_grade_exactly_as_one_call_at_a_time(labs, real_grader, variant):
    lab, code = labs.get("mean-vs-mode"), MEAN_VS_MODE_VARIANTS[variant]
    batched = grade(lab, code, real_grader, seed=11)
    one_by_one = grade(lab, code, _OneByOne(real_grader), seed=11)
    assert [(t.score, t.output) for t in batched.tests] == \
        [(t.score, t.output) for t in one_by_one.tests]
    assert (batched.status, batched.score, batched.outcome) == \
        (one_by_one.status, one_by_one.score, one_by_one.outcome)


def test_replace_instead_of_append_gets_partial_credit_in_the_sandbox(labs, real_grader):
    code = "def aggregate(D_obs, D_act, new_obs, new_act):\n    return new_obs, new_act\n"
    result = grade(labs.get("dagger-aggregate"), code, real_grader)
    assert 0 < result.score < result.max_score
    assert any("dropped" in t.output for t in result.tests)


def test_infinite_reward_crosses_the_sandbox_and_is_explained(labs, real_grader):
    code = source("gail-reward", "reference.py").replace(
        "D = np.clip(np.asarray(D, dtype=float), 0.0, 1.0 - EPS)", "D = np.asarray(D, dtype=float)")
    result = grade(labs.get("gail-reward"), code, real_grader)
    assert result.score == result.max_score - 1
    assert "inf" in next(t.output for t in result.tests if t.score < t.max_score)


def test_endless_loop_times_out_and_later_tests_say_why(labs, real_grader):
    code = ("def mean_action(a):\n    while True:\n        pass\n"
            "def miss_distance(a, b):\n    return 0.0\n"
            "def nearest_mode(a, m):\n    return 0.0\n")
    result = grade(labs.get("mean-vs-mode"), code, real_grader)
    assert result.status == "graded" and result.score == 0
    assert "ran out of time" in result.tests[0].output
    assert result.tests[-1].output.startswith("Not run")
    assert result.execution_time < 8


def test_code_that_fails_to_load_is_an_error_result(labs, real_grader):
    result = grade(labs.get("mean-vs-mode"), "import numpy as np\nraise RuntimeError('boom')\n",
                   real_grader)
    assert result.status == "error" and "boom" in result.message


def test_student_code_cannot_read_the_hidden_tests(labs, real_grader):
    path = LABS / "mean-vs-mode" / "tests.py"
    code = (f"def mean_action(a):\n    return len(open({str(path)!r}).read())\n"
            "def miss_distance(a, b):\n    return 0.0\n"
            "def nearest_mode(a, m):\n    return 0.0\n")
    result = grade(labs.get("mean-vs-mode"), code, real_grader)
    assert result.tests[0].score == 0
    assert "Error" in result.tests[0].output      # PermissionError / FileNotFoundError


@pytest.mark.parametrize("fmt", ["json", "gradescope"])
def test_cli_grade_file_prints_machine_readable_results(real_grader, fmt):
    out, err = io.StringIO(), io.StringIO()
    rc = grade_file("mean-vs-mode", str(LABS / "mean-vs-mode" / "reference.py"), fmt,
                    out=out, err=err, runner=real_grader)
    assert rc == 0, err.getvalue()
    body = json.loads(out.getvalue())
    assert body["score"] == body["max_score"] == 10
    assert body["execution_time"] > 0 and len(body["tests"]) == 5
    for t in body["tests"]:
        assert {"name", "score", "max_score", "output", "visibility"} <= set(t)
    if fmt == "gradescope":
        assert isinstance(body["output"], str) and body["visibility"] == "visible"


def test_cli_usage_errors_exit_non_zero(tmp_path):
    err = io.StringIO()
    assert grade_file("nope", "x.py", "text", err=err) == 2 and "unknown lab" in err.getvalue()
    big = tmp_path / "big.py"
    big.write_text("#" * (64 * 1024 + 1))
    assert grade_file("mean-vs-mode", str(big), "text", err=io.StringIO()) == 2
    assert grade_file("mean-vs-mode", str(tmp_path / "missing.py"), "text",
                      err=io.StringIO()) == 2
    assert grade_file("mean-vs-mode", str(big), "yaml", err=io.StringIO()) == 2


def test_api_grades_through_the_real_sandbox(app_factory):
    from fastapi.testclient import TestClient
    app = app_factory(start_grader=True)
    with TestClient(app) as client:
        if not app.state.grader.status()["available"]:
            pytest.skip(app.state.grader.status()["reason"])
        token = client.post("/api/students", json={"name": "Ada"}).json()["token"]
        r = client.post("/api/labs/mean-vs-mode/submissions",
                        json={"code": source("mean-vs-mode", "reference.py")},
                        headers={"Authorization": f"Bearer {token}"})
        assert r.status_code == 201 and r.json()["score"] == 10
