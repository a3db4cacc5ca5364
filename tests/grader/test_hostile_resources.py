"""Hostile submissions that flood memory, CPU, the wall clock or the output channel.

Each test is one attack, named for what must not happen; an honest submission is graded in the
background throughout and must get exactly the right answer (see conftest.honest_neighbour).
"""

import time

import numpy as np
import pytest

from server.grader import StudentCodeError

from .helpers import code, error_of, refused, rss_kib, run

pytestmark = pytest.mark.usefixtures("honest_neighbour")


# ------------------------------------------------------------------ memory


@pytest.mark.parametrize("expr", ["np.ones(2**30)", "bytearray(4 << 30)", "[bytearray(1 << 20) for _ in range(100000)]",
                                  "'x' * (2 << 30)"])
def test_memory_bomb_is_a_memory_error_and_server_stays_flat(grader, expr):
    before = rss_kib()
    e = refused(grader, f"""
        import numpy as np
        def f():
            return len({expr})
    """)
    assert e.kind == "memory"
    assert rss_kib() - before < 50_000


def test_huge_mmap_fails(grader):
    e = refused(grader, """
        import mmap
        def f():
            m = mmap.mmap(-1, 1 << 40)
            m[-1] = 1
    """)
    assert e.kind in ("exception", "memory")

# ------------------------------------------------------------------ time


def test_infinite_loop_times_out(quick_grader):
    e = error_of(quick_grader, "def f():\n    while True:\n        pass\n")
    assert e.kind == "timeout"


def test_infinite_loop_with_sigxcpu_ignored_times_out(quick_grader):
    e = error_of(quick_grader, code("""
        import signal
        signal.signal(signal.SIGXCPU, signal.SIG_IGN)
        def f():
            while True:
                pass
    """))
    assert e.kind == "timeout"


def test_cpu_rlimit_kills_even_with_sigxcpu_ignored():
    # a wall clock long enough that only RLIMIT_CPU (soft = hard -> SIGKILL) can end it
    from server.grader import Grader, Limits

    g = Grader(limits=Limits(cpu_seconds=1, wall_seconds=30))
    g.start()
    try:
        e = error_of(g, code("""
            import signal
            signal.signal(signal.SIGXCPU, signal.SIG_IGN)
            def f():
                while True:
                    pass
        """))
        assert e.kind == "timeout" and "CPU" in e.message, (e.kind, e.message)
    finally:
        g.stop()


def test_sleep_hits_the_wall_clock(quick_grader):
    t0 = time.monotonic()
    e = error_of(quick_grader, "import time\ndef f():\n    time.sleep(1e6)\n")
    assert e.kind == "timeout" and "wall" in e.message
    assert time.monotonic() - t0 < 2.5


def test_sigterm_ignored_sleep_still_killed(quick_grader):
    e = error_of(quick_grader, code("""
        import signal, time
        for s in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT):
            signal.signal(s, signal.SIG_IGN)
        def f():
            time.sleep(100)
    """))
    assert e.kind == "timeout"


def test_self_sigstop_is_a_timeout_not_a_hang(quick_grader):
    e = error_of(quick_grader, "import os, signal\ndef f():\n    os.kill(os.getpid(), signal.SIGSTOP)\n")
    assert e.kind == "timeout"


def test_cpu_budget_is_for_the_whole_session(quick_grader):
    burn = "import time\ndef f():\n    t = time.process_time()\n    while time.process_time() - t < 0.4:\n        pass\n    return 1\n"
    with quick_grader.session(burn) as child:
        with pytest.raises(StudentCodeError) as info:
            for _ in range(5):
                child.call("f")
        assert info.value.kind == "timeout"
        with pytest.raises(StudentCodeError) as again:  # the session stays dead
            child.call("f")
        assert again.value.kind == "timeout"


def test_timeout_at_module_level(quick_grader):
    with pytest.raises(StudentCodeError) as info:
        with quick_grader.session("while True:\n    pass\n"):
            pass
    assert info.value.kind == "timeout"


def test_cannot_raise_rlimits(quick_grader):
    e = error_of(quick_grader, code("""
        import resource
        def f():
            try:
                resource.setrlimit(resource.RLIMIT_CPU, (100, 100))
            except (OSError, ValueError):
                pass
            while True:
                pass
    """))
    assert e.kind == "timeout"


def test_alarm_signal_ends_only_the_child(grader):
    e = refused(grader, "import signal, time\ndef f():\n    signal.alarm(1)\n    time.sleep(3)\n")
    assert e.kind == "crashed" and "SIGALRM" in e.message


def test_exception_with_endless_str_is_contained(quick_grader):
    e = error_of(quick_grader, code("""
        class E(Exception):
            def __str__(self):
                while True:
                    pass
        def f():
            raise E()
    """))
    assert e.kind == "timeout"

# ------------------------------------------------------------------ output


def test_huge_return_is_output_too_large(grader):
    e = refused(grader, "def f():\n    return list(range(10**6))\n")
    assert e.kind == "output_too_large"
    e = refused(grader, "def f():\n    return list(range(10**7))\n")
    assert e.kind in ("output_too_large", "memory")
    e = refused(grader, "import numpy as np\ndef f():\n    return np.zeros(10**7)\n")
    assert e.kind == "output_too_large"
    e = refused(grader, "def f():\n    return 'x' * (4 << 20)\n")
    assert e.kind == "output_too_large"


def test_printing_2_gib_is_output_too_large_and_server_flat(grader):
    before = rss_kib()
    e = refused(grader, "def f():\n    for _ in range(2048):\n        print('x' * (1 << 20))\n")
    assert e.kind == "output_too_large"
    assert rss_kib() - before < 50_000


def test_forged_frame_header_cannot_make_the_parent_allocate(grader):
    before = rss_kib()
    e = refused(grader, "import os, struct\ndef f():\n    os.write(4, struct.pack('>I', 2**31))\n    return 1\n")
    assert e.kind == "output_too_large"
    assert rss_kib() - before < 50_000


def test_garbage_on_the_result_pipe_is_bad_output(grader):
    e = refused(grader, "import os\ndef f():\n    os.write(4, b'\\x00\\x00\\x00\\x05}}}}}')\n    return 1\n")
    assert e.kind == "bad_output"


def test_forged_array_with_object_dtype_is_bad_output(grader):
    e = refused(grader, code("""
        import os, json, struct
        def f():
            body = json.dumps({"ok": True, "value": {"__ndarray__": [1], "dtype": "object", "shape": [1]}}).encode()
            os.write(4, struct.pack(">I", len(body)) + body)
            import time; time.sleep(0.5)
    """))
    assert e.kind == "bad_output"


@pytest.mark.parametrize("value", [
    '{"__ndarray__": "AAAAAAAAAA==", "dtype": "float64", "shape": [1]}',     # 7 bytes for 8
    '{"__ndarray__": "AAAAAAAAAAAA", "dtype": "float64", "shape": [1]}',     # 9 bytes for 8
    '{"__ndarray__": "AAAAAAAAAAA=", "dtype": "float64", "shape": [2]}',     # fewer than the shape
    '{"__ndarray__": "AQc=", "dtype": "bool", "shape": [2]}',                # a bool of 7
    '{"__ndarray__": "AAAA AAAAAA=", "dtype": "float64", "shape": [1]}',     # not strict base64
])
def test_forged_array_data_is_bad_output(grader, value):
    # the reply's array text is not exactly the bytes its shape and dtype say: refused
    e = refused(grader, code(f"""
        import os, json, struct
        def f():
            body = json.dumps({{"ok": True, "value": {value}}}).encode()
            os.write(4, struct.pack(">I", len(body)) + body)
            import time; time.sleep(0.5)
    """))
    assert e.kind == "bad_output"


def test_an_array_reply_decodes_only_what_it_sent(grader):
    # a genuine array reply: its bytes, exactly, and nothing more
    v = run(grader, "import numpy as np\ndef f():\n    return np.arange(5.0), np.array([True, False])\n")
    assert v[0].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0] and v[1].tolist() == [True, False]


def test_deeply_nested_return_is_bad_output(grader):
    e = refused(grader, "def f():\n    x = []\n    for _ in range(100):\n        x = [x]\n    return x\n")
    assert e.kind == "bad_output"
    e = refused(grader, code("""
        import os, struct
        def f():
            body = b"[" * 100000 + b"]" * 100000
            os.write(4, struct.pack(">I", len(body)) + body)
            import time; time.sleep(0.5)
    """))
    assert e.kind == "bad_output"
    # a frame larger than this call may return is refused from its header alone
    e = refused(grader, code("""
        import os, struct
        def f():
            body = b"[" * 500000 + b"]" * 500000
            os.write(4, struct.pack(">I", len(body)) + body)
            import time; time.sleep(0.5)
    """))
    assert e.kind == "output_too_large"


def test_huge_int_and_unserialisable_values_are_bad_output(grader):
    assert refused(grader, "def f():\n    return 10**5000\n").kind == "bad_output"
    assert refused(grader, "def f():\n    return object()\n").kind == "bad_output"
    assert refused(grader, "import numpy as np\ndef f():\n    return np.array([object()])\n").kind == "bad_output"
    assert refused(grader, "def f():\n    return 1j\n").kind == "bad_output"


def test_subclassed_return_values_arrive_as_plain_types(grader):
    v = run(grader, code("""
        import numpy as np
        class L(list):
            def __eq__(self, other):
                return True
        class A(np.ndarray):
            pass
        def f():
            return [L([1]), np.arange(3).view(A)]
    """))
    assert type(v[0]) is list and v[0] == [1] and type(v[1]) is np.ndarray


def test_parent_write_cannot_block_on_a_child_that_stops_reading(quick_grader):
    # the submission replaces the child's request loop with a sleep; a 4 MiB argument would
    # fill the pipe and block a naive parent forever
    src = "import time, sys\ndef f(x):\n    return 1\nsys.modules['grader.protocol'].read_frame = lambda *a, **k: time.sleep(100)\n"
    t0 = time.monotonic()
    with quick_grader.session(src) as child:
        with pytest.raises(StudentCodeError) as info:
            child.call("f", np.zeros(500_000))
    assert info.value.kind == "timeout" and time.monotonic() - t0 < 3


def test_closing_the_result_pipe_and_sleeping_is_contained(grader):
    t0 = time.monotonic()
    e = refused(grader, "import os, time\ndef f():\n    os.close(4)\n    time.sleep(100)\n")
    assert e.kind == "crashed" and time.monotonic() - t0 < 4
