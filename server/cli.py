"""``lecture`` — serve the lecture, grade a lab file, or train the sims' models."""
from __future__ import annotations

import argparse
import logging
import os
import re
import sys
from pathlib import Path

# Small matrices, many sessions: BLAS threads only contend with each other on a 2-core host
# (and the grader's zygote must be single-threaded). Set before numpy is first imported.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")


#: connections + requests in progress before new requests get 503, and the idle timeout of a
#: kept-alive connection: a few hundred students each with a sim stream fit well inside
MAX_CONNECTIONS = 2000
KEEP_ALIVE_SECONDS = 5
#: how long SIGTERM waits for requests in flight (a queued grade: its wait plus its run)
DRAIN_SECONDS = 30
#: the descriptors the server asks for at start-up (soft limit, up to the hard one), so
#: MAX_CONNECTIONS sockets cannot exhaust the descriptors the database and grader need
OPEN_FILES = 8192


class _RedactTokens(logging.Filter):
    """Keeps the value of a ``token=`` query parameter (the sim sockets') out of the access log."""

    _pattern = re.compile(r"([?&]token=)[^&\s]*")

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple):
            record.args = tuple(self._pattern.sub(r"\1***", a) if isinstance(a, str) else a
                                for a in record.args)
        elif isinstance(record.msg, str):
            record.msg = self._pattern.sub(r"\1***", record.msg)
        return True


class _QuietSockets(logging.Filter):
    """Drops the two lines each WebSocket's opening writes to ``uvicorn.error`` (uvicorn's
    ``"WebSocket …" [accepted]`` and websockets' ``connection open``): access-log lines, kept
    out with the access log (``--no-access-log``, the default with ``--class-mode``)."""

    _lines = frozenset(['%s - "WebSocket %s" [accepted]', "connection open"])

    def filter(self, record: logging.LogRecord) -> bool:
        return record.msg not in self._lines


def _raise_open_files(wanted: int = OPEN_FILES) -> int:
    import resource
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = wanted if hard == resource.RLIM_INFINITY else min(wanted, hard)
    if soft != resource.RLIM_INFINITY and soft < target:
        resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
        return target
    return soft


#: how the sockets are served (the sessions benchmark serves the same way): frames are small
#: JSON texts sent 30 times a second, for which per-message compression costs more CPU than
#: the bytes it saves
WEBSOCKET_OPTIONS: dict = {"ws_max_size": 1024 * 1024, "ws_per_message_deflate": False}


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    from .app import create_app
    from .settings import Settings

    if args.dev_grader:
        logging.getLogger("lecture").warning(
            "!!! --dev-grader: student code may run WITHOUT the full sandbox. Never use this "
            "for a class. !!!")
    if args.grading == "queue" and not (args.database_url or "").startswith("postgresql"):
        raise SystemExit("lecture: --grading queue needs the database every process shares: "
                         "add --database-url postgresql+psycopg://user@host/dbname")
    settings = Settings(data_dir=Path(args.data_dir), class_mode=args.class_mode,
                        viser=not args.no_viser, dev_grader=args.dev_grader,
                        train_on_startup=not args.no_train, grading=args.grading,
                        database_url=_database_url(args.database_url), node=args.node,
                        forwarded_allow_ips=args.forwarded_allow_ips or None, freeze_heap=True)
    print(f"Lecture at http://{args.host}:{args.port}/  (API docs at /docs)", flush=True)
    _raise_open_files()
    for name in ("uvicorn.access", "uvicorn.error"):
        logging.getLogger(name).addFilter(_RedactTokens())
    access_log = args.access_log if args.access_log is not None else not args.class_mode
    if not access_log:
        logging.getLogger("uvicorn.error").addFilter(_QuietSockets())
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level="info",
                access_log=access_log,
                **WEBSOCKET_OPTIONS, limit_concurrency=MAX_CONNECTIONS,
                timeout_keep_alive=KEEP_ALIVE_SECONDS, h11_max_incomplete_event_size=16 * 1024,
                # X-Forwarded-For names the client only when a trusted proxy sent it
                proxy_headers=settings.forwarded_allow_ips is not None,
                forwarded_allow_ips=settings.forwarded_allow_ips,
                # on SIGTERM: stop accepting, let in-flight grades finish and be stored, then exit
                timeout_graceful_shutdown=DRAIN_SECONDS)
    return 0


def _database_url(url: str | None) -> str | None:
    if url is None:
        return None
    from .db import check_url
    try:
        return check_url(url)
    except ValueError as e:
        raise SystemExit(f"lecture: --database-url: {e}") from None


def _grade_worker(args: argparse.Namespace) -> int:
    from .queue.worker import run
    if args.dev_grader:
        logging.getLogger("lecture").warning(
            "!!! --dev-grader: student code may run WITHOUT the full sandbox. !!!")
    url = _database_url(args.database_url)
    assert url is not None  # argparse requires --database-url for grade-worker
    return run(url, threads=args.jobs, name=args.name,
               dev_grader=args.dev_grader)


def _train(args: argparse.Namespace) -> int:
    import sims
    from sims.cache import ModelCache

    from .training import default_jobs, train_all

    ids = args.sims or list(sims.SIMS)
    unknown = [s for s in ids if s not in sims.SIMS]
    if unknown:
        print(f"unknown sim(s): {', '.join(unknown)}; known: {', '.join(sims.SIMS)}", file=sys.stderr)
        return 2
    jobs = default_jobs() if args.jobs is None else args.jobs
    if jobs < 1:
        print("--jobs must be at least 1", file=sys.stderr)
        return 2
    cache = ModelCache(Path(args.data_dir) / "models")
    if args.force:
        for path in cache.root.glob("*.pt"):
            if path.name.split("-")[0] in ids:
                path.unlink()
    took = train_all(ids, cache.root, jobs)
    print(f"trained {len(ids)} sim(s) in {took:.1f} s", flush=True)
    return 0


def _grade(args: argparse.Namespace) -> int:
    from .labs.cli import grade_file
    return grade_file(args.lab_id, args.file, args.format)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lecture", description=__doc__)
    sub = parser.add_subparsers(dest="cmd", required=True)

    s = sub.add_parser("serve", help="serve the lecture")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.add_argument("--data-dir", default="./lecture-data")
    s.add_argument("--no-viser", action="store_true", help="do not start the 3-D scene server")
    s.add_argument("--class-mode", action="store_true", help="require a join code or roster link")
    s.add_argument("--dev-grader", action="store_true",
                   help="DANGEROUS: grade even if sandbox layers are missing")
    s.add_argument("--no-train", action="store_true",
                   help="do not train missing models at start-up (they train on first use)")
    s.add_argument("--forwarded-allow-ips", metavar="ADDRESSES",
                   help="proxies (e.g. the load balancer: 10.0.0.5,10.0.1.0/24) whose "
                        "X-Forwarded-For names the client; default: trust no proxy")
    s.add_argument("--database-url", metavar="URL",
                   help="shared database of several processes, postgresql+psycopg://user@host/db "
                        "(default: SQLite in the data dir)")
    s.add_argument("--grading", choices=("local", "queue"), default="local",
                   help="local: grade in this process; queue: via the database, graded by "
                        "`lecture grade-worker` processes")
    s.add_argument("--node", metavar="NAME",
                   help="this process's name behind a load balancer (see docs/deploy.md)")
    s.add_argument("--access-log", action=argparse.BooleanOptionalAction, default=None,
                   help="a line per request on stdout (default: on, off with --class-mode: a "
                        "class's few hundred requests a second would spend a few percent of "
                        "the server's one core on them; errors are logged either way)")
    s.set_defaults(func=_serve)

    w = sub.add_parser("grade-worker", help="grade submissions queued in a shared database")
    w.add_argument("--database-url", metavar="URL", required=True,
                   help="the database the `lecture serve --grading queue` processes use")
    w.add_argument("--jobs", type=int, default=4,
                   help="submissions graded at once (default 4: each mostly waits on its "
                        "sandboxed child and the database)")
    w.add_argument("--name", help="this worker's name (default: worker-<host>-<pid>)")
    w.add_argument("--dev-grader", action="store_true",
                   help="DANGEROUS: grade even if sandbox layers are missing")
    w.set_defaults(func=_grade_worker)

    g = sub.add_parser("grade", help="grade a lab file through the sandbox")
    g.add_argument("lab_id")
    g.add_argument("file")
    g.add_argument("--format", choices=("text", "json", "gradescope"), default="text")
    g.set_defaults(func=_grade)

    t = sub.add_parser("train", help="train and cache the simulations' models")
    t.add_argument("sims", nargs="*", metavar="SIM_ID")
    t.add_argument("--data-dir", default="./lecture-data")
    t.add_argument("--force", action="store_true", help="retrain even if cached")
    t.add_argument("--jobs", type=int, default=None,
                   help="sims trained side by side in worker processes (default: up to 2, one per core)")
    t.set_defaults(func=_train)

    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
