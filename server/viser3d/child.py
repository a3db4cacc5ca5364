"""The 3-D scene process: ``python -m server.viser3d.child --fd N --parent PID [--rate HZ]``.

Started by the app's ``ViserHub`` (spawned and exec'd, with a bare environment: it is told no
key, token or database address), it runs the Viser server and the scene pump
(``scene_server.py``) on the end ``N`` of a socket pair, and answers ``ready`` with Viser's
port once it listens. It ends when the app says ``stop``, when the pipe closes (the app
ended, however it ended) or when its parent process is no longer ``PID`` (checked every
second, in case another process holds the pipe open).
"""
from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import sys
import threading

from .hub import DEFAULT_RATE_HZ
from .link import pack, read_messages
from .scene_server import SceneServer

log = logging.getLogger("lecture.viser")


def _watch_parent(parent: int, sock: socket.socket, done: threading.Event) -> None:
    while not done.wait(1.0):
        if os.getppid() != parent:
            log.warning("the app process %d is gone: the 3-D scene process ends", parent)
            try:
                sock.shutdown(socket.SHUT_RDWR)   # ends the read loop below
            except OSError:
                pass
            return


def serve(sock: socket.socket, parent: int, rate_hz: float) -> None:
    scenes = SceneServer(rate_hz)
    scenes.start()
    done = threading.Event()
    watcher = threading.Thread(target=_watch_parent, args=(parent, sock, done),
                               name="viser-parent-watch", daemon=True)
    watcher.start()
    send_lock = threading.Lock()

    def send(msg: dict) -> None:
        with send_lock:
            sock.sendall(pack(msg))
    try:
        send({"t": "ready", "port": scenes.port, "host": scenes.host, "pid": os.getpid()})
        for msg in read_messages(sock):
            kind = msg.get("t")
            if kind == "stop":
                break
            if kind == "stats":
                send({**scenes.stats(), "n": msg.get("n")})
                continue
            try:
                scenes.apply(msg)
            except Exception:
                log.exception("a %r message for the 3-D scenes failed", kind)
    except OSError:
        pass                     # the app went away mid-send
    finally:
        done.set()
        scenes.stop()
        sock.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fd", type=int, required=True, help="this end of the app's socket pair")
    ap.add_argument("--parent", type=int, required=True, help="the app's process id")
    ap.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ,
                    help="viewer updates a second at most")
    ap.add_argument("--nice", type=int, default=0, help="how much lower to run than the app")
    args = ap.parse_args(argv)
    # Ctrl-C in a terminal reaches the whole process group; the app stops this process itself
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr,
                        format="%(asctime)s 3-D scenes %(levelname)s: %(message)s")
    if args.nice:
        os.nice(args.nice)
    sock = socket.socket(fileno=args.fd)
    if os.getppid() != args.parent:      # the app died while this process was starting
        return 1
    serve(sock, args.parent, args.rate)
    return 0


if __name__ == "__main__":
    sys.exit(main())
