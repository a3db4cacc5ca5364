"""The grading process: ``python -m server.labs.host_child --fd N --parent PID [...]``.

Started by the app's :class:`~server.labs.host.GradingHost` (spawned and exec'd, with a bare
environment: no token, key or database address of the app's reaches it), it owns the
sandboxed grader (its zygote forks one child per submission) and runs the labs' trusted
hidden tests — the numpy work of grading — on its own threads, at a lower priority than the
app, so none of it holds the web process's GIL. It talks to the app over the socket pair's
end ``N`` (:mod:`server.labs.hostlink`): ``grade`` in, ``done`` / ``unavailable`` /
``failed`` out, matched by ``id``, several in flight at once; ``status`` whenever the
grader's status changes. A dead zygote is replaced here, also when no submission waits.

It ignores SIGINT and SIGTERM (a terminal's Ctrl-C, or a service manager's SIGTERM to every
process, is for the app, which drains its in-flight grades through this process and then
stops it). It ends when the app says ``stop``, when the pipe closes (the app ended, however
it ended) or when its parent is no longer ``PID``.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import sys
import threading

from server.grader import Grader, Limits, SandboxUnavailable
from server.labs.hostlink import pack, read_messages
from server.labs.registry import registry
from server.labs.service import grade_in_process

log = logging.getLogger("lecture.grading")
#: how often the grader's status is compared with what the app was last told (seconds)
STATUS_EVERY = 0.2


class Host:
    def __init__(self, sock: socket.socket, grader: Grader, workers: int):
        self.sock = sock
        self.grader = grader
        self.labs = registry()
        self.done = threading.Event()
        self._send_lock = threading.Lock()
        # the grading threads take turns reading the pipe (a leader and its followers): the
        # one that reads a submission grades it, and the next idle one reads on, so no
        # submission waits for a hand-over from a reading thread to a grading one
        self._messages = read_messages(sock)
        self._read_lock = threading.Lock()
        self._told: object = None
        self._threads = [threading.Thread(target=self._work, name=f"grade-{i}", daemon=True)
                         for i in range(max(1, workers))]

    def send(self, msg: dict) -> None:
        try:
            with self._send_lock:
                self.sock.sendall(pack(msg))
        except OSError:          # the app went away: the read loop ends too
            self.done.set()

    def _status(self) -> dict:
        return {"pid": os.getpid(), "status": self.grader.status(),
                "zygote": self.grader.zygote_info}

    def tell_status(self, kind: str = "status") -> None:
        status = self._status()
        if kind != "status" or status != self._told:
            self._told = status
            self.send({"t": kind, **status})

    def _watch(self, parent: int) -> None:
        """Keep the app's view of the grader current, replace a dead zygote, and end when
        the app is gone."""
        while not self.done.wait(STATUS_EVERY):
            if os.getppid() != parent:
                log.warning("the app process %d is gone: the grading process ends", parent)
                self.stop_reading()
                return
            self.grader.restart_if_dead()
            self.tell_status()

    def stop_reading(self) -> None:
        self.done.set()
        try:
            self.sock.shutdown(socket.SHUT_RDWR)   # ends the read loop
        except OSError:
            pass

    def _work(self) -> None:
        while not self.done.is_set():
            with self._read_lock:
                msg = next(self._messages, None)
            if msg is None or msg.get("t") == "stop":    # the pipe closed, or asked to
                self.stop_reading()
                return
            if msg.get("t") == "grade":
                self.send(self._grade(msg))

    def _grade(self, msg: dict) -> dict:
        job = msg.get("id")
        lab = self.labs.get(str(msg.get("lab")))
        if lab is None:
            return {"t": "failed", "id": job, "message": f"no lab {msg.get('lab')!r} here"}
        try:
            result = grade_in_process(lab, str(msg["code"]), self.grader,
                                      str(msg["student_id"]), str(msg["submission_id"]),
                                      msg.get("seed"))
        except SandboxUnavailable as e:
            return {"t": "unavailable", "id": job, "message": str(e)}
        except Exception as e:  # noqa: BLE001 - a bug here: that submission fails, not the rest
            log.exception("grading submission %s failed", msg.get("submission_id"))
            return {"t": "failed", "id": job, "message": f"{type(e).__name__}: {e}"}
        finally:
            self.tell_status()
        return {"t": "done", "id": job, "result": result.model_dump_json().encode(),
                "status": result.status, "score": result.score, "max_score": result.max_score,
                "created_at": result.created_at.isoformat()}

    def serve(self, parent: int) -> None:
        """Grade until the app says stop or goes away."""
        self.tell_status("ready")            # the app's first message from here
        threading.Thread(target=self._watch, args=(parent,), name="grading-watch",
                         daemon=True).start()
        for t in self._threads:
            t.start()
        self.done.wait()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fd", type=int, required=True, help="this end of the app's socket pair")
    ap.add_argument("--parent", type=int, required=True, help="the app's process id")
    ap.add_argument("--workers", type=int, default=4, help="submissions graded at once")
    ap.add_argument("--limits", default="{}", help="the grader's Limits, as JSON")
    ap.add_argument("--dev-grader", action="store_true",
                    help="grade even without every sandbox layer (development only)")
    ap.add_argument("--nice", type=int, default=0, help="how much lower to run than the app")
    args = ap.parse_args(argv)
    for sig in (signal.SIGINT, signal.SIGTERM):   # for the app, which stops this process
        signal.signal(sig, signal.SIG_IGN)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr,
                        format="%(asctime)s grading %(levelname)s %(name)s: %(message)s")
    if args.nice:
        os.nice(args.nice)
    sock = socket.socket(fileno=args.fd)
    if os.getppid() != args.parent:      # the app died while this process was starting
        return 0
    grader = Grader(limits=Limits(**json.loads(args.limits)), dev_mode=args.dev_grader)
    grader.start()
    host = Host(sock, grader, args.workers)
    try:
        host.serve(args.parent)
    finally:
        host.done.set()
        grader.stop()
        sock.close()
    return 0


if __name__ == "__main__":
    code = main()
    sys.stderr.flush()
    os._exit(code)     # no interpreter teardown under daemon threads that may still grade
