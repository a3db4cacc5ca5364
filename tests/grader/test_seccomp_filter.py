"""The seccomp program, run on a small classic-BPF interpreter: every system call number and
the argument checks get the verdict the tables in ``server.grader.seccomp`` promise, whatever
shape (search tree, shared returns) the program is laid out in. The kernel's own refusals are
in the hostile suite; this checks the program itself, call by call."""

import errno
import platform
import struct

import pytest

from server.grader import seccomp as sc

pytestmark = pytest.mark.skipif(platform.machine() != "x86_64", reason="the table is x86-64's")

RESULT_FD, PID = 4, 4242
ALLOW, EPERM, KILL = sc.RET_ALLOW, sc.RET_ERRNO | errno.EPERM, sc.RET_KILL_PROCESS
ENOSYS = sc.RET_ERRNO | errno.ENOSYS


def run(prog, nr, args=(0,) * 6, arch=sc.AUDIT_ARCH_X86_64):
    """Classic BPF over struct seccomp_data {nr, arch, ip, args[6]} (little-endian)."""
    data = struct.pack("<IIQ6Q", nr & 0xFFFFFFFF, arch, 0, *(list(args) + [0] * 6)[:6])
    acc, pc, steps = 0, 0, 0
    while True:
        code, jt, jf, k = prog[pc]
        steps += 1
        assert steps <= len(prog), "a loop"
        if code == sc.LD_W_ABS:
            acc = struct.unpack_from("<I", data, k)[0]
        elif code == sc.RET_K:
            return k
        elif code == sc.JA_K:
            pc += k
        elif code in (sc.JEQ_K, sc.JGE_K, sc.JSET_K):
            hit = {sc.JEQ_K: acc == k, sc.JGE_K: acc >= k, sc.JSET_K: bool(acc & k)}[code]
            pc += jt if hit else jf
        else:
            raise AssertionError(f"unexpected opcode {code:#x}")
        pc += 1
        assert 0 <= pc < len(prog), "jumped out of the program"


@pytest.fixture(scope="module")
def prog():
    return sc.build_filter(RESULT_FD, PID)


def test_fits_and_is_judged_quickly(prog):
    assert len(prog) <= 4096  # BPF_MAXINSNS
    # the kernel walks the program for every call number when it installs it (its cache of
    # always-allowed calls): a search, not a list of a hundred compares
    for nr in range(512):
        assert _steps_to_verdict(prog, nr) <= 40, nr


def _steps_to_verdict(prog, nr):
    """Instructions run before the verdict or the first argument load (where the kernel's
    walk stops)."""
    pc, acc, steps = 0, 0, 0
    while True:
        code, jt, jf, k = prog[pc]
        steps += 1
        if code == sc.RET_K or (code == sc.LD_W_ABS and k not in (sc.OFF_NR, sc.OFF_ARCH)):
            return steps
        if code == sc.LD_W_ABS:
            acc = nr if k == sc.OFF_NR else sc.AUDIT_ARCH_X86_64
        elif code == sc.JA_K:
            pc += k
        else:
            hit = {sc.JEQ_K: acc == k, sc.JGE_K: acc >= k, sc.JSET_K: bool(acc & k)}[code]
            pc += jt if hit else jf
        pc += 1


def test_every_call_number_gets_its_verdict(prog):
    checked = set(sc.NR.values()) | set(sc.SELF_ONLY.values()) | {sc.FUTEX, sc.GETPRIORITY}
    for nr in range(1024):
        verdict = run(prog, nr, (RESULT_FD, 0, 0, 0, 0, 0))
        if nr in sc.ALLOW.values():
            assert verdict == ALLOW, nr
        elif nr in sc.ENOSYS_CALLS.values():
            assert verdict == ENOSYS, nr
        elif nr not in checked:
            assert verdict == EPERM, nr


@pytest.mark.parametrize("nr", [41, 56, 57, 58, 59, 101, 165, 166, 155, 272, 308, 322, 425, 434, 444])
def test_sockets_processes_tracing_and_namespaces_are_refused(prog, nr):
    # socket clone fork vfork execve ptrace mount umount2 pivot_root unshare setns execveat
    # io_uring_setup pidfd_open landlock_create_ruleset
    assert run(prog, nr) == EPERM


def test_other_architectures_and_x32_are_killed(prog):
    assert run(prog, 20, arch=0x40000003) == KILL  # i386
    assert run(prog, 0 | sc.X32_SYSCALL_BIT) == KILL
    assert run(prog, -1) == KILL


def test_writes_only_to_the_result_pipe(prog):
    for nr in (sc.NR["write"], sc.NR["writev"]):
        assert run(prog, nr, (RESULT_FD,)) == ALLOW
        for fd in (0, 1, 2, 3, 5, RESULT_FD + (1 << 32)):
            assert run(prog, nr, (fd,)) == EPERM, (nr, fd)


def test_files_open_read_only(prog):
    for nr, i in ((sc.NR["open"], 1), (sc.NR["openat"], 2)):
        args = [0] * 6
        assert run(prog, nr, args) == ALLOW
        for flag in (0o1, 0o2, 0o100, 0o1000, 0o2000, 0o20000000):
            args[i] = flag
            assert run(prog, nr, args) == EPERM, (nr, flag)


def test_ioctl_and_fcntl_only_the_listed_commands(prog):
    for nr, allowed in ((sc.NR["ioctl"], sc.IOCTL_ALLOWED), (sc.NR["fcntl"], sc.FCNTL_ALLOWED)):
        for cmd in allowed:
            assert run(prog, nr, (0, cmd)) == ALLOW
        for cmd in (0x5412, 0x541C, 8, 1024, 1031):  # TIOCSTI TIOCLINUX F_SETOWN F_SETLEASE F_SETPIPE_SZ
            if cmd not in allowed:
                assert run(prog, nr, (0, cmd)) == EPERM, (nr, cmd)


def test_signals_and_process_queries_on_oneself_only(prog):
    for nr in (sc.NR["kill"], sc.NR["tgkill"]):
        assert run(prog, nr, (PID, 9)) == ALLOW
        for pid in (0, 1, PID + 1, -1 & 0xFFFFFFFFFFFFFFFF):
            assert run(prog, nr, (pid, 9)) == EPERM
    for nr in sc.SELF_ONLY.values():
        assert run(prog, nr, (0,)) == ALLOW and run(prog, nr, (PID,)) == ALLOW
        assert run(prog, nr, (1,)) == EPERM and run(prog, nr, (PID | (1 << 32),)) == EPERM
    assert run(prog, sc.GETPRIORITY, (0, PID)) == ALLOW
    assert run(prog, sc.GETPRIORITY, (0, 1)) == EPERM


def test_limits_read_only_and_private_futexes(prog):
    assert run(prog, sc.NR["prlimit64"], (0, 7, 0, 1234)) == ALLOW
    assert run(prog, sc.NR["prlimit64"], (0, 7, 1234, 0)) == EPERM
    assert run(prog, sc.NR["prlimit64"], (1, 7, 0, 1234)) == EPERM
    assert run(prog, sc.FUTEX, (0, 0 | sc.FUTEX_PRIVATE_FLAG)) == ALLOW
    assert run(prog, sc.FUTEX, (0, 0)) == EPERM
