"""The layers a child must have, and the trusted parent's view of a child from outside,
through /proc (never what it says)."""

from __future__ import annotations

import os

# What a child reports about itself (the self-test adds facts about the zygote).
CHILD_LAYERS = ("fds", "setsid", "netns", "mntns", "ipcns", "utsns", "fsroot", "uid", "userns", "caps", "rlimits",
                "pdeathsig", "dumpable", "no_new_privs", "landlock", "seccomp")

# Without these the grader refuses to run student code (unless dev_mode). The namespaces and
# the empty root are defence in depth: a container may forbid them, and uid + rlimits +
# Landlock + seccomp still contain everything (Landlock alone already denies every file).
REQUIRED_LAYERS = ("fds", "setsid", "uid", "rlimits", "no_new_privs", "landlock", "seccomp",
                   "zygote_single_thread")


CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def proc_status(pid: int) -> dict[str, str]:
    """``/proc/<pid>/status`` as a dict of its fields."""
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            out[key] = value.strip()
    return out


def status_fields(pid: int, names: tuple[str, ...]) -> dict[str, str]:
    """Just these fields of ``/proc/<pid>/status`` (the per-child vet: half the parent CPU of
    reading them all into a dict)."""
    with open(f"/proc/{pid}/status", "rb") as f:
        data = b"\n" + f.read()
    out = {}
    for name in names:
        start = data.find(b"\n" + name.encode() + b":")
        if start >= 0:
            start += len(name) + 2
            out[name] = data[start:data.find(b"\n", start)].strip().decode()
    return out


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU of the process ``pid`` so far (None once it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS
    except (OSError, IndexError, ValueError):
        return None


def lost_layers(pid: int, expected: dict[str, bool], claimed: dict) -> list[str]:
    """The layers that held at the self-test (``expected``) but not for the child ``pid``:
    by its own report (``claimed``) or, for the key ones, seen from outside through /proc."""
    lost = [name for name, ok in expected.items() if ok and name in CHILD_LAYERS and not claimed.get(name)]
    try:
        st = status_fields(pid, ("Seccomp", "NoNewPrivs", "Uid"))
        if expected.get("seccomp") and st.get("Seccomp") != "2":
            lost.append("seccomp(/proc)")
        if expected.get("no_new_privs") and st.get("NoNewPrivs") != "1":
            lost.append("no_new_privs(/proc)")
        if expected.get("uid") and st.get("Uid", "0").split()[0] == "0":
            lost.append("uid(/proc)")
    except OSError:
        lost.append("proc")
    return lost


def outside_view(pid: int) -> dict:
    """Which layers /proc shows for the child ``pid``, as seen by the trusted parent."""
    view: dict = {}
    try:
        st = proc_status(pid)
        view["uid"] = st.get("Uid", "0").split()[0] != "0"
        view["seccomp"] = st.get("Seccomp") == "2"
        view["no_new_privs"] = st.get("NoNewPrivs") == "1"
        view["caps"] = st.get("CapEff") == "0000000000000000"
    except OSError:
        pass
    for ns, name in (("net", "netns"), ("user", "userns"), ("mnt", "mntns"), ("ipc", "ipcns"),
                     ("uts", "utsns")):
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
        with open(f"/proc/{pid}/stat") as f:
            view["setsid"] = f.read().rsplit(")", 1)[1].split()[3] == str(pid)
    except (OSError, IndexError):
        pass
    return view
