"""The child's confinement, applied in order right after the zygote forks it.

Each step records whether it held; the trusted parent decides whether that is enough (and
checks the important ones again from outside, through /proc). Order matters:

1. fds: keep only the request pipe (fd 3) and the result pipe (fd 4); 0-2 become /dev/null.
2. ``setsid`` (no controlling terminal: TIOCSTI needs one).
3. new net/mount/ipc/UTS namespaces (as root directly; when not root, inside a new user
   namespace). The UTS namespace gets the host name "sandbox", so the host's stays unseen.
   As root the zygote enters them once at start-up, and all children share them (see
   enter_shared_namespaces); otherwise each child unshares its own.
4. an empty root: a read-only, empty tmpfs becomes ``/`` through ``pivot_root`` in the new mount
   namespace (falling back to ``chroot`` into an empty root-owned directory). As root the
   zygote pivots once into its own such root, which its children inherit. Every module the
   child may use was imported by the zygote before the fork, so the child needs no file at
   all -- which also side-steps the Python under /root/.pyenv that nobody cannot read.
5. as root: drop to the sandbox uid/gid (capabilities go with uid 0; a child that stays uid 0
   exits at once, in every mode).
6. as root: a new user namespace, now as the unprivileged uid (pivot_root, unlike chroot,
   still allows one).
7. drop every capability held in the new user namespace.
8. rlimits (CPU soft = hard, AS relative to the current VmSize, FSIZE 0, NPROC 0, NOFILE small,
   CORE 0), parent-death signal, not dumpable, no_new_privs.
9. Landlock: every file-system right handled and none granted (read-only would still be too
   much: nothing is needed), TCP bind/connect denied, abstract sockets and signals scoped.
10. seccomp allow-list (the last step: it forbids the calls used above).
"""

from __future__ import annotations

import _signal
import ctypes
import fcntl
import os
import platform
import resource
import signal

from . import seccomp

REQ_FD, RESP_FD = 3, 4
_SIGCHLD, _SIGHUP, _SIGINT, _SIGTERM = (int(s) for s in (signal.SIGCHLD, signal.SIGHUP, signal.SIGINT,
                                                          signal.SIGTERM))
_SIG_DFL, _SIG_IGN = int(signal.SIG_DFL), int(signal.SIG_IGN)

CLONE_NEWNS = 0x00020000
CLONE_NEWUTS = 0x04000000
CLONE_NEWIPC = 0x08000000
CLONE_NEWUSER = 0x10000000
CLONE_NEWNET = 0x40000000
MS_RDONLY, MS_NOSUID, MS_NODEV, MS_NOEXEC = 1, 2, 4, 8
MS_REC, MS_PRIVATE = 0x4000, 0x40000
MNT_DETACH = 2
SYS_PIVOT_ROOT = {"x86_64": 155, "aarch64": 41}
PR_SET_PDEATHSIG, PR_SET_DUMPABLE = 1, 4

SYS_LANDLOCK_CREATE_RULESET, SYS_LANDLOCK_RESTRICT_SELF = 444, 446  # same on every arch
LANDLOCK_CREATE_RULESET_VERSION = 1

_libc = ctypes.CDLL(None, use_errno=True)
_libc.syscall.restype = ctypes.c_long
_libc.mount.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_char_p, ctypes.c_ulong, ctypes.c_void_p]
_libc.umount2.argtypes = [ctypes.c_char_p, ctypes.c_int]
_libc.prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]


def _check(ret: int, what: str) -> None:
    if ret < 0:
        e = ctypes.get_errno()
        raise OSError(e, f"{what}: {os.strerror(e)}")


def landlock_abi() -> int:
    """Landlock ABI version offered by this kernel (0 when absent or disabled)."""
    v = _libc.syscall(SYS_LANDLOCK_CREATE_RULESET, None, ctypes.c_size_t(0), LANDLOCK_CREATE_RULESET_VERSION)
    return max(int(v), 0)


def _landlock_ruleset() -> tuple[int, ctypes.Array, int]:
    """(ABI, ruleset attribute, its size): every file-system right handled and none granted,
    TCP bind/connect denied, abstract sockets and signals scoped."""
    abi = landlock_abi()
    if abi < 1:
        raise OSError(95, "Landlock is not available")
    fs = (1 << 13) - 1  # EXECUTE .. MAKE_SYM
    if abi >= 2:
        fs |= 1 << 13  # REFER
    if abi >= 3:
        fs |= 1 << 14  # TRUNCATE
    if abi >= 5:
        fs |= 1 << 15  # IOCTL_DEV
    net = 0b11 if abi >= 4 else 0  # BIND_TCP | CONNECT_TCP
    scoped = 0b11 if abi >= 6 else 0  # ABSTRACT_UNIX_SOCKET | SIGNAL
    attr = (ctypes.c_uint64 * 3)(fs, net, scoped)
    return abi, attr, 24 if abi >= 6 else (16 if abi >= 4 else 8)


def _apply_landlock() -> int:
    abi, attr, size = _PREPARED.get("landlock") or _landlock_ruleset()
    fd = _libc.syscall(SYS_LANDLOCK_CREATE_RULESET, ctypes.byref(attr), ctypes.c_size_t(size), 0)
    _check(fd, "landlock_create_ruleset")
    try:
        _check(_libc.syscall(SYS_LANDLOCK_RESTRICT_SELF, ctypes.c_int(fd), 0), "landlock_restrict_self")
    finally:
        os.close(fd)
    return abi


class _CapHeader(ctypes.Structure):
    _fields_ = [("version", ctypes.c_uint32), ("pid", ctypes.c_int)]


def _drop_capabilities() -> None:
    header, data = _PREPARED.get("caps") or _capabilities_none()
    _check(_libc.capset(ctypes.byref(header), data), "capset")


def _capabilities_none() -> tuple[_CapHeader, ctypes.Array]:
    return _CapHeader(0x20080522, 0), (ctypes.c_uint32 * 6)()  # two __user_cap_data_struct, all zero


#: what prepare() builds once in the zygote (ctypes objects, the seccomp filter): a child that
#: built them itself would write, and so copy, the pages of every object involved
_PREPARED: dict = {}
_TEMPLATE: list[bytes] = []


def _seccomp_template() -> bytes:
    if not _TEMPLATE:
        _TEMPLATE.append(seccomp.template(RESP_FD))
    return _TEMPLATE[0]


def enter_shared_namespaces(empty_root: str, skip=()) -> list[str]:
    """In the zygote, as root: one empty network, IPC and UTS namespace and one mount namespace
    whose root is an empty read-only tmpfs, for all children.

    Creating and tearing down a network namespace per child costs ~2 ms of kernel CPU; a UTS
    namespace, a tmpfs and a mount namespace per child ~0.5 ms more. Sharing them is as safe
    here: the network namespace holds no interface but a downed loopback, and a child can
    create neither sockets nor SysV/POSIX IPC objects (seccomp), nor reach another domain's
    abstract sockets (Landlock), so the children cannot use them to meet; the host's network,
    IPC, host name and files stay out of reach. The namespaces belong to the initial user
    namespace, where a child (another uid, in a user namespace of its own) holds no
    capability: it can neither rename the host nor mount, and seccomp forbids both calls
    anyway. When this fails (not root), each child unshares its own.
    """
    if os.geteuid() != 0:
        return []
    done = []
    for name, flag in (("netns", CLONE_NEWNET), ("ipcns", CLONE_NEWIPC)):
        if name not in skip and _libc.unshare(flag) == 0:
            done.append(name)
    if "utsns" not in skip and _libc.unshare(CLONE_NEWUTS) == 0 and _libc.sethostname(b"sandbox", 7) == 0:
        done.append("utsns")
    if "mntns" not in skip and "fsroot" not in skip:
        try:  # from here on the zygote itself sees no file (see open_host_files)
            _check(_libc.unshare(CLONE_NEWNS), "unshare(CLONE_NEWNS)")
            _pivot_to_empty_root(empty_root)
            done.append("mntns")
        except OSError:
            pass  # each child makes its own (in the private copy of the mounts, if any)
    return done


#: what the zygote keeps open for its children, from before its own root became empty:
#: /dev/null (their stdin, stdout and stderr) and its statm (their address-space budget)
HOST: dict = {}


def open_host_files() -> None:
    """In the zygote, before enter_shared_namespaces."""
    HOST["null_fd"] = os.open("/dev/null", os.O_RDONLY | os.O_CLOEXEC)
    HOST["statm_fd"] = os.open("/proc/self/statm", os.O_RDONLY | os.O_CLOEXEC)


def zygote_vm_size() -> int:
    """The zygote's VmSize, which is also its child's right after the fork (one address space
    copied): read by the zygote just before each fork, from its statm opened at start-up."""
    return int(os.pread(HOST["statm_fd"], 128, 0).split()[0]) * _PAGE_SIZE


def prepare() -> None:
    """Called in the zygote before any fork: everything that can be computed once."""
    try:
        _PREPARED["seccomp"] = seccomp.Prepared(_seccomp_template())
    except OSError:
        pass  # no table for this architecture: the child reports seccomp missing
    _PREPARED["caps"] = _capabilities_none()
    try:
        _PREPARED["landlock"] = _landlock_ruleset()
    except OSError:
        pass  # the child reports the layer missing


_PAGE_SIZE = os.sysconf("SC_PAGE_SIZE")


def _setup_fds(req_fd: int, resp_fd: int) -> None:
    # above 0-4 so that renumbering cannot collide
    r = fcntl.fcntl(req_fd, fcntl.F_DUPFD_CLOEXEC, 5)
    w = fcntl.fcntl(resp_fd, fcntl.F_DUPFD_CLOEXEC, 5)
    null_fd = HOST.get("null_fd")
    null = (fcntl.fcntl(null_fd, fcntl.F_DUPFD_CLOEXEC, 5) if null_fd is not None
            else os.open("/dev/null", os.O_RDONLY | os.O_CLOEXEC))
    start = 0
    for keep in sorted((r, w, null)):  # close every other inherited descriptor
        os.closerange(start, keep)
        start = keep + 1
    os.closerange(start, 1 << 20)
    for fd in (0, 1, 2):
        os.dup2(null, fd, inheritable=False)
    os.dup2(r, REQ_FD, inheritable=False)
    os.dup2(w, RESP_FD, inheritable=False)
    os.closerange(RESP_FD + 1, 1 << 20)


def _pivot_to_empty_root(empty_root: str) -> None:
    """In the new mount namespace, make an empty read-only tmpfs the root and detach the rest."""
    _check(_libc.mount(b"none", b"/", None, MS_REC | MS_PRIVATE, None), "mount(private)")
    _check(_libc.mount(b"tmpfs", empty_root.encode(), b"tmpfs",
                       MS_RDONLY | MS_NOSUID | MS_NODEV | MS_NOEXEC, b"size=4k,nr_inodes=2,mode=555"),
           "mount(tmpfs)")
    os.chdir(empty_root)
    nr = SYS_PIVOT_ROOT.get(platform.machine())
    if nr is None:
        raise OSError(38, "pivot_root number unknown here")
    _check(_libc.syscall(nr, b".", b"."), "pivot_root")
    _check(_libc.umount2(b".", MNT_DETACH), "umount2(old root)")
    os.chdir("/")


def _chroot_to_empty(empty_root: str) -> None:
    os.chroot(empty_root)
    os.chdir("/")


def apply(req_fd: int, resp_fd: int, limits: dict, empty_root: str, vm_size: int) -> tuple[dict, dict]:
    """Confine the calling (freshly forked, single-threaded) process, whose address space is
    ``vm_size`` bytes. Returns (layers, errors)."""
    layers: dict[str, bool] = {}
    errors: dict[str, str] = {}
    skip = set(limits.get("skip_layers") or ())  # tests only: simulate a host without a layer

    def step(name, fn):
        if name in skip:
            layers[name] = False
            errors[name] = "skipped (test switch)"
            return
        try:
            fn()
            layers[name] = True
        except Exception as e:  # recorded; the parent decides whether to go on
            layers[name] = False
            errors[name] = f"{type(e).__name__}: {e}"

    # through _signal, with plain numbers: signal.signal converts to and from enums, whose
    # machinery would be first touched (and its pages copied) here, in every child
    _signal.set_wakeup_fd(-1)
    for sig in (_SIGCHLD, _SIGHUP):
        _signal.signal(sig, _SIG_DFL)
    # a service manager's SIGTERM to every process is for the server, which drains in-flight
    # grades first; the parent ends a child with SIGKILL (and so does the zygote's death)
    for sig in (_SIGINT, _SIGTERM):
        _signal.signal(sig, _SIG_IGN)

    step("fds", lambda: _setup_fds(req_fd, resp_fd))
    step("setsid", os.setsid)
    root = os.geteuid() == 0

    ns_flags = {"netns": CLONE_NEWNET, "mntns": CLONE_NEWNS, "ipcns": CLONE_NEWIPC,
                "utsns": CLONE_NEWUTS}
    if not root:  # a user namespace is the ticket to the other namespaces
        step("userns", lambda: _check(_libc.unshare(CLONE_NEWUSER), "unshare(CLONE_NEWUSER)"))
    shared = set(limits.get("shared_ns") or ()) - skip
    for name, flag in ns_flags.items():
        if name in shared:
            layers[name] = True  # entered once by the zygote, inherited (checked from outside)
        elif root or layers["userns"]:
            step(name, lambda flag=flag: _check(_libc.unshare(flag), "unshare"))
        else:
            layers[name] = False
    if layers.get("utsns") and "utsns" not in shared:
        step("utsns", lambda: _check(_libc.sethostname(b"sandbox", 7), "sethostname"))
    # An empty root: pivot_root in the new mount namespace (which still allows a user
    # namespace afterwards), else a plain chroot (which forbids one).
    if "mntns" in shared:
        layers["fsroot"] = True  # the zygote's own root, pivoted once (checked by the self-test)
    elif layers["mntns"]:
        step("fsroot", lambda: _pivot_to_empty_root(empty_root))
    if not layers.get("fsroot"):
        if "fsroot" in errors:
            errors["fsroot_pivot"] = errors.pop("fsroot")
        step("fsroot", lambda: _chroot_to_empty(empty_root))
    if root:
        def drop_uid():
            os.setgroups([])
            os.setresgid(limits["sandbox_gid"], limits["sandbox_gid"], limits["sandbox_gid"])
            os.setresuid(limits["sandbox_uid"], limits["sandbox_uid"], limits["sandbox_uid"])
            if 0 in os.getresuid():
                raise OSError(1, "still uid 0")

        step("uid", drop_uid)
        if not layers["uid"]:
            os._exit(77)  # never run student code as root, whatever the mode
        step("userns", lambda: _check(_libc.unshare(CLONE_NEWUSER), "unshare(CLONE_NEWUSER)"))
    else:
        layers["uid"] = True
    step("caps", _drop_capabilities)

    def set_rlimits():
        cpu = int(limits["cpu_seconds"])
        resource.setrlimit(resource.RLIMIT_CPU, (cpu, cpu))
        space = vm_size + int(limits["memory_bytes"])
        resource.setrlimit(resource.RLIMIT_AS, (space, space))
        resource.setrlimit(resource.RLIMIT_FSIZE, (0, 0))
        resource.setrlimit(resource.RLIMIT_NPROC, (0, 0))
        resource.setrlimit(resource.RLIMIT_NOFILE, (limits["open_files"], limits["open_files"]))
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
        resource.setrlimit(resource.RLIMIT_MEMLOCK, (0, 0))
        resource.setrlimit(resource.RLIMIT_MSGQUEUE, (0, 0))

    step("rlimits", set_rlimits)
    step("pdeathsig", lambda: _check(_libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0), "prctl"))
    if os.getppid() != limits.get("zygote_pid", os.getppid()):  # the zygote died before we set it
        os._exit(75)
    step("dumpable", lambda: _check(_libc.prctl(PR_SET_DUMPABLE, 0, 0, 0, 0), "prctl"))
    step("no_new_privs", lambda: _check(_libc.prctl(seccomp.PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0), "prctl"))
    step("landlock", _apply_landlock)
    prepared = _PREPARED.get("seccomp")
    step("seccomp", lambda: prepared.install(os.getpid()) if prepared is not None
         else seccomp.install(_seccomp_template(), os.getpid()))
    return layers, errors
