"""Start-up self-test: prove each layer holds by running hostile probes, and look at the
child from outside (/proc) rather than believing what it says about itself.

A layer is reported active only if the child applied it without error, the outside view
agrees, and the probes that depend on it were refused.
"""

from __future__ import annotations

import errno
import os
import time

import numpy as np

from . import sandbox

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


def _outside_view(pid: int) -> dict:
    """What /proc says about the child, as seen by the trusted parent."""
    view: dict = {}
    try:
        st = sandbox._proc_status(pid)
        view["uid"] = st.get("Uid", "0").split()[0] != "0"
        view["seccomp"] = st.get("Seccomp") == "2"
        view["no_new_privs"] = st.get("NoNewPrivs") == "1"
        view["caps"] = st.get("CapEff") == "0000000000000000"
    except OSError:
        pass
    for ns, name in (("net", "netns"), ("user", "userns"), ("mnt", "mntns"), ("ipc", "ipcns")):
        try:
            view[name] = os.readlink(f"/proc/{pid}/ns/{ns}") != os.readlink(f"/proc/self/ns/{ns}")
        except OSError:
            pass
    try:
        view["fds"] = sorted(int(x) for x in os.listdir(f"/proc/{pid}/fd")) == [0, 1, 2, 3, 4]
    except OSError:
        pass
    try:
        with open(f"/proc/{pid}/limits") as f:
            text = f.read()
        rows = {line[:26].strip(): line[26:].split() for line in text.splitlines()[1:]}
        view["rlimits"] = (rows["Max cpu time"][:2] == rows["Max cpu time"][1:2] * 2
                           and rows["Max processes"][:2] == ["0", "0"]
                           and rows["Max file size"][:2] == ["0", "0"]
                           and rows["Max address space"][0] != "unlimited")
    except (OSError, KeyError, IndexError):
        pass
    try:
        view["setsid"] = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[3] == str(pid)
    except (OSError, IndexError):
        pass
    return view


def run(grader: "sandbox.Grader") -> dict:
    t0 = time.monotonic()
    report: dict = {"failures": [], "errors": {}}
    zygote_info = grader._zygote.info
    report["zygote"] = zygote_info

    # 1. an honest submission, and the outside view of its child
    s = sandbox.Session(grader, HONEST)
    s._vet = False
    with s:
        claimed = dict(s.layers)
        report["errors"] = dict(s.layer_errors)
        outside = _outside_view(s.pid)
        value = s.call("add", np.arange(3), 1)
    if not (isinstance(value, np.ndarray) and value.tolist() == [1, 2, 3]):
        report["failures"].append("honest")

    # 2. hostile probes
    s = sandbox.Session(grader, PROBES)
    s._vet = False
    with s:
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
