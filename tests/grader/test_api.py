"""The trusted-parent API the labs code against."""

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from server.grader import Grader, Limits, SandboxUnavailable, StudentCodeError

from .helpers import HONEST, error_of, honest_ok, run


def test_status_reports_every_layer_active(grader):
    status = grader.status()
    assert status["available"] is True and status["reason"] is None and status["dev_mode"] is False
    for layer in ("uid", "fds", "setsid", "rlimits", "landlock", "seccomp", "fsroot", "no_new_privs"):
        assert status["layers"][layer] is True, layer


def test_arrays_and_tuples_round_trip(grader):
    obs, act = run(grader, HONEST, "aggregate", np.ones((2, 3)), np.zeros((2, 1), np.int64),
                   np.full((1, 3), 2.0), np.ones((1, 1), np.int64))
    assert obs.dtype == np.float64 and obs.shape == (3, 3) and obs[2].tolist() == [2, 2, 2]
    assert act.dtype == np.int64 and act[:, 0].tolist() == [0, 0, 1]


def test_one_child_serves_many_calls_and_keeps_state(grader):
    code = "n = 0\ndef bump(k):\n    global n\n    n += k\n    return n\n"
    with grader.session(code) as child:
        assert [child.call("bump", 2) for _ in range(3)] == [2, 4, 6]
        cpu, wall = child.elapsed
        assert 0 <= cpu < 2 and 0 < wall < 5


def test_scalars_strings_dicts_nan(grader):
    code = "import math\ndef f():\n    return {'a': [1, 2.5, None, True], 'b': 'é', 'nan': math.nan, 'x': float('inf')}\n"
    v = run(grader, code)
    assert v["a"] == [1, 2.5, None, True] and v["b"] == "é" and np.isnan(v["nan"]) and v["x"] == float("inf")


def test_exception_message_shows_only_student_lines(grader):
    code = "def f(x):\n    y = 1\n    return x / 0\n"
    e = error_of(grader, code, "f", 3)
    assert e.kind == "exception"
    assert "ZeroDivisionError" in e.message and "line 3" in e.message and "return x / 0" in e.message
    assert "child.py" not in e.message and "grader" not in e.message


def test_exception_in_student_helper_frames_is_shown(grader):
    code = "import numpy as np\ndef g(a):\n    return np.concatenate(a, axis=5)\ndef f():\n    return g([np.ones(2)])\n"
    e = error_of(grader, code)
    assert e.kind == "exception" and "line 3, in g" in e.message and "line 5, in f" in e.message
    assert "site-packages" not in e.message


def test_syntax_error_is_reported_at_session_start(grader):
    with pytest.raises(StudentCodeError) as info:
        with grader.session("def f(:\n  pass\n"):
            pass
    assert info.value.kind == "syntax" and "line 1" in info.value.message


def test_module_level_exception_is_reported(grader):
    with pytest.raises(StudentCodeError) as info:
        with grader.session("raise ValueError('boom')\n"):
            pass
    assert info.value.kind == "exception" and "boom" in info.value.message


def test_missing_function(grader):
    with grader.session("def other():\n    return 1\n") as child:
        with pytest.raises(StudentCodeError) as info:
            child.call("aggregate")
        assert info.value.kind == "missing_function"
        assert child.call("other") == 1  # the session survives a missing function


def test_calling_a_non_function_is_missing_function(grader):
    e = error_of(grader, "aggregate = 3\n", "aggregate")
    assert e.kind == "missing_function"


def test_code_over_64_kib_is_rejected_before_forking(grader):
    with pytest.raises(StudentCodeError) as info:
        grader.session("x = 1\n" * 12000)
    assert "limit" in info.value.message


def test_printing_is_captured_not_logged(grader, capfd):
    with grader.session("def f():\n    print('hello from student')\n    return 1\n") as child:
        assert child.call("f") == 1
        assert "hello from student" in child.stdout
    out, err = capfd.readouterr()
    assert "hello from student" not in out + err


def test_exception_session_survives_for_next_call(grader):
    code = "def f(x):\n    if x:\n        raise KeyError(x)\n    return 0\n"
    with grader.session(code) as child:
        with pytest.raises(StudentCodeError):
            child.call("f", 1)
        assert child.call("f", 0) == 0


def test_sixteen_concurrent_sessions_all_correct(grader):
    with ThreadPoolExecutor(16) as pool:
        results = list(pool.map(lambda i: honest_ok(grader, i), range(64)))
    assert all(results)


def test_session_refused_before_start():
    g = Grader()
    assert g.available is False
    with pytest.raises(SandboxUnavailable):
        g.session("def f():\n    return 1\n")


def test_fails_closed_when_uid_cannot_be_dropped():
    g = Grader(limits=Limits(sandbox_uid=0, sandbox_gid=0))
    g.start()  # never raises
    try:
        status = g.status()
        assert status["available"] is False and status["reason"]
        with pytest.raises(SandboxUnavailable):
            g.session("def f():\n    return 1\n")
    finally:
        g.stop()


def test_stop_then_unavailable():
    g = Grader()
    g.start()
    assert g.available
    g.stop()
    assert not g.available
    with pytest.raises(SandboxUnavailable):
        g.session("def f():\n    return 1\n")
