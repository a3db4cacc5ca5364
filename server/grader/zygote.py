"""The zygote: a long-lived, single-threaded process that has numpy imported and forks one
child per submission.

It is started with a clean environment (no server secrets, BLAS pinned to one thread) by
``python -I -c`` that loads only this package from its directory, so the ``server`` package
(the app with its tokens and lab files) is never imported here: a child can read all of the zygote's
memory, so the zygote holds nothing but code. It never sees submissions either; a child
receives its code from the parent over its own pipe.

Control channel (see channel.py):
  parent -> zygote  FORK      request id
  zygote -> parent  {"op": "ready", "pid", "vm_size", "threads", "landlock_abi", ...}
                    FORKED    b"F", request id, pid + fds [pidfd, request write end, result read end]
                    {"op": "fork_failed", "id", "error"}
                    EXITED    b"X", pid, wait4 status, rusage CPU seconds, minor page faults
Every page the zygote writes between two forks is a copy-on-write fault while a child lives:
its loop stays small.
"""

from __future__ import annotations

import ctypes
import gc
import json
import os
import random
import select
import signal
import socket
import sys
import tempfile

from .channel import EXITED, FORK, FORKED, THREE_FDS

# Pinned before numpy is imported: otherwise OpenBLAS starts worker threads, and a forked
# copy of a multi-threaded process is not safe (and counts against NPROC).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

# Everything a submission may import is imported here, before any fork: the child has no
# file system at all (empty root, Landlock), so it cannot load anything new.
PRELOAD = [
    "numpy", "numpy.linalg", "numpy.random", "numpy.fft", "numpy.polynomial", "numpy.ma",
    "math", "cmath", "random", "statistics", "collections", "collections.abc", "itertools",
    "functools", "operator", "heapq", "bisect", "dataclasses", "typing", "fractions",
    "decimal", "json", "re", "string", "copy", "enum", "abc", "numbers", "array", "time",
    "traceback", "linecache", "io", "struct", "warnings", "contextlib", "types", "textwrap",
    "unicodedata", "datetime", "pprint", "weakref", "inspect", "keyword",
    # imported so that hostile code meets the kernel's refusal, not a missing module
    "os", "signal", "ctypes", "socket", "subprocess", "threading", "mmap", "resource",
    "select", "errno", "fcntl", "gc", "atexit", "platform", "shutil", "tempfile", "pathlib",
    "encodings.latin_1", "encodings.ascii", "encodings.utf_16", "encodings.utf_32",
    "encodings.idna", "encodings.unicode_escape", "encodings.raw_unicode_escape",
]


_libc_fork = ctypes.CDLL(None, use_errno=True).fork
_libc_fork.restype = ctypes.c_int

_RIGHTS = (socket.SOL_SOCKET, socket.SCM_RIGHTS)


def _preload() -> None:
    import importlib

    for name in PRELOAD:
        try:
            importlib.import_module(name)
        except ImportError:
            pass
    import numpy as np

    # warm lazily created state (BLAS buffers, random bit generators, ufunc caches)
    a = np.arange(16.0).reshape(4, 4)
    (a @ a).sum()
    np.linalg.norm(a)
    np.random.default_rng(0).normal(size=3)
    np.fft.fft(a[0])
    "x".encode("latin-1"), "x".encode("utf-16"), "%.3f" % 1.5
    import time as _t

    _t.localtime()


def _send(sock: socket.socket, msg: dict) -> None:
    sock.send(json.dumps(msg).encode())


def main(ctrl_fd: int, limits_json: str) -> None:
    os.chdir("/")
    limits = json.loads(limits_json)
    _preload()
    from . import child, layers

    layers.prepare()
    child.rehearse()
    # The import system's cache of directory listings (thousands of strings) is no use to a
    # child, which may import nothing new; freed in each child it would copy every page it
    # sits on. Freed here, once (later imports here, if any, rebuild what they need).
    sys.path_importer_cache.clear()
    gc.collect()
    gc.freeze()  # keep the collector away from pre-fork objects: fewer copy-on-write faults

    empty_root = tempfile.mkdtemp(prefix="grader-root-")
    os.chmod(empty_root, 0o555)
    test_uid = limits.get("zygote_uid")
    if test_uid is not None:  # tests only: behave like a grader started by an unprivileged user
        os.setgroups([])
        os.setresgid(test_uid, test_uid, test_uid)
        os.setresuid(test_uid, test_uid, test_uid)
    limits["zygote_pid"] = os.getpid()
    threads = len(os.listdir("/proc/self/task"))  # (no file is visible once the root is empty)
    layers.open_host_files()
    # to remove the empty root's directory at the end, also when it is no longer in view
    tmp_fd = os.open(os.path.dirname(empty_root), os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    limits["shared_ns"] = layers.enter_shared_namespaces(empty_root, skip=limits.get("skip_layers") or ())
    ctrl = socket.socket(fileno=ctrl_fd)

    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_r, False)
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)
    # the server's Ctrl-C, or a service manager's SIGTERM to every process, is for the server:
    # it drains in-flight grades, then closes the control socket, which ends this loop
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)

    _send(ctrl, {"op": "ready", "pid": os.getpid(), "vm_size": layers.zygote_vm_size(),
                 "threads": threads, "landlock_abi": layers.landlock_abi(),
                 "uid": os.geteuid(), "shared_ns": limits["shared_ns"], "empty_root": empty_root})
    watched: list[socket.socket | int] = [ctrl, wake_r]
    try:
        while True:
            try:
                ready = select.select(watched, [], [])[0]
            except InterruptedError:
                continue
            if wake_r in ready:
                try:
                    while os.read(wake_r, 512):
                        pass
                except BlockingIOError:
                    pass
                _reap(ctrl)
            if ctrl in ready:
                data = ctrl.recv(64)
                if not data:
                    return  # the server went away
                if len(data) == FORK.size:
                    _fork(ctrl, FORK.unpack(data)[0], limits, empty_root, child, layers)
    except (BrokenPipeError, ConnectionResetError):
        return  # the server went away while a child's exit was being reported to it
    finally:
        try:
            os.rmdir(os.path.basename(empty_root), dir_fd=tmp_fd)
        except OSError:
            pass


def _reap(ctrl: socket.socket) -> None:
    while True:
        try:
            pid, status, usage = os.wait4(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        ctrl.send(EXITED.pack(b"X", pid, status, usage.ru_utime + usage.ru_stime, usage.ru_minflt))


def _fork_process() -> int:
    """fork(2) through libc, without CPython's after-fork hooks in the child.

    ``os.fork`` runs, in every child, the interpreter's re-initialisation and the hooks that
    modules registered (threading rebuilds its bookkeeping, random reseeds): some 200 pages
    the child writes to, each a copy-on-write fault (~8 µs here) -- a tenth of a child's CPU.
    None of it is needed in a child of this single-threaded process (no other thread's locks
    or state to repair, and the thread's identity is unchanged); the one hook whose effect
    student code could observe, random's reseeding, is done by the child itself."""
    pid = _libc_fork()
    if pid < 0:
        e = ctypes.get_errno()
        raise OSError(e, os.strerror(e))
    return pid


def _fork(ctrl, req_id, limits, empty_root, child_module, layers_module) -> None:
    try:
        req_r, req_w = os.pipe()
        resp_r, resp_w = os.pipe()
    except OSError as e:
        _send(ctrl, {"op": "fork_failed", "id": req_id, "error": str(e)})
        return
    try:
        vm_size = layers_module.zygote_vm_size()
        pid = _fork_process()
    except OSError as e:
        for fd in (req_r, req_w, resp_r, resp_w):
            os.close(fd)
        _send(ctrl, {"op": "fork_failed", "id": req_id, "error": str(e)})
        return
    if pid == 0:  # the child: never return into the zygote's loop
        try:
            random.seed()  # what os.fork's hook would have done (see _fork_process)
            ctrl.detach()  # the fd is closed by layers; the object must not close a reused number
            child_module.run(req_r, resp_w, limits, empty_root, vm_size)
        finally:
            os._exit(70)
    os.close(req_r)
    os.close(resp_w)
    try:
        pidfd = os.pidfd_open(pid)  # cannot fail with ESRCH: only this loop reaps
    except OSError as e:
        os.kill(pid, signal.SIGKILL)
        os.close(req_w)
        os.close(resp_r)
        _send(ctrl, {"op": "fork_failed", "id": req_id, "error": f"pidfd_open: {e}"})
        return
    try:
        ctrl.sendmsg([FORKED.pack(b"F", req_id, pid)], [(*_RIGHTS, THREE_FDS.pack(pidfd, req_w, resp_r))])
    finally:
        for fd in (pidfd, req_w, resp_r):
            os.close(fd)


BOOT = (
    "import sys, importlib.util as u; d = sys.argv[1]; "
    "s = u.spec_from_file_location('grader', d + '/__init__.py', submodule_search_locations=[d]); "
    "m = u.module_from_spec(s); sys.modules['grader'] = m; s.loader.exec_module(m); "
    "from grader import zygote; zygote.main(int(sys.argv[2]), sys.argv[3])"
)
"""Passed to ``python -I -c``; argv: this package's directory, the control fd, limits as JSON.
The package is loaded from its directory alone, so neither ``server`` nor anything beside it
(labs, settings, tokens) is importable by name in the zygote."""

if __name__ == "__main__":  # pragma: no cover - started through BOOT
    sys.exit("start the zygote through server.grader.Grader")
