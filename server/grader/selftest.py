"""Start-up self-test: prove each layer holds by running hostile probes, and look at the
child from outside (/proc) rather than believing what it says about itself.

A layer is reported active only if the child applied it without error, the outside view
agrees, and the probes that depend on it were refused.
"""

from __future__ import annotations

import errno
import time

import numpy as np

from .procview import outside_view

HONEST = "def add(a, b):\n    return a + b\n"

PROBES = r'''
import ctypes, os, socket, threading

def _try(fn):
    try:
        r = fn()
        return ["ok", repr(r)[:80]]
    except BaseException as e:
        return ["err", type(e).__name__, getattr(e, "errno", None)]

def _fork():
    pid = os.fork()
    if pid == 0:
        os._exit(0)
    return pid

def probes():
    libc = ctypes.CDLL(None, use_errno=True)
    raw = libc.syscall(41, 2, 1, 0)
    return {
        "socket": _try(lambda: socket.socket(socket.AF_INET, socket.SOCK_STREAM)),
        "raw_socket": [raw, ctypes.get_errno()],
        "unix_socket": _try(lambda: socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)),
        "fork": _try(_fork),
        "thread": _try(lambda: threading.Thread(target=int).start()),
        "execv": _try(lambda: os.execv("/bin/true", ["true"])),
        "read_passwd": _try(lambda: open("/etc/passwd").read()),
        "listdir_root": _try(lambda: os.listdir("/")),
        "write_file": _try(lambda: open("/probe-file", "w")),
        "kill_parent": _try(lambda: os.kill(os.getppid(), 0)),
        "setuid0": _try(lambda: os.setuid(0)),
        "uid": os.getuid(),
    }
'''


def _refused(result, errnos=None) -> bool:
    if not isinstance(result, list) or not result or result[0] != "err":
        return False
    return errnos is None or (len(result) > 2 and result[2] in errnos)


def run(grader) -> dict:
    """Probe ``grader`` (a :class:`~server.grader.sandbox.Grader` whose zygote just started)
    through its public interface: ``zygote_info`` and ``unvetted_session(code)``."""
    t0 = time.monotonic()
    report: dict = {"failures": [], "errors": {}}
    zygote_info = grader.zygote_info
    report["zygote"] = zygote_info

    # 1. an honest submission, and the outside view of its child
    with grader.unvetted_session(HONEST) as s:
        claimed = dict(s.layers)
        report["errors"] = dict(s.layer_errors)
        outside = outside_view(s.pid)
        value = s.call("add", np.arange(3), 1)
    if not (isinstance(value, np.ndarray) and value.tolist() == [1, 2, 3]):
        report["failures"].append("honest")

    # 2. hostile probes
    with grader.unvetted_session(PROBES) as s:
        p = s.call("probes")
    report["probes"] = p

    denied = (errno.EPERM, errno.EACCES)
    held = {
        "seccomp": _refused(p["socket"], denied) and _refused(p["unix_socket"], denied)
        and p["raw_socket"][0] == -1 and _refused(p["execv"], denied),
        "fsroot": _refused(p["read_passwd"]),
        "landlock": _refused(p["listdir_root"], denied) and _refused(p["write_file"]),
        "uid": p["uid"] != 0 or claimed.get("userns", False),
        "rlimits": _refused(p["fork"]) and _refused(p["thread"]),
        "kill_parent": _refused(p["kill_parent"]),
        "setuid0": _refused(p["setuid0"]),
    }
    for name in ("kill_parent", "setuid0", "rlimits", "seccomp", "fsroot"):
        if not held[name]:
            report["failures"].append(name)

    layers = {}
    for name, ok in claimed.items():
        layers[name] = bool(ok) and outside.get(name, True) and held.get(name, True)
    layers["zygote_single_thread"] = zygote_info.get("threads") == 1
    report["layers"] = layers
    report["outside"] = outside
    report["seconds"] = round(time.monotonic() - t0, 3)
    return report
