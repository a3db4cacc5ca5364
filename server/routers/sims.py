import time

from fastapi import APIRouter, Request, WebSocket
from starlette.concurrency import run_in_threadpool

from .. import protocol as P
from ..auth import student_for_token
from ..db import SimRun, utcnow
from ..sessions import Phase, SimSession

router = APIRouter(tags=["sims"])


@router.get("/api/sims", response_model=list[P.SimManifest], response_model_exclude_none=True)
def list_sims(request: Request) -> list[dict]:
    """Every simulation's manifest: params, commands with their argument schemas, evaluate,
    labels and the JSON Schemas of its frames and scene (the same as ``ready.manifest``)."""
    runtime = request.app.state.runtime
    return [runtime.manifest(sim_id) for sim_id in runtime.sims]


def _record_run(db_factory, student_id: str, sim_id: str) -> None:
    with db_factory() as db:
        row = db.get(SimRun, (student_id, sim_id))
        if row is None:
            db.add(SimRun(student_id=student_id, sim_id=sim_id, runs=1))
        else:
            row.runs += 1
            row.last_at = utcnow()
        db.commit()


class _LiveEntry:
    """Keeps a session's ``app.state.live_sessions`` entry current."""

    def __init__(self, entry: dict):
        self.entry = entry

    def on_phase(self, phase: Phase) -> None:
        self.entry["running"] = phase is Phase.RUNNING


@router.websocket("/ws/sims/{sim_id}")
async def sim_socket(websocket: WebSocket, sim_id: str, token: str | None = None) -> None:
    """Protocol v1 (SPEC §5): ready, then reset/run/pause/step/set/command."""
    state = websocket.app.state
    runtime = state.runtime
    cls = runtime.sims.get(sim_id)
    if cls is None:
        await websocket.accept()
        await websocket.send_text(P.dump(P.Error(
            code="bad_message", message=f"unknown simulation {sim_id!r}; known: {sorted(runtime.sims)}")))
        await websocket.close(1008)
        return
    student_id = None
    if token:
        student = await run_in_threadpool(_lookup, state.db, token)
        student_id = student.id if student else None

    async def on_run() -> None:
        if student_id is not None:
            await run_in_threadpool(_record_run, state.db.session, student_id, sim_id)

    session = SimSession(websocket, cls, runtime.models, on_run=on_run,
                         server_commands=runtime.server_commands.get(sim_id))
    #: read by the instructor's live panel: sim, student (or None), since (epoch s), running
    entry = {"sim": sim_id, "student": student_id, "since": time.time(), "running": False}
    session.observers.append(_LiveEntry(entry))
    for factory in runtime.observer_factories.get(sim_id, ()):
        observer = factory(session)
        if observer is not None:
            session.observers.append(observer)
    state.live_sessions[id(session)] = entry
    try:
        await session.serve()
    finally:
        state.live_sessions.pop(id(session), None)


def _lookup(db, token: str):
    with db.session() as s:
        return student_for_token(s, token)
