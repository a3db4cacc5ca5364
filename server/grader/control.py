"""The parent's end of the zygote's control socket: start it, ask for forks, hear of exits.

One reader thread receives every message (fork replies carry the child's pidfd and pipe ends
over SCM_RIGHTS; exit notices carry the wait status and CPU time) and hands it to whoever
waits for it.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any, NamedTuple

from .limits import Limits
from .channel import EXITED, FORK, FORKED


class SandboxUnavailable(RuntimeError):
    """The sandbox cannot run code right now (layers missing, zygote down, ...)."""


class Exit:
    """Filled in by the reader thread when the zygote reports the child's wait status."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.status: int | None = None
        self.cpu: float | None = None
        self.faults: int | None = None
        """minor page faults (copy-on-write mostly): what a child's CPU mostly goes to"""


class Forked(NamedTuple):
    pid: int
    pidfd: int
    req_w: int
    resp_r: int
    exit: Exit


class ZygoteClient:
    """The parent's end of the control socket, with one reader thread."""

    def __init__(self, limits: Limits, skip_layers: tuple[str, ...] = (), zygote_uid: int | None = None):
        self.limits = limits
        parent_sock, child_sock = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        package_dir = str(Path(__file__).resolve().parent)
        from .zygote import BOOT  # not at the top: importing it pins BLAS threads in this process

        env = {"PATH": "/usr/bin:/bin", "LANG": "C.UTF-8", "OPENBLAS_NUM_THREADS": "1",
               "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1"}
        self.proc = subprocess.Popen(
            [sys.executable, "-I", "-c", BOOT, package_dir, str(child_sock.fileno()),
             json.dumps({**dataclasses.asdict(limits), "skip_layers": list(skip_layers),
                         "zygote_uid": zygote_uid})],
            pass_fds=[child_sock.fileno()], env=env, cwd="/", stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL, start_new_session=True,
        )
        child_sock.close()
        self.sock = parent_sock
        self.lock = threading.Lock()
        self.ids = itertools.count(1)
        self.pending: dict[int, list] = {}
        self.exits: dict[int, Exit] = {}
        self.closed = False
        self.death_reason: str | None = None
        self.sock.settimeout(60)
        data = self.sock.recv(65536)
        if not data:
            raise SandboxUnavailable(f"the zygote exited during start-up (code {self.proc.wait()})")
        self.info = json.loads(data)
        self.sock.settimeout(None)
        self.reader = threading.Thread(target=self._read_loop, name="grader-zygote", daemon=True)
        self.reader.start()

    def _read_loop(self) -> None:
        try:
            while True:
                data, fds, _flags, _addr = socket.recv_fds(self.sock, 65536, 4)
                if not data:
                    break
                if data[:1] == b"X" and len(data) == EXITED.size:
                    _, pid, status, cpu, faults = EXITED.unpack(data)
                    with self.lock:
                        slot = self.exits.pop(pid, None)
                    if slot is not None:
                        slot.status, slot.cpu, slot.faults = status, cpu, faults
                        slot.event.set()
                    continue
                if data[:1] == b"F" and len(data) == FORKED.size:
                    _, req_id, pid = FORKED.unpack(data)
                    msg: Any = {"op": "forked", "id": req_id, "pid": pid}
                else:
                    msg = json.loads(data)
                op = msg.get("op")
                with self.lock:
                    waiter = self.pending.pop(msg.get("id"), None)
                    if op == "forked" and len(fds) == 3:
                        slot = Exit()
                        self.exits[msg["pid"]] = slot
                        result: Any = Forked(msg["pid"], fds[0], fds[1], fds[2], slot)
                    else:
                        for fd in fds:
                            os.close(fd)
                        result = SandboxUnavailable(f"fork failed: {msg.get('error', msg)}")
                if waiter is None:
                    if isinstance(result, Forked):
                        kill_and_close(result)
                    continue
                waiter[1] = result
                waiter[0].set()
        except OSError as e:
            self.death_reason = f"zygote channel error: {e}"
        finally:
            with self.lock:
                self.closed = True
                self.death_reason = self.death_reason or "the zygote exited"
                for waiter in self.pending.values():
                    waiter[1] = SandboxUnavailable(self.death_reason)
                    waiter[0].set()
                self.pending.clear()
                for slot in self.exits.values():
                    slot.event.set()

    def fork(self, timeout: float = 10.0) -> Forked:
        event = threading.Event()
        waiter: list = [event, None]
        with self.lock:
            if self.closed:
                raise SandboxUnavailable(self.death_reason or "the zygote is not running")
            req_id = next(self.ids)
            self.pending[req_id] = waiter
            self.sock.send(FORK.pack(req_id))
        if not event.wait(timeout):
            with self.lock:
                self.pending.pop(req_id, None)
            raise SandboxUnavailable("the zygote did not answer a fork request")
        if isinstance(waiter[1], Exception):
            raise waiter[1]
        return waiter[1]

    def alive(self) -> bool:
        return not self.closed and self.proc.poll() is None

    def stop(self) -> None:
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()
        try:
            self.proc.wait(2)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        root = self.info.get("empty_root")
        if isinstance(root, str) and os.path.basename(root).startswith("grader-root-"):
            try:
                os.rmdir(root)  # the zygote may have been killed before removing it
            except OSError:
                pass


def is_running(pidfd: int) -> bool:
    """Whether the process behind ``pidfd`` has not exited (a pidfd polls readable on exit)."""
    poller = select.poll()
    poller.register(pidfd, select.POLLIN)
    return not poller.poll(0)


def kill_and_close(forked: Forked) -> None:
    try:
        signal.pidfd_send_signal(forked.pidfd, signal.SIGKILL)
    except OSError:
        pass
    for fd in (forked.pidfd, forked.req_w, forked.resp_r):
        try:
            os.close(fd)
        except OSError:
            pass
