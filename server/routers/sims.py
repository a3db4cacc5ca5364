import asyncio
import logging
import time
from collections import Counter
from typing import TypedDict, cast

from fastapi import APIRouter, Request, WebSocket
from sqlalchemy import select
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import QueryParams
from starlette.types import Receive, Scope, Send

from .. import protocol as P
from ..auth import hash_token
from ..db import SimRun, Student, utcnow
from ..pacer import start_turn
from ..security import direct_socket
from ..sessions import Phase, SimSession

router = APIRouter(tags=["sims"])
log = logging.getLogger("lecture.sims")
#: runs are counted in memory and written together this often, off the way to the first frame
RUN_FLUSH_S = 1.0
#: sockets' tokens arriving within this many seconds are looked up in one query
LOOKUP_BATCH_S = 0.02


@router.get("/api/sims", response_model=list[P.SimManifest], response_model_exclude_none=True)
def list_sims(request: Request) -> list[dict]:
    """Every simulation's manifest: params, commands with their argument schemas, evaluate,
    labels and the JSON Schemas of its frames and scene (the same as ``ready.manifest``)."""
    runtime = request.app.state.runtime
    return [runtime.manifest(sim_id) for sim_id in runtime.sims]


def _record_runs(db_factory, counts: Counter) -> None:
    """Add a batch of (student, sim) → runs to the progress table: one transaction."""
    with db_factory() as db:
        now = utcnow()
        for (student_id, sim_id), n in counts.items():
            row = db.get(SimRun, (student_id, sim_id))
            if row is None:
                db.add(SimRun(student_id=student_id, sim_id=sim_id, runs=n, last_at=now))
            else:
                row.runs += n
                row.last_at = now
        db.commit()


class RunRecorder:
    """Counts students' runs and writes them in batches (``RUN_FLUSH_S``): a class pressing
    Run together costs one commit, and no student's first frame waits for the database."""

    def __init__(self, db_factory, every: float = RUN_FLUSH_S):
        self.db_factory = db_factory
        self.every = every
        self.pending: Counter = Counter()
        self._task: asyncio.Task | None = None

    def add(self, student_id: str, sim_id: str) -> None:
        self.pending[(student_id, sim_id)] += 1
        if self._task is None or self._task.done():
            self._task = asyncio.ensure_future(self._flush_later())

    async def _flush_later(self) -> None:
        await asyncio.sleep(self.every)
        await self.flush()

    async def flush(self) -> None:
        """Write what is pending now. A batch that fails is logged and dropped (run counts
        are a tally: one lost second of them is better than a batch that can never land,
        e.g. for a student removed meanwhile)."""
        batch, self.pending = self.pending, Counter()
        if not batch:
            return
        try:
            await run_in_threadpool(_record_runs, self.db_factory, batch)
        except Exception:
            log.exception("recording %d students' runs failed; those counts are dropped",
                          len(batch))


def run_recorder(state) -> RunRecorder:
    """The app's one ``RunRecorder`` (``app.state.run_recorder``), made on first use."""
    recorder = getattr(state, "run_recorder", None)
    if recorder is None:
        recorder = state.run_recorder = RunRecorder(state.db.session)
    return recorder


class StudentLookup:
    """Whose sockets these are: tokens asked for within ``every`` seconds are looked up
    together, in one query on a worker thread — a class connecting at once costs a few
    queries, not a database session per socket beside the handshakes."""

    def __init__(self, db, every: float = LOOKUP_BATCH_S):
        self.db = db
        self.every = every
        self.pending: dict[str, list[asyncio.Future]] = {}   # token digest → waiters
        self._task: asyncio.Task | None = None

    def student_id(self, token: str) -> asyncio.Future:
        """A future of the id of the student ``token`` belongs to (None if nobody's)."""
        fut = asyncio.get_running_loop().create_future()
        if not token or len(token) > 256:
            fut.set_result(None)
            return fut
        self.pending.setdefault(hash_token(token), []).append(fut)
        if self._task is None or self._task.done():
            self._task = asyncio.ensure_future(self._flush_later())
        return fut

    async def _flush_later(self) -> None:
        await asyncio.sleep(self.every)
        batch, self.pending = self.pending, {}
        try:
            found = await run_in_threadpool(_students_by_digest, self.db, list(batch))
        except Exception as e:   # the waiters log it; the sockets go on without a student
            for waiters in batch.values():
                for fut in waiters:
                    if not fut.done():
                        fut.set_exception(e)
            return
        for digest, waiters in batch.items():
            for fut in waiters:
                if not fut.done():
                    fut.set_result(found.get(digest))


def _students_by_digest(db, digests: list[str]) -> dict[str, str]:
    """token digest → student id, for the digests that belong to a student."""
    with db.session() as s:
        rows = s.execute(select(Student.id, Student.token_hash)
                         .where(Student.token_hash.in_(digests))).all()
    return {digest: sid for sid, digest in rows}


def student_lookup(state) -> StudentLookup:
    """The app's one ``StudentLookup`` (``app.state.student_lookup``), made on first use."""
    lookup = getattr(state, "student_lookup", None)
    if lookup is None:
        lookup = state.student_lookup = StudentLookup(state.db)
    return lookup


class LiveEntry(TypedDict):
    """One open sim socket, as the instructor's live panel reads it."""
    sim: str
    student: str | None
    since: float
    """epoch seconds"""
    running: bool


class _LiveEntry:
    """Keeps a session's ``app.state.live_sessions`` entry current."""

    def __init__(self, entry: LiveEntry):
        self.entry = entry

    def on_phase(self, phase: Phase) -> None:
        self.entry["running"] = phase is Phase.RUNNING


SOCKET_PATH = "/ws/sims/{sim_id}"


async def sim_socket_app(scope: Scope, receive: Receive, send: Send) -> None:
    """``/ws/sims/{sim_id}?token=…&frames=full|delta`` as a plain ASGI app, answered straight
    from the security middleware (``server.security.direct_socket``): a class opens 200 of
    these at once, and FastAPI's routing and parameter solving cost about a third of each one's
    start. The query is read as FastAPI reads it (the last value of a repeated
    name; absent ``frames`` is ``full``)."""
    query = QueryParams(scope["query_string"])
    await sim_socket(WebSocket(scope, receive, send), scope["path_params"]["sim_id"],
                     query.get("token"), query.get("frames", "full"))


direct_socket(SOCKET_PATH, sim_socket_app)


async def sim_socket(websocket: WebSocket, sim_id: str, token: str | None = None,
                     frames: str = "full") -> None:
    """Protocol v1 (SPEC §5): ready, then reset/run/pause/step/set/command. ``frames=delta``
    asks for frames that carry only what changed (``server.protocol.Frame``)."""
    state = websocket.app.state
    runtime = state.runtime
    cls = runtime.sims.get(sim_id)
    if cls is None:
        await websocket.accept()
        await websocket.send_text(P.dump(P.Error(
            code="bad_message", message=f"unknown simulation {sim_id!r}; known: {sorted(runtime.sims)}")))
        await websocket.close(1008)
        return
    if frames not in P.FRAME_ENCODINGS:
        await websocket.accept()
        await websocket.send_text(P.dump(P.Error(
            code="bad_message", message=f"unknown frame encoding {frames[:32]!r}; use one of "
                                        f"{list(P.FRAME_ENCODINGS)} (?frames=delta)")))
        await websocket.close(1008)
        return
    #: read by the instructor's live panel: sim, student (or None), since (epoch s), running
    entry: LiveEntry = {"sim": sim_id, "student": None, "since": time.time(), "running": False}
    # whose socket this is matters only for the live panel and the run counts: looked up
    # beside the handshake, never before it (a class opening together waits on no database)
    lookup = student_lookup(state).student_id(token) if token else None

    def known(task: asyncio.Future) -> None:
        if not task.cancelled() and task.exception() is None:
            entry["student"] = task.result()
        elif not task.cancelled():
            log.warning("looking up a sim socket's student failed: %r", task.exception())
    if lookup is not None:
        lookup.add_done_callback(known)

    def on_run() -> None:   # on the way to the first frame: no task, no wait
        def record(found: asyncio.Future) -> None:
            if not found.cancelled() and found.exception() is None and found.result() is not None:
                run_recorder(state).add(found.result(), sim_id)
        if lookup is not None:
            if lookup.done():
                record(lookup)
            else:
                lookup.add_done_callback(record)

    session = SimSession(websocket, cls, runtime.models, on_run=on_run,
                         server_commands=runtime.server_commands.get(sim_id),
                         frames=cast(P.FrameEncoding, frames))  # checked against FRAME_ENCODINGS above
    session.owner = lookup
    session.observers.append(_LiveEntry(entry))
    for factory in runtime.observer_factories.get(sim_id, ()):
        observer = factory(session)
        if observer is not None:
            session.observers.append(observer)
    state.live_sessions[id(session)] = entry
    try:
        # a few milliseconds of sockets' starts per turn of the loop: the messages of sessions
        # already open (a class's `run`s) are answered between them, not after a hundred
        await start_turn()
        await session.serve()
    finally:
        # the lookup is left to finish: the runs of a socket closed meanwhile still count
        state.live_sessions.pop(id(session), None)

