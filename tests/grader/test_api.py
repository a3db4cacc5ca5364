"""The trusted-parent API the labs code against."""

import os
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


def test_several_calls_in_one_message_run_in_order_each_with_its_own_outcome(grader):
    code = ("n = 0\ndef bump(k):\n    global n\n    n += k\n    return n\n"
            "def boom():\n    raise ValueError('no')\n")
    with grader.session(code) as child:
        out = child.call_many([("bump", (2,), {}), ("boom", (), {}), ("nope", (), {}),
                               ("bump", (), {"k": 3})])
        assert out[0] == (True, 2) and out[3] == (True, 5)      # in order, state kept
        assert out[1][0] is False and out[1][1].kind == "exception" and "no" in out[1][1].message
        assert out[2][0] is False and out[2][1].kind == "missing_function"
        assert child.call("bump", 1) == 6                       # the session goes on


def test_a_crash_inside_a_batch_keeps_the_answers_before_it(grader):
    code = "import os\ndef f(x):\n    return x\ndef die():\n    os._exit(3)\n"
    with grader.session(code) as child:
        out = child.call_many([("f", (1,), {}), ("die", (), {}), ("f", (2,), {})])
    assert out[0] == (True, 1)
    assert out[1][0] is False and out[1][1].kind == "crashed"
    assert out[2] == (False, out[1][1])                         # never run: the same error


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


EVERYDAY = '''
import math, random, statistics, json, re, itertools, functools, collections, dataclasses, datetime, time
import numpy as np

@dataclasses.dataclass
class P:
    x: float

def f():
    rng = np.random.default_rng()          # OS entropy: getrandom
    a = rng.normal(size=(20, 4))
    w = np.linalg.solve(a.T @ a + np.eye(4), a.T @ np.ones(20))
    u, s, vt = np.linalg.svd(a, full_matrices=False)
    spec = np.fft.rfft(a[:, 0])
    np.random.seed(0); np.random.rand(3)
    out = {
        "w": w.shape, "s": bool((s > 0).all()), "fft": len(spec), "sorted": sorted([3, 1, 2]),
        "fmt": f"{math.pi:.3f} {1e-9:g}", "stats": statistics.mean([1, 2, 3]), "rand": 0 <= random.random() < 1,
        "json": json.loads(json.dumps({"k": [1]})), "re": re.findall(r"\\d+", "a1b22"),
        "iter": list(itertools.accumulate([1, 2, 3])), "counter": collections.Counter("aab")["a"],
        "p": P(1.5).x, "now": datetime.datetime.now().year > 2000, "t": time.time() > 0,
        "perf": time.perf_counter() >= 0, "gen": sum(i * i for i in range(10)),
        "where": np.where(a > 0, 1, 0).sum() >= 0, "clip": float(np.clip(5, 0, 1)),
        "lse": float(np.logaddexp(0, 0)), "argmin": int(np.argmin([3, 1, 2])), "enc": "é".encode("latin-1").hex(),
    }
    try:
        {}["missing"]
    except KeyError:
        out["caught"] = True
    return out
'''


def test_everyday_numpy_and_stdlib_work_inside_the_sandbox(grader):
    v = run(grader, EVERYDAY)
    assert v["w"] == (4,) and v["s"] and v["fft"] == 11 and v["sorted"] == [1, 2, 3]
    assert v["fmt"] == "3.142 1e-09" and v["re"] == ["1", "22"] and v["iter"] == [1, 3, 6]
    assert v["counter"] == 2 and v["p"] == 1.5 and v["now"] and v["caught"] and v["enc"] == "e9"


def test_zygote_is_replaced_after_it_dies():
    g = Grader()
    g.start()
    try:
        old = g._zygote.proc
        old.kill()
        old.wait()
        deadline = time.monotonic() + 2
        while g._zygote.alive() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert run(g, "def f():\n    return 7\n") == 7
        assert g._zygote.proc.pid != old.pid and g.available
    finally:
        g.stop()


def test_dev_mode_is_reported():
    g = Grader(dev_mode=True)
    g.start()
    try:
        assert g.status()["dev_mode"] is True and g.available
    finally:
        g.stop()


def test_elapsed_counts_cpu_and_wall(grader):
    code = "import time\ndef burn():\n    t = time.process_time()\n    while time.process_time() - t < 0.2:\n        pass\n"
    with grader.session(code) as child:
        child.call("burn")
        cpu, wall = child.elapsed
    assert 0.15 < cpu < 1.5 and wall >= cpu * 0.9


def test_no_fd_or_zombie_leaks(grader):
    before = len(os.listdir("/proc/self/fd"))
    codes = ["def f():\n    return 1\n", "def f():\n    raise ValueError\n", "import os\ndef f():\n    os._exit(3)\n",
             "def f(:\n", "def f():\n    return object()\n"]
    for i in range(40):
        try:
            run(grader, codes[i % len(codes)])
        except StudentCodeError:
            pass
    time.sleep(0.3)
    warm = [entry[1][0].pid for entry in list(grader._warm)]
    assert len(os.listdir("/proc/self/fd")) <= before + 3 * grader.warm_children
    zygote = grader._zygote.proc.pid
    children = [int(c) for c in open(f"/proc/{zygote}/task/{zygote}/children").read().split()]
    assert set(children) <= set(warm)  # every used child killed and reaped; only the warm ones wait


def test_warm_children_are_used_once_and_replaced(grader):
    time.sleep(0.2)
    pids = []
    for _ in range(4):
        with grader.session("import os\ndef f():\n    return os.getpid()\n") as child:
            pids.append(child.call("f"))
    assert len(set(pids)) == 4  # never the same process twice


def test_without_warm_children_sessions_still_work():
    g = Grader(warm_children=0)
    g.start()
    try:
        assert run(g, "def f():\n    return 2\n") == 2 and not g._warm
    finally:
        g.stop()


def test_stopping_mid_submission_is_unavailable_not_the_students_fault():
    g = Grader()
    g.start()
    with g.session("import time\ndef f():\n    time.sleep(3)\n") as child:
        threading.Timer(0.3, g.stop).start()
        with pytest.raises(SandboxUnavailable):
            child.call("f")


def test_concurrent_sessions_are_capped():
    g = Grader(limits=Limits(wall_seconds=0.5), max_sessions=2)
    g.start()
    try:
        code = "def f():\n    return 1\n"
        with g.session(code), g.session(code):
            with pytest.raises(SandboxUnavailable):
                with g.session(code):
                    pass
        assert run(g, code) == 1  # slots come back
    finally:
        g.stop()
