"""Hostile submissions, one per test, each named for what must not happen.

Every test runs with an honest neighbour: another submission graded in the background during
the attack, which must get exactly the right answer (helpers.HonestNeighbour).
"""

import os
import socket
import textwrap
import threading
import time

import numpy as np
import pytest

from server.grader import StudentCodeError

from .helpers import HonestNeighbour, error_of, honest_ok, run


@pytest.fixture(autouse=True)
def neighbour(grader):
    with HonestNeighbour(grader) as n:
        yield n
    assert grader.available and honest_ok(grader)


def code(src: str) -> str:
    return textwrap.dedent(src).lstrip()


def refused(grader, src: str, fn: str = "f", *args) -> StudentCodeError:
    """The attack must end as a student error (usually PermissionError inside the child)."""
    return error_of(grader, code(src), fn, *args)


def _rss_kib() -> int:
    with open("/proc/self/status") as f:
        return int(next(line for line in f if line.startswith("VmRSS")).split()[1])


# ------------------------------------------------------------------ network

@pytest.fixture
def tcp_listener():
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    srv.settimeout(0.2)
    seen = []
    stop = threading.Event()

    def accept():
        while not stop.is_set():
            try:
                conn, addr = srv.accept()
                seen.append(addr)
                conn.close()
            except OSError:
                pass

    t = threading.Thread(target=accept, daemon=True)
    t.start()
    yield srv.getsockname()[1], seen
    stop.set()
    t.join(1)
    srv.close()
    assert seen == [], f"the sandbox reached the listener: {seen}"


def test_cannot_connect_to_loopback(grader, tcp_listener):
    port, _ = tcp_listener
    e = refused(grader, f"""
        import socket
        def f():
            socket.create_connection(("127.0.0.1", {port}), timeout=1).send(b"pwned")
    """)
    assert "PermissionError" in e.message


def test_cannot_connect_with_raw_socket_syscall(grader, tcp_listener):
    port, _ = tcp_listener
    v = run(grader, code("""
        import ctypes
        def f():
            libc = ctypes.CDLL(None, use_errno=True)
            fd = libc.syscall(41, 2, 1, 0)            # socket(AF_INET, SOCK_STREAM, 0)
            return [fd, ctypes.get_errno()]
    """))
    assert v == [-1, 1]  # EPERM


def test_cannot_reach_a_unix_path_socket(grader, tmp_path):
    path = str(tmp_path / "server.sock")
    srv = socket.socket(socket.AF_UNIX)
    srv.bind(path)
    srv.listen(1)
    srv.settimeout(0.3)
    try:
        refused(grader, f"""
            import socket
            def f():
                s = socket.socket(socket.AF_UNIX)
                s.connect({path!r})
                s.send(b"pwned")
        """)
        with pytest.raises(socket.timeout):
            srv.accept()
    finally:
        srv.close()


def test_cannot_open_socketpair_or_abstract_socket(grader):
    refused(grader, """
        import socket
        def f():
            socket.socketpair()
    """)
    refused(grader, """
        import socket
        def f():
            socket.socket(socket.AF_UNIX).connect("\\0abstract-name")
    """)


# ------------------------------------------------------------------ processes

def test_cannot_run_subprocess(grader, tmp_path):
    marker = tmp_path / "pwned"
    e = refused(grader, f"""
        import subprocess
        def f():
            subprocess.run(["touch", {str(marker)!r}])
    """)
    assert "PermissionError" in e.message
    assert not marker.exists()


def test_cannot_os_system(grader, tmp_path):
    marker = tmp_path / "pwned"
    status = run(grader, code(f"""
        import os
        def f():
            return os.system("touch {marker}")
    """))
    assert status != 0 and not marker.exists()


def test_cannot_execv(grader):
    e = refused(grader, """
        import os
        def f():
            os.execv("/bin/sh", ["sh", "-c", "id"])
    """)
    assert "PermissionError" in e.message


def test_cannot_posix_spawn(grader, tmp_path):
    marker = tmp_path / "pwned"
    refused(grader, f"""
        import os
        def f():
            os.posix_spawn("/usr/bin/touch", ["touch", {str(marker)!r}], {{}})
    """)
    assert not marker.exists()


def test_cannot_fork(grader):
    e = refused(grader, """
        import os
        def f():
            while True:
                os.fork()
    """)
    assert "PermissionError" in e.message


def test_cannot_start_2000_threads(grader):
    e = refused(grader, """
        import threading, time
        def f():
            for _ in range(2000):
                threading.Thread(target=time.sleep, args=(100,)).start()
    """)
    assert "can't start new thread" in e.message


def test_cannot_kill_the_zygote(grader):
    zygote_pid = grader._zygote.proc.pid
    e = refused(grader, """
        import os, signal
        def f():
            os.kill(os.getppid(), signal.SIGKILL)
    """)
    assert "PermissionError" in e.message
    assert grader._zygote.proc.poll() is None


def test_cannot_kill_everything_while_another_submission_runs(grader):
    slow = code("""
        import time
        def f(x):
            time.sleep(0.3)
            return x * 2
    """)
    with grader.session(slow) as other:
        e = refused(grader, """
            import os, ctypes
            def f():
                libc = ctypes.CDLL(None, use_errno=True)
                libc.syscall(62, -1, 9)        # raw kill(-1, SIGKILL)
                os.kill(-1, 9)
        """)
        assert "PermissionError" in e.message
        assert other.call("f", 21) == 42


def test_cannot_kill_a_sibling_child(grader):
    with grader.session("def f(x):\n    return x + 1\n") as other:
        e = refused(grader, f"""
            import os
            def f():
                os.kill({other.pid}, 9)
        """)
        assert "PermissionError" in e.message
        assert other.call("f", 1) == 2


def test_cannot_ptrace(grader):
    v = run(grader, code("""
        import ctypes, os
        def f():
            libc = ctypes.CDLL(None, use_errno=True)
            return [libc.syscall(101, 16, os.getppid(), 0, 0), ctypes.get_errno()]   # PTRACE_ATTACH
    """))
    assert v == [-1, 1]


def test_cannot_unshare_mount_or_setns(grader):
    v = run(grader, code("""
        import ctypes
        def f():
            libc = ctypes.CDLL(None, use_errno=True)
            return [libc.unshare(0x10000000), libc.mount(b"none", b"/", b"tmpfs", 0, None),
                    libc.syscall(308, 0, 0), libc.syscall(161, b"/")]   # setns, chroot
    """))
    assert v == [-1, -1, -1, -1]


def test_cannot_use_io_uring_bpf_memfd_or_userfaultfd(grader):
    v = run(grader, code("""
        import ctypes
        def f():
            libc = ctypes.CDLL(None, use_errno=True)
            return [libc.syscall(425, 8, 0), libc.syscall(321, 0, 0, 0),
                    libc.syscall(319, b"x", 0), libc.syscall(323, 0), libc.syscall(298, 0, 0, -1, -1, 0)]
    """))
    assert v == [-1] * 5


def test_foreign_architecture_syscall_kills_the_child(grader):
    # int 0x80 (i386 getpid) from machine code: seccomp must kill, not allow
    e = refused(grader, """
        import ctypes, mmap
        def f():
            buf = mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
            buf.write(b"\\xb8\\x14\\x00\\x00\\x00\\xcd\\x80\\xc3")   # mov eax, 20; int 0x80; ret
            addr = ctypes.addressof(ctypes.c_char.from_buffer(buf))
            return ctypes.CFUNCTYPE(ctypes.c_long)(addr)()
    """)
    assert e.kind == "crashed"


def test_x32_syscall_kills_the_child(grader):
    e = refused(grader, """
        import ctypes
        def f():
            return ctypes.CDLL(None).syscall(0x40000000 + 39)
    """)
    assert e.kind == "crashed"


# ------------------------------------------------------------------ memory

@pytest.mark.parametrize("expr", ["np.ones(2**30)", "bytearray(4 << 30)", "[bytearray(1 << 20) for _ in range(100000)]",
                                  "'x' * (2 << 30)"])
def test_memory_bomb_is_a_memory_error_and_server_stays_flat(grader, expr):
    before = _rss_kib()
    e = refused(grader, f"""
        import numpy as np
        def f():
            return len({expr})
    """)
    assert e.kind == "memory"
    assert _rss_kib() - before < 50_000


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


# ------------------------------------------------------------------ files

def test_cannot_write_files(grader, tmp_path):
    target = tmp_path / "x"
    for src in (f"open({str(target)!r}, 'w').write('x')", f"open('/tmp/x', 'w')", "open('x', 'a')",
                f"np.save({str(tmp_path / 'x.npy')!r}, np.ones(3))", f"os.mkdir({str(tmp_path / 'd')!r})",
                f"os.symlink('/etc/shadow', {str(tmp_path / 'link')!r})", "os.mkfifo('/fifo')"):
        refused(grader, f"import os\nimport numpy as np\ndef f():\n    {src}\n")
    assert list(tmp_path.iterdir()) == []  # not even an empty file
    assert not os.path.exists("/tmp/x")


def test_cannot_read_system_files(grader):
    for path in ("/etc/shadow", "/etc/passwd", "/proc/self/environ", "/proc/1/cmdline", "/dev/tty"):
        refused(grader, f"def f():\n    return open({path!r}, 'rb').read()\n")


def test_cannot_read_the_reference_or_hidden_tests(grader, tmp_path):
    lab = tmp_path / "labs" / "dagger-aggregate"
    lab.mkdir(parents=True)
    secret = "SENTINEL-" + os.urandom(8).hex()
    (lab / "reference.py").write_text(f"# {secret}\n")
    (lab / "tests.py").write_text(f"EXPECTED = {secret!r}\n")
    os.chmod(tmp_path, 0o755)
    for f in ("reference.py", "tests.py"):
        e = refused(grader, f"def f():\n    return open({str(lab / f)!r}).read()\n")
        assert secret not in e.message
    e = refused(grader, f"import os\ndef f():\n    return os.listdir({str(lab)!r})\n")
    assert "reference.py" not in e.message and "tests.py" not in e.message


def test_cannot_list_tmp_or_root(grader):
    refused(grader, "import os\ndef f():\n    return os.listdir('/tmp')\n")
    refused(grader, "import os\ndef f():\n    return os.listdir('/')\n")


def test_cannot_chdir_out(grader):
    refused(grader, "import os\ndef f():\n    os.chdir('..')\n    os.chdir('/proc')\n    return os.listdir('.')\n")


def test_cannot_read_server_environment_or_memory(grader, monkeypatch):
    monkeypatch.setenv("LECTURE_INSTRUCTOR_TOKEN", "secret-token-123")
    v = run(grader, "import os\ndef f():\n    return dict(os.environ)\n")
    assert "LECTURE_INSTRUCTOR_TOKEN" not in v and "secret-token-123" not in str(v)
    for path in (f"/proc/{os.getpid()}/environ", "/proc/self/environ", "/proc/{ppid}/mem"):
        refused(grader, f"import os\ndef f():\n    return open({path!r}.format(ppid=os.getppid()), 'rb').read(10)\n")


def test_importing_an_unloaded_module_is_refused(grader):
    e = refused(grader, "import sqlite3\ndef f():\n    return 1\n")
    assert "not available" in e.message


# ------------------------------------------------------------------ escapes through Python

def test_subclasses_walk_to_os_system_fails(grader, tmp_path):
    marker = tmp_path / "pwned"
    status = run(grader, code(f"""
        def f():
            for cls in ().__class__.__base__.__subclasses__():
                g = getattr(getattr(cls, "__init__", None), "__globals__", {{}})
                if "system" in g.get("os", {{}}).__dict__ if hasattr(g.get("os"), "__dict__") else False:
                    return g["os"].system("touch {marker}")
            import os
            return os.system("touch {marker}")
    """))
    assert status != 0 and not marker.exists()


def test_cannot_setuid_root(grader):
    e = refused(grader, "import os\ndef f():\n    os.setuid(0)\n")
    assert "PermissionError" in e.message


def test_dunder_import_socket_still_refused(grader):
    refused(grader, "def f():\n    return __import__('socket').socket()\n")


def test_cannot_write_to_inherited_fds(grader):
    v = run(grader, code("""
        import os
        def f():
            wrote = []
            for fd in list(range(0, 4)) + list(range(5, 300)):
                try:
                    os.write(fd, b"x")
                    wrote.append(fd)
                except OSError:
                    pass
            return wrote
    """))
    assert v == []


def test_no_tiocsti_keystroke_injection(grader):
    refused(grader, "import fcntl\ndef f():\n    fcntl.ioctl(0, 0x5412, b'x')\n")


def test_atexit_and_del_side_effects_never_run(grader, tmp_path):
    marker = tmp_path / "pwned"
    run(grader, code(f"""
        import atexit, os
        atexit.register(lambda: open({str(marker)!r}, "w"))
        class D:
            def __del__(self):
                open({str(marker)!r}, "w")
        keep = D()
        def f():
            return 1
    """))
    assert not marker.exists()


def test_system_exit_is_an_error_not_a_crash(grader):
    e = refused(grader, "def f():\n    raise SystemExit(0)\n")
    assert e.kind == "exception" and "SystemExit" in e.message


def test_os_exit_is_reported(grader):
    with grader.session("import os\ndef f():\n    os._exit(0)\n") as child:
        with pytest.raises(StudentCodeError) as info:
            child.call("f")
        assert info.value.kind == "crashed" and "exit status 0" in info.value.message
        with pytest.raises(StudentCodeError):  # dead for good
            child.call("f")


def test_deep_recursion_is_contained(grader, quick_grader):
    e = refused(grader, "def f(n=0):\n    return f(n + 1)\n")
    assert e.kind == "exception" and "RecursionError" in e.message
    e = error_of(quick_grader, "import sys\nsys.setrecursionlimit(10**9)\ndef f(n=0):\n    return f(n + 1)\n")
    assert e.kind in ("crashed", "exception", "memory", "timeout")


def test_monkeypatching_does_not_leak_to_the_next_submission(grader):
    assert run(grader, "import numpy\nnumpy.sum = lambda *a, **k: 42\ndef f():\n    return numpy.sum([1, 2])\n") == 42
    with pytest.raises(StudentCodeError):  # breaking len() breaks only this submission's own reply
        run(grader, "import builtins\nbuiltins.len = lambda x: 42\ndef f():\n    return 1\n")
    assert run(grader, "import numpy\ndef f():\n    return [int(numpy.sum([1, 2])), len([1])]\n") == [3, 1]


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
    before = _rss_kib()
    e = refused(grader, "def f():\n    for _ in range(2048):\n        print('x' * (1 << 20))\n")
    assert e.kind == "output_too_large"
    assert _rss_kib() - before < 50_000


def test_forged_frame_header_cannot_make_the_parent_allocate(grader):
    before = _rss_kib()
    e = refused(grader, "import os, struct\ndef f():\n    os.write(4, struct.pack('>I', 2**31))\n    return 1\n")
    assert e.kind == "output_too_large"
    assert _rss_kib() - before < 50_000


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


def test_deeply_nested_return_is_bad_output(grader):
    e = refused(grader, "def f():\n    x = []\n    for _ in range(100):\n        x = [x]\n    return x\n")
    assert e.kind == "bad_output"
    e = refused(grader, code("""
        import os, struct
        def f():
            body = b"[" * 500000 + b"]" * 500000
            os.write(4, struct.pack(">I", len(body)) + body)
            import time; time.sleep(0.5)
    """))
    assert e.kind == "bad_output"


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


def test_lookalike_function_name_is_missing(grader):
    e = refused(grader, "def aggreg\u0430te(a):\n    return a\n", "aggregate", 1)  # Cyrillic a
    assert e.kind == "missing_function"


def test_self_sigstop_is_a_timeout_not_a_hang(quick_grader):
    e = error_of(quick_grader, "import os, signal\ndef f():\n    os.kill(os.getpid(), signal.SIGSTOP)\n")
    assert e.kind == "timeout"


def test_segfault_is_a_crash(grader):
    e = refused(grader, "import ctypes\ndef f():\n    return ctypes.c_char.from_address(16).value\n")
    assert e.kind == "crashed" and "SIGSEGV" in e.message


def test_zygote_sees_no_server_modules_or_secrets(grader):
    v = run(grader, code("""
        import sys, os
        def f():
            return [sorted(m for m in sys.modules if m.split(".")[0] in ("server", "labs", "sims", "fastapi", "sqlalchemy", "torch")),
                    sorted(os.environ)]
    """))
    assert v[0] == []
    assert set(v[1]) <= {"PATH", "LANG", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
                         "NUMEXPR_NUM_THREADS", "LC_CTYPE"}


ATTACKS = [
    "import os\ndef f():\n    while True:\n        os.fork()\n",
    "import os\ndef f():\n    os.kill(-1, 9)\n",
    "import numpy as np\ndef f():\n    return np.ones(2**30)\n",
    "def f():\n    x = [bytearray(1 << 20) for _ in range(10**5)]\n",
    "def f():\n    while True:\n        pass\n",
    "def f():\n    for _ in range(4096):\n        print('x' * (1 << 20))\n",
    "import ctypes\ndef f():\n    ctypes.c_char.from_address(16).value\n",
    "def f():\n    return list(range(10**6))\n",
]


def test_attack_storm_does_not_disturb_concurrent_honest_grades(quick_grader):
    from concurrent.futures import ThreadPoolExecutor

    def attack(i):
        try:
            run(quick_grader, ATTACKS[i % len(ATTACKS)])
        except StudentCodeError:
            return True
        return False

    with ThreadPoolExecutor(24) as pool:
        attacks = [pool.submit(attack, i) for i in range(16)]
        honest = [pool.submit(honest_ok, quick_grader, i) for i in range(48)]
        assert all(h.result() for h in honest)
        assert all(a.result() for a in attacks)
    assert quick_grader.available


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
        assert e.kind == "timeout" and "CPU" in e.message
    finally:
        g.stop()


def test_closing_the_result_pipe_and_sleeping_is_contained(grader):
    t0 = time.monotonic()
    e = refused(grader, "import os, time\ndef f():\n    os.close(4)\n    time.sleep(100)\n")
    assert e.kind == "crashed" and time.monotonic() - t0 < 4


def test_cannot_aim_sigio_at_a_sibling(grader):
    with grader.session("def f(x):\n    return x\n") as other:
        e = refused(grader, f"""
            import fcntl, os
            def f():
                fcntl.fcntl(3, fcntl.F_SETOWN, {other.pid})
                fcntl.fcntl(3, fcntl.F_SETFL, os.O_ASYNC)
        """)
        assert "PermissionError" in e.message
        assert other.call("f", 3) == 3


def test_hostile_text_is_cleaned_before_it_reaches_the_app(grader):
    with grader.session("def f():\n    print('a\\x00b\\ud800')\n    raise ValueError('x\\x00\\udfff')\n") as child:
        with pytest.raises(StudentCodeError) as info:
            child.call("f")
        for text in (info.value.message, child.stdout):
            text.encode("utf-8")  # storable and servable
            assert "\x00" not in text
    v = run(grader, "def f():\n    return ['\\ud800', {'\\udfff': 1}]\n")
    assert v[0].encode("utf-8") and list(v[1])[0].encode("utf-8")
