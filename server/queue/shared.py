"""What several ``lecture serve`` processes share through the database (SPEC §11), so that a
student cannot tell which process answered: rate limits, the join code, the instructor token,
the live panel and regrade progress. ``setup(app, settings)`` wires it at start-up when the
database is PostgreSQL; with SQLite (one process) nothing here runs.

Live panel: each process writes its open sim sockets to ``live_sessions`` (and a heartbeat to
``server_nodes``) once a second; the panel reads the rows of every process that beat recently.
A table, not LISTEN/NOTIFY: the panel is polled, so a table answers it directly and completely —
a process started later, or one whose notifications were missed while reconnecting, still sees
every session, and a process that died simply stops counting once its heartbeat is stale.
"""
from __future__ import annotations

import logging
import os
import socket
import threading
import time
from datetime import timedelta
from typing import Any, cast

from sqlalchemy import CursorResult, delete, select, text, update
from sqlalchemy.exc import IntegrityError

from ..db import Database, utcnow
from ..ratelimit import parse
from .models import LiveSessionRow, RateBucket, RegradeRun, ServerNode, SharedValue

log = logging.getLogger("lecture.shared")
#: a process whose heartbeat is older than this is gone: its live sessions no longer count
NODE_STALE_SECONDS = 10.0
PUBLISH_SECONDS = 1.0


def no_fsync(s) -> None:
    """This transaction's commit need not wait for the disk (state that is rebuilt anyway)."""
    if s.get_bind().dialect.name == "postgresql":
        s.execute(text("SET LOCAL synchronous_commit = off"))


def node_name(settings: Any) -> str:
    return getattr(settings, "node", None) or f"{socket.gethostname()}-{os.getpid()}"


# ---- process heartbeats ------------------------------------------------------------------------

def beat_node(db: Database, node: str, kind: str) -> None:
    now = time.time()
    with db.session() as s:
        no_fsync(s)
        # an UPDATE's result is a CursorResult; Session.execute's stub says only Result
        updated = cast(CursorResult, s.execute(update(ServerNode).where(ServerNode.node == node)
                                               .values(seen_at=now, kind=kind)))
        if not updated.rowcount:
            s.add(ServerNode(node=node, kind=kind, seen_at=now, started_at=now))
        try:
            s.commit()
        except IntegrityError:
            s.rollback()


def drop_node(db: Database, node: str) -> None:
    with db.session() as s:
        s.execute(delete(LiveSessionRow).where(LiveSessionRow.node == node))
        s.execute(delete(ServerNode).where(ServerNode.node == node))
        s.commit()


def live_nodes(db: Database, kind: str) -> list[str]:
    with db.session() as s:
        return list(s.scalars(select(ServerNode.node).where(
            ServerNode.kind == kind, ServerNode.seen_at > time.time() - NODE_STALE_SECONDS)))


# ---- shared values -----------------------------------------------------------------------------

def shared_value(db: Database, key: str, make) -> tuple[str, bool]:
    """The value every process agrees on for ``key``: the stored one, or ``make()`` stored by
    whichever process gets there first. Returns (value, made_here)."""
    with db.session() as s:
        found = s.get(SharedValue, key)
        if found is not None:
            return found.value, False
        value = make()
        s.add(SharedValue(key=key, value=value))
        try:
            s.commit()
            return value, True
        except IntegrityError:
            s.rollback()
    with db.session() as s:
        stored = s.get(SharedValue, key)
        assert stored is not None  # the IntegrityError says another process stored it
        return stored.value, False


# ---- rate limits -------------------------------------------------------------------------------

class DatabaseRateLimiter:
    """The token bucket of :class:`server.ratelimit.MemoryRateLimiter`, kept in the shared
    database so that every process spends from the same bucket: the bucket's row is locked
    (``FOR UPDATE``) while it is refilled and spent, so concurrent processes take turns."""

    def __init__(self, db: Database, name: str, limit: str):
        self.db = db
        self.name = name
        self.capacity, self.period = parse(limit)
        self.rate = self.capacity / self.period if self.capacity else 0.0

    def hit(self, key: str) -> float | None:
        if not self.capacity:
            return None
        key = key[:200]
        now = time.time()
        with self.db.session() as s:
            no_fsync(s)            # a bucket lost in a crash only refills: no disk wait
            bucket = s.scalar(select(RateBucket).where(RateBucket.name == self.name,
                                                       RateBucket.key == key).with_for_update())
            if bucket is None:
                s.add(RateBucket(name=self.name, key=key, tokens=self.capacity - 1.0, at=now))
                try:
                    s.commit()
                    return None
                except IntegrityError:      # another process made it first: spend from that
                    s.rollback()
                    return self.hit(key)
            tokens = min(float(self.capacity), bucket.tokens + max(0.0, now - bucket.at) * self.rate)
            allowed = tokens >= 1.0
            bucket.tokens, bucket.at = (tokens - 1.0 if allowed else tokens), now
            s.commit()
        return None if allowed else (1.0 - tokens) / self.rate


# ---- the live panel ----------------------------------------------------------------------------

class LivePublisher:
    """Writes this process's open sim sockets (``app.state.live_sessions``) to the shared table
    once a second (only when they changed) and beats this process's heartbeat."""

    def __init__(self, db: Database, node: str, sessions: dict):
        self.db, self.node, self.sessions = db, node, sessions
        self._last: dict | None = None
        self._stopped = threading.Event()
        self._thread = threading.Thread(target=self._run, name="live-publish", daemon=True)

    def start(self) -> None:
        beat_node(self.db, self.node, "serve")
        self._thread.start()

    def stop(self) -> None:
        self._stopped.set()
        try:
            drop_node(self.db, self.node)
        except Exception:  # noqa: BLE001
            log.debug("could not remove this process's live rows", exc_info=True)

    def snapshot(self) -> dict[str, dict]:
        return {format(k, "x")[:32]: {"sim": str(e.get("sim")), "student": e.get("student"),
                                      "since": float(e.get("since") or time.time()),
                                      "running": bool(e.get("running"))}
                for k, e in list(self.sessions.items())}

    def publish(self) -> None:
        now = self.snapshot()
        if now != self._last:
            with self.db.session() as s:
                no_fsync(s)
                s.execute(delete(LiveSessionRow).where(LiveSessionRow.node == self.node))
                s.add_all(LiveSessionRow(node=self.node, sid=sid, sim=e["sim"],
                                         student_id=e["student"], since=e["since"],
                                         running=e["running"]) for sid, e in now.items())
                s.commit()
            self._last = now
        beat_node(self.db, self.node, "serve")

    def _run(self) -> None:
        while not self._stopped.wait(PUBLISH_SECONDS):
            try:
                self.publish()
            except Exception:  # noqa: BLE001 - the database restarting: try again next time
                log.warning("publishing live sessions failed", exc_info=True)

    def entries(self) -> list[dict]:
        """Every process's open sessions: this one's as they are now, the others' as they last
        wrote them (processes whose heartbeat is stale are left out)."""
        mine = [dict(e) for e in self.snapshot().values()]
        with self.db.session() as s:
            fresh = select(ServerNode.node).where(
                ServerNode.seen_at > time.time() - NODE_STALE_SECONDS)
            rows = s.execute(select(LiveSessionRow).where(LiveSessionRow.node != self.node,
                                                          LiveSessionRow.node.in_(fresh))).scalars()
            others = [{"sim": r.sim, "student": r.student_id, "since": r.since,
                       "running": r.running} for r in rows]
        return mine + others


# ---- regrade progress --------------------------------------------------------------------------

class _StoredJob:
    """A regrade run by another process, as its last written status."""

    def __init__(self, status: dict):
        self._status = status
        self.id, self.lab_id = status["id"], status["lab_id"]
        self.done, self.total, self.state = status["done"], status["total"], status["state"]

    def status(self) -> dict:
        return dict(self._status)


def shared_regrades(db: Database):
    """A :class:`server.instructor.regrade.Regrades` whose progress every process can read."""
    from fastapi.encoders import jsonable_encoder

    from ..instructor.regrade import Busy, Regrades

    class SharedRegrades(Regrades):
        WRITE_EVERY = 0.5
        #: a run's row is written by the thread that starts it and by the run's own thread:
        #: one at a time (else both may find no row and both insert it), each with the status
        #: as it is when its turn comes
        _writing = threading.Lock()

        def _write(self, job) -> None:
            with self._writing:
                status = jsonable_encoder(job.status())
                with db.session() as s:
                    row = s.get(RegradeRun, job.id)
                    if row is None:
                        s.add(RegradeRun(id=job.id, lab_id=job.lab_id, status=status))
                    else:
                        row.status = status
                        row.updated_at = utcnow()
                    s.commit()
                job._written = time.monotonic()

        def start(self, db_, lab, grader, on_done=None):
            with db.session() as s:
                recent = utcnow() - timedelta(seconds=NODE_STALE_SECONDS)
                for row in s.scalars(select(RegradeRun).where(RegradeRun.lab_id == lab.id,
                                                              RegradeRun.updated_at > recent)):
                    if row.status.get("state") == "running" and self.get(row.id) is None:
                        raise Busy(_StoredJob(row.status))

            def done(job):
                self._write(job)
                if on_done:
                    on_done(job)
            job = super().start(db_, lab, grader, done)
            self._write(job)
            return job

        def _one(self, job, *args, **kwargs):
            super()._one(job, *args, **kwargs)
            if time.monotonic() - getattr(job, "_written", 0.0) >= self.WRITE_EVERY:
                self._write(job)

        def get(self, job_id):
            job = super().get(job_id)
            if job is not None:
                return job
            with db.session() as s:
                row = s.get(RegradeRun, job_id)
            return _StoredJob(row.status) if row is not None else None

    return SharedRegrades()


# ---- wiring ------------------------------------------------------------------------------------

def shared_lab_service(db: Database, settings: Any):
    """The lab service (local grading) with its per-student submission limit kept in the
    database, so it holds across processes."""
    from ..labs.service import LabService, Refused

    class SharedLabService(LabService):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.shared_limit = DatabaseRateLimiter(db, "lab", f"{self.rate_limit}/minute")

        def admit(self, student_id: str, address: str = "local"):
            wait = self.shared_limit.hit(student_id)
            if wait is not None:
                raise Refused(f"You have submitted {self.rate_limit} times in the last minute "
                              f"(the limit is {self.rate_limit}); try again in "
                              f"{max(1, round(wait))} s.", wait)
            return super().admit(student_id, address)

    from ..labs.service import ADDRESS_SECONDS_PER_MINUTE, PER_ADDRESS
    return SharedLabService(getattr(settings, "rate_limit_per_minute", 30),
                            per_address=getattr(settings, "grading_per_address", PER_ADDRESS),
                            address_seconds=getattr(settings, "grading_address_seconds",
                                                    ADDRESS_SECONDS_PER_MINUTE))


def _adopt(settings: Any, name: str, value: str, what: str) -> None:
    """Keep ``<data-dir>/<name>`` equal to the shared value (the one every process uses)."""
    path = settings.data_dir / name
    try:
        if path.exists() and path.read_text().strip() == value:
            return
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(value + "\n")
        print(f"{what} shared by every process (saved to {path}): {value}", flush=True)
    except OSError:
        log.warning("could not write %s", path, exc_info=True)


def setup(app: Any, settings: Any) -> None:
    """Share this process's state through the database when it is PostgreSQL (SPEC §11);
    also start ``--grading queue``. Called in the app's lifespan after the database is ready."""
    db: Database = app.state.db
    grading = getattr(settings, "grading", "local")
    if db.engine.dialect.name != "postgresql":
        if grading == "queue":
            raise RuntimeError("--grading queue needs a database every process shares: give "
                               "--database-url postgresql+psycopg://user@host/dbname")
        return
    node = node_name(settings)
    app.state.node = node
    if not settings.instructor_token:
        token, _ = shared_value(db, "instructor_token", lambda: app.state.instructor_token)
        app.state.instructor_token = token
        _adopt(settings, "instructor-token", token, "Instructor token")
    if settings.class_mode:
        code, _ = shared_value(db, "join_code", lambda: app.state.join_code)
        if code != app.state.join_code:
            app.state.join_code = code
            _adopt(settings, "join-code", code, "Class join code")
    app.state.rate_limits = {"register": DatabaseRateLimiter(db, "register", settings.register_limit),
                             "quiz": DatabaseRateLimiter(db, "quiz", settings.quiz_limit)}
    app.state.lab_service = shared_lab_service(db, settings)
    app.state.regrades = shared_regrades(db)
    publisher = LivePublisher(db, node, app.state.live_sessions)
    publisher.start()
    app.state.live_publisher = publisher
    app.state.live_view = publisher.entries
    hub = getattr(app.state, "viser", None)
    if hub is not None and getattr(settings, "node", None):
        hub.key_prefix = f"{settings.node}."      # the balancer routes /viser/<node>.… here
    if grading == "queue":
        from .backend import QueueGrading
        app.state.grading_queue = QueueGrading(db, settings)
        app.state.grading_queue.start()


def teardown(app: Any) -> None:
    queue = getattr(app.state, "grading_queue", None)
    if queue is not None:
        queue.stop()
    publisher = getattr(app.state, "live_publisher", None)
    if publisher is not None:
        publisher.stop()
    db = getattr(app.state, "db", None)
    if db is not None and db.engine.dialect.name == "postgresql":
        db.engine.dispose()           # hand the connections back to the server now
