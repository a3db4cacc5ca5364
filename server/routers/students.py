"""Students: registration (open, by the class join code, or by a personal roster code), the
caller's identity and progress (SPEC §4, §8)."""
from __future__ import annotations

import hmac
from typing import Iterable

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import Connection, Table, bindparam, func, insert, select, update
from starlette.concurrency import run_in_threadpool

from .. import content
from ..auth import (bearer, forget_student, hash_token, new_token, rate_limited_async,
                    require_caller, token_of)
from ..db import ChapterVisit, QuizAttempt, SimRun, Student, Submission, new_id, utcnow
from .chapters import visit_recorder
from .errors import errors

router = APIRouter(prefix="/api", tags=["students"], responses=errors(422))


class NewStudent(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=200)
    join_code: str | None = Field(default=None, max_length=200)


class Created(BaseModel):
    id: str
    name: str
    token: str


async def register_limit(request: Request) -> None:
    """Student creation is rate limited per client address (SPEC §8)."""
    address = request.client.host if request.client else "unknown"
    await rate_limited_async("register", address, request, "new students from your address")


_ROSTER = select(Student.id, Student.name, Student.join_hash, Student.joined_at) \
    .where(Student.join_hash == bindparam("digest"))
# on the table, not the model: a registration then costs no ORM bulk-statement work (a third of
# a millisecond of CPU each, for a class registering together)
_STUDENTS: Table = Student.__table__  # type: ignore[assignment]
_NEW_STUDENT = insert(_STUDENTS)
_CLAIM = update(_STUDENTS).where(_STUDENTS.c.id == bindparam("sid"))


@router.post("/students", status_code=201, response_model=Created,
             dependencies=[Depends(register_limit)],
             responses=errors(403, 429, _403="class mode: a wrong or missing join code",
                              _429="too many registrations from this address"))
async def create_student(body: NewStudent, request: Request) -> JSONResponse:
    """Register a student; the token is shown once — keep it (the browser stores it).

    ``join_code`` may be the class's join code or a student's personal code from the roster
    (``/?join=<code>``): a personal code signs in as that roster student (their name and
    progress), with a fresh token; the token given out before for that student stops working.
    """
    code = (body.join_code or "").strip()
    if not code and request.app.state.settings.class_mode:
        raise HTTPException(403, CLASS_NEEDS_CODE)
    created = await run_in_threadpool(_register, request, body.name, code)
    return JSONResponse(created, status_code=201)


CLASS_NEEDS_CODE = ("This class needs its join code: ask your instructor for it or use your "
                    "personal join link.")


def _register(request: Request, name: str, code: str) -> dict:
    """The new (or roster) student, stored (committed) before it is returned."""
    with request.app.state.db.engine.begin() as conn:
        if code:
            digest = hash_token(code)
            roster = conn.execute(_ROSTER, {"digest": digest}).first()
            if roster is not None and hmac.compare_digest(roster.join_hash or "", digest):
                token = new_token()
                conn.execute(_CLAIM, {"sid": roster.id, "token_hash": hash_token(token),
                                      "joined_at": roster.joined_at or utcnow()})
                forget_student(request, roster.id)   # the token given out before stops working
                return {"id": roster.id, "name": roster.name, "token": token}
        if request.app.state.settings.class_mode:
            expected = getattr(request.app.state, "join_code", None)
            if not code or not expected or not hmac.compare_digest(code.encode(),
                                                                   expected.encode()):
                raise HTTPException(403, CLASS_NEEDS_CODE)
        token, student_id = new_token(), new_id()
        name = name.strip() or "Student"
        conn.execute(_NEW_STUDENT, {"id": student_id, "name": name,
                                    "token_hash": hash_token(token), "created_at": utcnow()})
    return {"id": student_id, "name": name, "token": token}


_OPENED = select(ChapterVisit.chapter_id).where(ChapterVisit.student_id == bindparam("sid"))
_RUNS = select(SimRun.sim_id, SimRun.runs).where(SimRun.student_id == bindparam("sid"))
_ATTEMPTS = select(QuizAttempt.quiz_id, QuizAttempt.choice, QuizAttempt.correct) \
    .where(QuizAttempt.student_id == bindparam("sid")).order_by(QuizAttempt.id)
_LABS = select(Submission.lab_id, func.max(Submission.score), func.count()) \
    .where(Submission.student_id == bindparam("sid")).group_by(Submission.lab_id)


def progress_of(conn: Connection, student_id: str, opened_too: Iterable[int] = ()) -> dict:
    """Chapters opened, sims run (per sim), quiz attempts (the first one's choice kept) and the
    lab submissions with their best scores, of one student. ``opened_too``: chapters opened
    whose visits are not written yet (taken before these statements run)."""
    p = {"sid": student_id}
    # plain rows of statements built once: this runs for every page a student opens
    opened = sorted(set(conn.execute(_OPENED, p).scalars()) | set(opened_too))
    runs = {sim: n for sim, n in conn.execute(_RUNS, p)}
    quizzes: dict[str, dict] = {}
    for quiz_id, choice, correct in conn.execute(_ATTEMPTS, p):
        correct = bool(correct)
        q = quizzes.get(quiz_id)
        if q is None:
            q = quizzes[quiz_id] = {"attempts": 0, "correct": False, "first_choice": choice,
                                    "first_correct": correct}
        q["attempts"] += 1
        q["correct"] = q["correct"] or correct
        q["last_choice"] = choice
        q["last_correct"] = correct
    for quiz_id, q in quizzes.items():
        try:
            q["explanation"] = content.quiz(quiz_id).explanations[q["last_choice"]]
        except (KeyError, IndexError):
            pass
    rows = conn.execute(_LABS, p).all()
    return {"chapters_opened": opened, "sims_run": sorted(runs), "sim_runs": runs,
            "quizzes": quizzes, "labs": {lab: best for lab, best, _ in rows},
            "lab_submissions": {lab: n for lab, _, n in rows}}


class Rename(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=200)


class QuizProgress(BaseModel):
    attempts: int
    correct: bool
    first_choice: int
    first_correct: bool
    last_choice: int
    last_correct: bool
    explanation: str | None = None


class Progress(BaseModel):
    chapters_opened: list[int]
    sims_run: list[str]
    """the sims this student has run at least once"""
    sim_runs: dict[str, int]
    """runs per sim"""
    quizzes: dict[str, QuizProgress]
    labs: dict[str, float]
    """the best score per lab submitted to"""
    lab_submissions: dict[str, int]


class Me(BaseModel):
    id: str
    name: str
    email: str | None
    progress: Progress


def _unwritten_visits(request: Request, token: str | None) -> dict[str, list[int]]:
    """Visits not written yet, per student (taken on the event loop, before the statements)."""
    out: dict[str, list[int]] = {}
    if token:
        for sid, chapter in visit_recorder(request.app.state).pending():
            out.setdefault(sid, []).append(chapter)
    return out


def _me(request: Request, token: str | None, pending: dict[str, list[int]],
        new_name: str | None = None) -> dict:
    """The caller's identity and progress (renamed first when ``new_name`` is given)."""
    with request.app.state.db.engine.connect() as conn:
        caller = require_caller(request, conn, token)
        name = caller.name
        if new_name is not None:
            name = new_name.strip()
            if not name:
                raise HTTPException(422, "name: give at least one visible character")
            conn.execute(update(Student).where(Student.id == caller.id).values(name=name))
            conn.commit()
            forget_student(request, caller.id)
        return {"id": caller.id, "name": name, "email": caller.email,
                "progress": progress_of(conn, caller.id, pending.get(caller.id, []))}


@router.patch("/me", response_model=Me, responses=errors(401))
async def rename(body: Rename, request: Request,
                 creds: HTTPAuthorizationCredentials | None = Depends(bearer)) -> JSONResponse:
    """Change the caller's display name; progress is kept."""
    token = token_of(creds)
    return JSONResponse(await run_in_threadpool(_me, request, token,
                                                _unwritten_visits(request, token), body.name))


@router.get("/me", response_model=Me, responses=errors(401))
async def me(request: Request,
             creds: HTTPAuthorizationCredentials | None = Depends(bearer)) -> JSONResponse:
    """The caller's identity and progress."""
    token = token_of(creds)
    return JSONResponse(await run_in_threadpool(_me, request, token,
                                                _unwritten_visits(request, token)))
