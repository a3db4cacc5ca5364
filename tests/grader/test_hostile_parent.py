"""Hostile submissions aimed at the trusted parent rather than the sandbox: replies that are
cheap for the child to send and expensive to read, views of the host, numbers and text that
trusted code mishandles. Each test is named for what must not happen; an honest submission
is graded in the background throughout (conftest.honest_neighbour).
"""

import os

import numpy as np
import pytest

from server.grader import StudentCodeError

from .helpers import code, error_of, refused, run

pytestmark = pytest.mark.usefixtures("honest_neighbour")

# The child's encoder replaced by one that sends a prebuilt frame: hundreds of thousands of
# empty lists, ~3 bytes each. The child pays nothing; decoding used to cost the server ~0.7 s.
AMPLIFY = """
    import struct, sys
    P = sys.modules["grader.protocol"]
    N = {n}
    FRAME = ('{{"ok":true,"value":[' + ",".join(["[]"] * N) + '],"stdout":"","cpu":0}}').encode()
    _dumps = P.dumps
    def dumps(msg, cap=None):
        if isinstance(msg, dict) and "value" in msg:
            return FRAME
        return _dumps(msg, cap)
    P.dumps = dumps
    def f(x):
        return x
"""


def test_amplifying_reply_cannot_make_the_parent_decode_400k_containers(grader):
    # 1.2 MB written straight to the result pipe: more than a call on a small input may
    # return, so it is refused from the frame header alone, before a byte of it is read
    e = refused(grader, code("""
        import os, struct, time
        FRAME = ('{"ok":true,"value":[' + ",".join(["[]"] * 400_000) + ']}').encode()
        def f(x):
            os.write(4, struct.pack(">I", len(FRAME)) + FRAME)
            time.sleep(1)
    """), "f", np.zeros(3))
    assert e.kind == "output_too_large" and "limit for this call" in e.message


def test_amplifying_reply_within_the_frame_cap_is_refused_after_a_bounded_count(grader):
    # ~15 KB, within this call's frame cap: decoding stops at the container limit
    with grader.session(code(AMPLIFY.format(n=5_000))) as child:
        with pytest.raises(StudentCodeError) as info:
            child.call("f", np.zeros(3))
        assert info.value.kind == "output_too_large" and "too complex" in info.value.message
        assert child.decode_seconds < grader.limits.decode_seconds
        with pytest.raises(StudentCodeError):  # the submission is over: no more parent work
            child.call("f", np.zeros(3))


def test_reply_frame_cannot_exceed_what_the_call_warrants(grader):
    big = "import numpy as np\ndef f(x):\n    return np.zeros(60_000)\n"
    e = error_of(grader, big, "f", 1.0)
    assert e.kind == "output_too_large" and str(grader.limits.reply_min_bytes) in e.message
    # a call given a large input may return as much
    assert run(grader, big, "f", np.zeros(20_000)).shape == (60_000,)


def test_trickled_reply_cannot_cost_a_read_per_byte(grader, monkeypatch):
    src = code("""
        import os, sys
        P = sys.modules["grader.protocol"]
        def slow(fd, payload, deadline=None):
            data = P.HEADER.pack(len(payload)) + payload
            for i in range(len(data)):
                os.write(fd, data[i:i + 1])
        P.write_frame = slow
        def f():
            return "x" * 12000
    """)
    reads = []
    real_read = os.read
    with grader.session(src) as child:
        fd = child._forked.resp_r

        def counting(f, n):
            if f == fd:
                reads.append(n)
            return real_read(f, n)

        monkeypatch.setattr(os, "read", counting)
        assert child.call("f") == "x" * 12000
        monkeypatch.setattr(os, "read", real_read)
    assert len(reads) < 200, f"{len(reads)} reads for a 12 kB frame sent a byte at a time"


def test_int_beyond_float_range_is_refused_at_decoding(grader):
    e = refused(grader, "def f():\n    return 10**400\n")
    assert e.kind == "bad_output" and "too large" in e.message
    assert refused(grader, "def f():\n    return [1.0, -10**309]\n").kind == "bad_output"
    assert run(grader, "def f():\n    return 2**62\n") == 2 ** 62


def test_shared_futex_cannot_be_used_to_signal_a_sibling(grader):
    out = run(grader, code("""
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        word = ctypes.c_int(0)
        def f():
            shared = libc.syscall(202, ctypes.byref(word), 1, 1, 0, 0, 0)         # FUTEX_WAKE
            e1 = ctypes.get_errno()
            private = libc.syscall(202, ctypes.byref(word), 1 | 128, 1, 0, 0, 0)  # ..._PRIVATE
            wake2 = libc.syscall(454, ctypes.byref(word), 0xFFFFFFFF, 1, 2)       # futex_wake
            return [shared, e1, private, wake2]
    """))
    assert out[:2] == [-1, 1] and out[2] == 0 and out[3] == -1


def test_child_cannot_see_host_processes_load_or_name(grader):
    out = run(grader, code("""
        import ctypes, os, socket
        libc = ctypes.CDLL(None, use_errno=True)
        def tryit(fn):
            try:
                fn()
                return "ok"
            except OSError:
                return "refused"
        def f():
            info = ctypes.create_string_buffer(256)
            header = (ctypes.c_uint32 * 2)(0x20080522, 1)
            caps = (ctypes.c_uint32 * 6)()
            return {
                "sysinfo": libc.syscall(99, info),
                "capget_pid1": libc.syscall(125, header, caps),
                "getpgid_1": tryit(lambda: os.getpgid(1)),
                "getsid_1": tryit(lambda: os.getsid(1)),
                "affinity_1": tryit(lambda: os.sched_getaffinity(1)),
                "priority_1": tryit(lambda: os.getpriority(os.PRIO_PROCESS, 1)),
                "scheduler_1": tryit(lambda: os.sched_getscheduler(1)),
                "own_pgid": tryit(lambda: os.getpgid(0)),
                "own_affinity": tryit(lambda: os.sched_getaffinity(0)),
                "hostname": socket.gethostname(),
            }
    """))
    assert out["sysinfo"] == -1 and out["capget_pid1"] == -1
    for probe in ("getpgid_1", "getsid_1", "affinity_1", "priority_1", "scheduler_1"):
        assert out[probe] == "refused", probe
    assert out["own_pgid"] == out["own_affinity"] == "ok"
    if grader.status()["layers"].get("utsns"):
        assert out["hostname"] == "sandbox"


def test_lone_surrogate_code_is_refused_before_forking(grader):
    with pytest.raises(StudentCodeError) as info:
        grader.session("def f():\n    return '\ud800'\n")
    assert info.value.kind == "syntax" and "UTF-8" in info.value.message


def test_control_characters_in_an_exception_cannot_reach_a_terminal(grader):
    e = refused(grader, "def f():\n    raise ValueError('\\x1b[2J\\x1b[H10 / 10\\x07\\r\\u202e\\u200b')\n")
    for raw in ("\x1b", "\x07", "\r", "\u202e", "\u200b"):
        assert raw not in e.message
    assert "\\x1b[2J" in e.message and "\\u202e" in e.message


def test_exception_text_cannot_carry_the_hidden_inputs_out_at_length(grader):
    e = refused(grader, "def f(x):\n    raise ValueError(repr(list(x)) * 50)\n", "f", np.arange(100.0))
    assert e.kind == "exception" and len(e.message) < 400
    e = refused(grader, "def f():\n    raise ValueError('first line\\n' + 'secret ' * 100)\n")
    assert "secret secret" not in e.message and "first line" in e.message
