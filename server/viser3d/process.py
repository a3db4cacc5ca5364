"""Starting, talking to and stopping the 3-D scene process (``child.py``).

The process is spawned and exec'd (``subprocess``, never a fork of this threaded process) in
its own session, so a Ctrl-C in the terminal reaches only the app, which then stops it. Its
environment is bare (the interpreter's search path, the locale, one BLAS thread): no token,
key or database address of the app's reaches it. It gets one end of a socket pair; when this
process ends, however it ends, that pipe closes and the scene process ends too.
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
from dataclasses import dataclass

from ..childproc import PACKAGE_ROOT, Spawned, child_env
from .link import pack, read_messages

#: how much lower the scene process runs than the app: the 2-D streams come first
NICE = 10
#: seconds the scene process has to import Viser and report its port
START_TIMEOUT = 60.0
#: seconds a write to a scene process that reads nothing may block before it is stopped
SEND_TIMEOUT = 20.0


@dataclass
class SceneProcess(Spawned):
    """A running scene process: its ``Popen``, the pipe's two views and Viser's port."""
    popen: subprocess.Popen
    writer: socket.socket
    reader: socket.socket
    port: int
    host: str

    def send(self, data: bytes) -> bool:
        """Write ``data``; False if the process took nothing for ``SEND_TIMEOUT`` seconds or
        is gone (the monitor then notices its end)."""
        try:
            self.writer.sendall(data)
        except OSError:       # a timeout, or the pipe closed
            return False
        return True

    def wait(self, timeout: float = 5.0) -> int | None:
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            return self.popen.wait(timeout)

    def stop(self) -> None:
        """Ask it to stop, close the pipe, and wait (kill after 5 s): its port is free after."""
        self.writer.settimeout(1.0)
        self.send(pack({"t": "stop"}))
        try:
            self.writer.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.wait(5.0)
        self.close()


def spawn(rate_hz: float) -> SceneProcess:
    """Start a scene process and wait for its ``ready`` (Viser listening on 127.0.0.1)."""
    ours, theirs = socket.socketpair()
    try:
        popen = subprocess.Popen(
            [sys.executable, "-m", "server.viser3d.child", "--fd", str(theirs.fileno()),
             "--parent", str(os.getpid()), "--rate", f"{rate_hz:g}", "--nice", str(NICE)],
            pass_fds=(theirs.fileno(),), env=child_env(), cwd=PACKAGE_ROOT,
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, start_new_session=True)
    except BaseException:
        ours.close()
        raise
    finally:
        theirs.close()
    ours.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    reader = ours.dup()           # blocking reads on one view, timed writes on the other
    ours.settimeout(SEND_TIMEOUT)
    reader.settimeout(START_TIMEOUT)
    ready = next(read_messages(reader), None)
    if ready is None or ready.get("t") != "ready":
        code = popen.poll()
        popen.kill()
        popen.wait()
        ours.close()
        reader.close()
        raise RuntimeError(f"the 3-D scene process did not start (exit code {code}); "
                           "its error is in the server log")
    reader.settimeout(None)
    return SceneProcess(popen=popen, writer=ours, reader=reader, port=int(ready["port"]),
                        host=str(ready["host"]))
