"""Hostile submissions against the kernel boundary: network, processes, signals, raw syscalls.

Each test is one attack, named for what must not happen; an honest submission is graded in the
background throughout and must get exactly the right answer (see conftest.honest_neighbour).
"""

import socket
import threading

import pytest

from server.grader import StudentCodeError

from .helpers import code, honest_ok, refused, run

pytestmark = pytest.mark.usefixtures("honest_neighbour")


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


def test_cannot_fork_with_raw_clone_vfork_or_clone3(grader):
    v = run(grader, code("""
        import ctypes, os
        def f():
            libc = ctypes.CDLL(None, use_errno=True)
            out = []
            for nr, args in ((56, (17, 0, 0, 0, 0)), (58, ()), (57, ()), (435, (0, 0))):  # clone(SIGCHLD), vfork, fork, clone3
                r = libc.syscall(nr, *args)
                if r == 0:
                    os._exit(0)  # only reached if the call wrongly succeeded
                out.append([r, ctypes.get_errno()])
            return out
    """))
    assert v == [[-1, 1], [-1, 1], [-1, 1], [-1, 38]]  # EPERM, EPERM, EPERM, ENOSYS


def test_cannot_start_2000_threads(grader):
    e = refused(grader, """
        import threading, time
        def f():
            for _ in range(2000):
                threading.Thread(target=time.sleep, args=(100,)).start()
    """)
    assert "can't start new thread" in e.message


def test_cannot_kill_the_zygote(grader):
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


def test_segfault_is_a_crash(grader):
    e = refused(grader, "import ctypes\ndef f():\n    return ctypes.c_char.from_address(16).value\n")
    assert e.kind == "crashed" and "SIGSEGV" in e.message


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


def test_attack_storm_does_not_disturb_concurrent_honest_grades():
    from concurrent.futures import ThreadPoolExecutor

    from server.grader import Grader, Limits

    g = Grader(limits=Limits(cpu_seconds=1, wall_seconds=3))  # attackers and honest share one zygote
    g.start()

    def attack(i):
        try:
            run(g, ATTACKS[i % len(ATTACKS)])
        except StudentCodeError:
            return True
        return False

    try:
        with ThreadPoolExecutor(24) as pool:
            attacks = [pool.submit(attack, i) for i in range(16)]
            honest = [pool.submit(honest_ok, g, i) for i in range(48)]
            assert all(h.result() for h in honest)
            assert all(a.result() for a in attacks)
        assert g.available
    finally:
        g.stop()
