from fastapi import APIRouter, Request, WebSocket
from starlette.concurrency import run_in_threadpool

from ..auth import student_for_token
from ..db import SimRun, utcnow
from ..sessions import SimSession

router = APIRouter(tags=["sims"])


@router.get("/api/sims")
def list_sims(request: Request) -> list[dict]:
    """Every simulation with its parameter schema and commands."""
    return [{"id": cls.id, "title": cls.title, "chapter": cls.chapter,
             "params": {k: p.schema() for k, p in cls.params.items()},
             "commands": list(cls.commands)}
            for cls in request.app.state.runtime.sims.values()]


def _record_run(db_factory, student_id: str, sim_id: str) -> None:
    with db_factory() as db:
        row = db.get(SimRun, (student_id, sim_id))
        if row is None:
            db.add(SimRun(student_id=student_id, sim_id=sim_id, runs=1))
        else:
            row.runs += 1
            row.last_at = utcnow()
        db.commit()


@router.websocket("/ws/sims/{sim_id}")
async def sim_socket(websocket: WebSocket, sim_id: str, token: str | None = None) -> None:
    """Protocol v1 (SPEC §5): ready, then reset/run/pause/step/set/command."""
    state = websocket.app.state
    runtime = state.runtime
    cls = runtime.sims.get(sim_id)
    if cls is None:
        await websocket.accept()
        await websocket.send_json({"type": "error", "code": "bad_message",
                                   "message": f"unknown simulation {sim_id!r}; "
                                              f"known: {sorted(runtime.sims)}"})
        await websocket.close(1008)
        return
    student_id = None
    if token:
        student = await run_in_threadpool(_lookup, state.db, token)
        student_id = student.id if student else None

    async def on_run() -> None:
        if student_id is not None:
            await run_in_threadpool(_record_run, state.db.session, student_id, sim_id)

    session = SimSession(websocket, cls, runtime.models, on_run=on_run)
    entry = {"sim": sim_id, "student": student_id}
    state.live_sessions[id(session)] = entry
    try:
        await session.serve()
    finally:
        state.live_sessions.pop(id(session), None)


def _lookup(db, token: str):
    with db.session() as s:
        return student_for_token(s, token)

