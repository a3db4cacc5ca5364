"""A seccomp-BPF allow-list for the child, written out by hand (no libseccomp needed).

Default: EPERM, so an unexpected call fails as a Python ``PermissionError`` rather than a
crash. Foreign architectures (i386 via ``int 0x80``) and the x32 ABI are killed outright,
the known bypass of single-architecture filters. Only x86-64 is described; on another
architecture :func:`build_filter` raises and the layer is reported missing.
"""

from __future__ import annotations

import ctypes
import errno
import os
import platform
import struct

AUDIT_ARCH_X86_64 = 0xC000003E
X32_SYSCALL_BIT = 0x40000000

RET_KILL_PROCESS = 0x80000000
RET_ERRNO = 0x00050000
RET_ALLOW = 0x7FFF0000

# classic BPF opcodes
LD_W_ABS = 0x20
JEQ_K = 0x15
JGE_K = 0x35
JSET_K = 0x45
JA_K = 0x05
RET_K = 0x06

OFF_NR, OFF_ARCH = 0, 4


def _arg_lo(i: int) -> int:
    return 16 + 8 * i  # little-endian: the low word of args[i] comes first


def _arg_hi(i: int) -> int:
    return 16 + 8 * i + 4


# Pure allow, no argument checks: memory, time, signals on oneself, reading metadata
# (Landlock and the empty root decide what exists), identity queries. Not here: sysinfo
# (the host's load, memory and uptime), capget (another process's capabilities), the futex
# calls (private operations only, below) and the calls that name a process (self only, below).
ALLOW = {
    "read": 0, "close": 3, "stat": 4, "fstat": 5, "lstat": 6, "poll": 7, "lseek": 8,
    "mmap": 9, "mprotect": 10, "munmap": 11, "brk": 12, "rt_sigaction": 13,
    "rt_sigprocmask": 14, "rt_sigreturn": 15, "pread64": 17, "readv": 19, "access": 21,
    "select": 23, "sched_yield": 24, "mremap": 25, "madvise": 28, "dup": 32, "dup2": 33,
    "pause": 34, "nanosleep": 35, "getitimer": 36, "alarm": 37, "setitimer": 38,
    "getpid": 39, "exit": 60, "uname": 63, "getdents": 78, "getcwd": 79,
    "chdir": 80, "fchdir": 81, "readlink": 89, "gettimeofday": 96, "getrlimit": 97,
    "getrusage": 98, "times": 100, "getuid": 102, "getgid": 104,
    "geteuid": 107, "getegid": 108, "getppid": 110, "getpgrp": 111, "getgroups": 115,
    "getresuid": 118, "getresgid": 120,
    "rt_sigpending": 127, "rt_sigtimedwait": 128, "rt_sigsuspend": 130, "sigaltstack": 131,
    "sched_get_priority_max": 146, "sched_get_priority_min": 147, "gettid": 186,
    "time": 201, "getdents64": 217,
    "set_tid_address": 218, "restart_syscall": 219, "clock_gettime": 228,
    "clock_getres": 229, "clock_nanosleep": 230, "exit_group": 231, "newfstatat": 262,
    "readlinkat": 267, "faccessat": 269, "pselect6": 270, "ppoll": 271,
    "set_robust_list": 273, "dup3": 292, "preadv": 295, "getcpu": 309, "getrandom": 318,
    "preadv2": 327, "statx": 332, "rseq": 334, "close_range": 436, "faccessat2": 439,
}

# Calls whose first argument names a process: allowed on oneself only (0 or one's own pid),
# so a child cannot probe the host's processes (their groups, sessions, priorities, CPUs).
SELF_ONLY = {"getpgid": 121, "getsid": 124, "sched_getparam": 143, "sched_getscheduler": 145,
             "sched_getaffinity": 204}
GETPRIORITY = 140  # getpriority(which, who): who (args[1]) must be 0 or oneself
# futex(uaddr, op, ...) only with FUTEX_PRIVATE_FLAG in op: a shared futex on a file-backed
# page (libc's, say) would let two children signal each other. The futex2 calls (futex_wake,
# futex_wait, futex_requeue, futex_waitv) are not needed and stay refused.
FUTEX = 202
FUTEX_PRIVATE_FLAG = 128

# Answered with ENOSYS so that libc falls back to the older call (which we then judge).
ENOSYS_CALLS = {"clone3": 435, "openat2": 437}

NR = {"fcntl": 72, "write": 1, "open": 2, "ioctl": 16, "writev": 20, "kill": 62, "tgkill": 234,
      "openat": 257, "prlimit64": 302, "socket": 41, "execve": 59, "clone": 56}

O_WRITE_MASK = 0o1 | 0o2 | 0o100 | 0o1000 | 0o2000 | 0o20000000  # WRONLY RDWR CREAT TRUNC APPEND __O_TMPFILE
# F_DUPFD F_GETFD F_SETFD F_GETFL F_SETFL F_DUPFD_CLOEXEC; not F_SETOWN/F_SETSIG (SIGIO to
# another process), leases, notify or pipe resizing
FCNTL_ALLOWED = (0, 1, 2, 3, 4, 1030)
IOCTL_ALLOWED = (0x5401, 0x5451, 0x5450, 0x541B, 0x5421)  # TCGETS FIOCLEX FIONCLEX FIONREAD FIONBIO


def _ins(code: int, k: int = 0, jt: int = 0, jf: int = 0) -> tuple:
    return (code, jt, jf, k)


def _ret(value: int) -> tuple:
    return _ins(RET_K, value)


def _eperm() -> tuple:
    return _ret(RET_ERRNO | errno.EPERM)


def _arg_equals(i: int, value: int) -> list:
    """Allow iff the 64-bit args[i] == value, else EPERM (ends in a return)."""
    return [
        _ins(LD_W_ABS, _arg_hi(i)), _ins(JEQ_K, (value >> 32) & 0xFFFFFFFF, 0, 3),
        _ins(LD_W_ABS, _arg_lo(i)), _ins(JEQ_K, value & 0xFFFFFFFF, 0, 1),
        _ret(RET_ALLOW), _eperm(),
    ]


def _flags_clear(i: int, mask: int) -> list:
    return [_ins(LD_W_ABS, _arg_lo(i)), _ins(JSET_K, mask, 0, 1), _eperm(), _ret(RET_ALLOW)]


def _one_of(i: int, values: tuple) -> list:
    body = [_ins(LD_W_ABS, _arg_lo(i))]
    n = len(values)
    for j, v in enumerate(values):
        # on match jump to the ALLOW after the remaining compares and the EPERM
        body.append(_ins(JEQ_K, v, n - j, 0))
    return body + [_eperm(), _ret(RET_ALLOW)]


def _pid_is_self(i: int, self_pid: int) -> list:
    """Allow iff args[i] is 0 or self_pid (a pid_t: the high word must be 0), else EPERM."""
    return [
        _ins(LD_W_ABS, _arg_hi(i)), _ins(JEQ_K, 0, 0, 4),
        _ins(LD_W_ABS, _arg_lo(i)), _ins(JEQ_K, 0, 1, 0), _ins(JEQ_K, self_pid, 0, 1),
        _ret(RET_ALLOW), _eperm(),
    ]


def _flag_set(i: int, flag: int) -> list:
    """Allow iff the low word of args[i] has ``flag`` set, else EPERM."""
    return [_ins(LD_W_ABS, _arg_lo(i)), _ins(JSET_K, flag, 0, 1), _ret(RET_ALLOW), _eperm()]


def _prlimit_read_only() -> list:
    """prlimit64(0, resource, NULL, old): reading one's own limits only."""
    return [
        _ins(LD_W_ABS, _arg_lo(0)), _ins(JEQ_K, 0, 0, 7),
        _ins(LD_W_ABS, _arg_hi(0)), _ins(JEQ_K, 0, 0, 5),
        _ins(LD_W_ABS, _arg_lo(2)), _ins(JEQ_K, 0, 0, 3),
        _ins(LD_W_ABS, _arg_hi(2)), _ins(JEQ_K, 0, 0, 1),
        _ret(RET_ALLOW), _eperm(),
    ]


def build_filter(result_fd: int, self_pid: int) -> list:
    """The instruction list for this child (its result fd and pid are baked in)."""
    if platform.machine() not in ("x86_64", "AMD64"):
        raise OSError(errno.ENOSYS, f"no seccomp table for {platform.machine()}")
    rules: list[tuple[int, list]] = []
    for nr in ALLOW.values():
        rules.append((nr, [_ret(RET_ALLOW)]))
    for nr in ENOSYS_CALLS.values():
        rules.append((nr, [_ret(RET_ERRNO | errno.ENOSYS)]))
    rules += [
        (NR["write"], _arg_equals(0, result_fd)),
        (NR["writev"], _arg_equals(0, result_fd)),
        (NR["open"], _flags_clear(1, O_WRITE_MASK)),
        (NR["openat"], _flags_clear(2, O_WRITE_MASK)),
        (NR["ioctl"], _one_of(1, IOCTL_ALLOWED)),
        (NR["fcntl"], _one_of(1, FCNTL_ALLOWED)),  # no TIOCSTI, no TIOCLINUX, ...
        (NR["kill"], _arg_equals(0, self_pid)),
        (NR["tgkill"], _arg_equals(0, self_pid)),
        (NR["prlimit64"], _prlimit_read_only()),
        (FUTEX, _flag_set(1, FUTEX_PRIVATE_FLAG)),
        (GETPRIORITY, _pid_is_self(1, self_pid)),
    ]
    rules += [(nr, _pid_is_self(0, self_pid)) for nr in SELF_ONLY.values()]
    prog = [
        _ins(LD_W_ABS, OFF_ARCH),
        _ins(JEQ_K, AUDIT_ARCH_X86_64, 1, 0),
        _ret(RET_KILL_PROCESS),
        _ins(LD_W_ABS, OFF_NR),
        _ins(JGE_K, X32_SYSCALL_BIT, 0, 1),
        _ret(RET_KILL_PROCESS),
    ]
    rules.sort(key=lambda rule: rule[0])
    assert len({nr for nr, _ in rules}) == len(rules), "a system call listed twice"
    return prog + _search_tree(rules)


#: rules per leaf of the search tree (compared one after another)
LEAF_RULES = 8


def _search_tree(rules: list[tuple[int, list]]) -> list:
    """The rules (sorted by number, each body ending in a return) as a binary search over the
    system call number, then a short list of compares: any call is judged after about a dozen
    instructions. A straight list of compares judges as well but makes the kernel walk all of
    it for every call number when it installs the filter (its cache of always-allowed calls),
    a third of a millisecond per child here."""
    if len(rules) > LEAF_RULES:
        mid = len(rules) // 2
        low, high = _search_tree(rules[:mid]), _search_tree(rules[mid:])
        # nr >= the middle rule's number: over the jump into the low half, to the high half
        return [_ins(JGE_K, rules[mid][0], 0, 1), _ins(JA_K, len(low))] + low + high
    # plain allows first, all jumping to one shared ALLOW at the end of the leaf
    plain = [nr for nr, body in rules if body == [_ret(RET_ALLOW)]]
    checked = [(nr, body) for nr, body in rules if body != [_ret(RET_ALLOW)]]
    tail: list = []
    for nr, body in checked:
        assert len(body) < 256
        tail.append(_ins(JEQ_K, nr, 0, len(body)))
        tail += body
    tail += [_eperm(), _ret(RET_ALLOW)]
    out = []
    for i, nr in enumerate(plain):
        to_allow = len(plain) - i - 1 + len(tail) - 1
        assert to_allow < 256
        out.append(_ins(JEQ_K, nr, to_allow, 0))
    return out + tail


class _SockFprog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.c_void_p)]


PR_SET_NO_NEW_PRIVS = 38
PR_SET_SECCOMP = 22
SECCOMP_MODE_FILTER = 2
PID_PLACEHOLDER = 0x7EADBEEF  # patched with the child's pid after fork

_libc = ctypes.CDLL(None, use_errno=True)
_libc.prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_void_p, ctypes.c_ulong, ctypes.c_ulong]


def assemble(prog: list) -> bytes:
    return b"".join(struct.pack("<HBBI", *ins) for ins in prog)


def template(result_fd: int) -> bytes:
    """The assembled filter with a pid placeholder: built once in the zygote (it costs ~1 ms)."""
    return assemble(build_filter(result_fd, PID_PLACEHOLDER))


def install(raw: bytes, pid: int | None = None) -> None:
    """Load an assembled filter into this process (no_new_privs must already be set)."""
    if pid is not None:
        raw = raw.replace(struct.pack("<I", PID_PLACEHOLDER), struct.pack("<I", pid))
    buf = ctypes.create_string_buffer(raw, len(raw))
    fprog = _SockFprog(len(raw) // 8, ctypes.cast(buf, ctypes.c_void_p))
    if _libc.prctl(PR_SET_SECCOMP, SECCOMP_MODE_FILTER, ctypes.byref(fprog), 0, 0) != 0:
        e = ctypes.get_errno()
        raise OSError(e, "PR_SET_SECCOMP: " + os.strerror(e))


class Prepared:
    """An assembled filter in a ctypes buffer, made in the zygote: a child only writes its
    pid over the placeholders and loads it (no bytes, buffer or struct of its own to build)."""

    def __init__(self, raw: bytes):
        placeholder = struct.pack("<I", PID_PLACEHOLDER)
        # the k field (bytes 4-7) of each 8-byte instruction
        self.offsets = [i for i in range(4, len(raw), 8) if raw[i:i + 4] == placeholder]
        self.buffer = ctypes.create_string_buffer(raw, len(raw))
        self.fprog = _SockFprog(len(raw) // 8, ctypes.cast(self.buffer, ctypes.c_void_p))

    def install(self, pid: int) -> None:
        for offset in self.offsets:
            struct.pack_into("<I", self.buffer, offset, pid)
        if _libc.prctl(PR_SET_SECCOMP, SECCOMP_MODE_FILTER, ctypes.byref(self.fprog), 0, 0) != 0:
            e = ctypes.get_errno()
            raise OSError(e, "PR_SET_SECCOMP: " + os.strerror(e))
