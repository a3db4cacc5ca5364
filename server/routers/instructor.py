"""Instructor endpoints (SPEC §4, §8), all behind the instructor token: 401 without it, 403
with a student's. Roster import and personal links, the class's progress, quiz item
analysis, submissions, regrade, the live panel and the gradebook CSV."""
from __future__ import annotations

import time
from datetime import datetime, timezone
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import JSONResponse, Response
from pydantic import AfterValidator, BaseModel, TypeAdapter
from pydantic_core import to_json
from sqlalchemy import func, select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from .. import content
from ..auth import require_instructor
from ..db import Student, Submission, get_db
from ..instructor import gradebook
from ..instructor.classview import class_view, students_json
from ..instructor.progress import class_progress, item_analysis, with_unwritten
from ..instructor.regrade import Busy, Regrades
from ..instructor.roster import RosterInvalid, import_roster, reissue
from ..labs.registry import registry
from .chapters import visit_recorder
from .errors import errors


def _as_utc(moment: datetime) -> datetime:
    """Times are stored in UTC; SQLite hands them back without their offset."""
    return moment if moment.tzinfo is not None else moment.replace(tzinfo=timezone.utc)


#: a moment in time, always with its UTC offset in the JSON (RFC 3339 date-time)
UTCTime = Annotated[datetime, AfterValidator(_as_utc)]

router = APIRouter(prefix="/api/instructor", tags=["instructor"],
                   dependencies=[Depends(require_instructor)],
                   responses=errors(401, 403, 422, _401="no or a wrong instructor token",
                                    _403="a student's token"))


def _link(request: Request, code: str) -> str:
    return f"{str(request.base_url).rstrip('/')}/?join={code}"


class JoinCode(BaseModel):
    join_code: str
    join_link: str


@router.get("/join-code", response_model=JoinCode, responses=errors(404))
def get_join_code(request: Request) -> dict:
    """The code students give to register while the server runs with --class-mode."""
    code = request.app.state.join_code
    if code is None:
        raise HTTPException(404, "This server is in self-study mode (anyone may register); "
                                 "start it with --class-mode to use a join code.")
    return {"join_code": code, "join_link": f"/?join={code}"}


# ---- roster ----------------------------------------------------------------------------------

class RosterStudent(BaseModel):
    id: str
    name: str
    email: str | None
    created: bool
    """False: this e-mail was imported before (not duplicated, its link unchanged)"""
    join_code: str | None = None
    join_link: str | None = None
    """the personal link (new students only; POST .../students/{id}/join-link makes a new one)"""


class RosterResult(BaseModel):
    created: int
    existing: int
    students: list[RosterStudent]


CSV_BODY = {"requestBody": {"required": True, "content": {"text/csv": {"schema": {
    "type": "string", "example": "name,email\nAda Lovelace,ada@example.org\n"}}}}}


@router.post("/roster", response_model=RosterResult, status_code=201, openapi_extra=CSV_BODY,
             responses=errors(415, 422, _415="not text/csv",
                              _422="bad rows, by line number (also listed in `errors`); "
                                   "nothing imported"))
async def post_roster(request: Request, db: Session = Depends(get_db)):
    """Import a roster (CSV ``name,email``, header optional). Each new student gets a personal
    join link; an e-mail already imported is not duplicated. One bad row refuses the file."""
    kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if kind not in ("text/csv", "text/plain"):
        raise HTTPException(415, "Send the roster as CSV with 'Content-Type: text/csv' "
                                 "(one 'name,email' row per student).")
    raw = await request.body()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise HTTPException(422, f"The roster is not UTF-8 text (byte {e.start}); save the "
                                 f"file as CSV UTF-8 and send it again.") from None
    try:
        imported = await run_in_threadpool(import_roster, db, text)   # off the event loop
    except RosterInvalid as bad:
        lines = "; ".join(f"line {e.line}: {e.message}" for e in bad.errors[:20])
        more = f" (and {len(bad.errors) - 20} more)" if len(bad.errors) > 20 else ""
        return JSONResponse(status_code=422, content={
            "detail": f"Nothing was imported: {len(bad.errors)} row(s) need fixing — "
                      f"{lines}{more}. Fix them and send the whole file again.",
            "errors": [{"line": e.line, "message": e.message} for e in bad.errors]})
    students = [RosterStudent(id=i.student.id, name=i.student.name, email=i.student.email,
                              created=i.created, join_code=i.code,
                              join_link=_link(request, i.code) if i.code else None)
                for i in imported]
    created = sum(s.created for s in students)
    return RosterResult(created=created, existing=len(students) - created, students=students)


class JoinLink(BaseModel):
    id: str
    join_code: str
    join_link: str


@router.post("/students/{student_id}/join-link", response_model=JoinLink, responses=errors(404))
def new_join_link(student_id: str, request: Request, db: Session = Depends(get_db)) -> dict:
    """A new personal join link for one student (the old one stops working)."""
    student = db.get(Student, student_id)
    if student is None:
        raise HTTPException(404, f"There is no student {student_id!r}; GET /api/instructor/"
                                 f"students lists them.")
    code = reissue(db, student)
    return {"id": student.id, "join_code": code, "join_link": _link(request, code)}


# ---- the class's progress --------------------------------------------------------------------

class QuizMark(BaseModel):
    attempts: int
    correct: bool
    first_choice: int
    first_correct: bool


class LabMark(BaseModel):
    submissions: int
    best: float
    last_at: UTCTime | None


class StudentProgress(BaseModel):
    id: str
    name: str
    email: str | None
    created_at: UTCTime
    roster: bool
    """imported from a roster"""
    joined: bool
    """has signed in (roster students: used their personal link)"""
    chapters_opened: list[int]
    sim_runs: dict[str, int]
    quizzes: dict[str, QuizMark]
    labs: dict[str, LabMark]


class ChapterInfo(BaseModel):
    id: int
    title: str
    sims: list[str]
    lab: str | None
    quiz: str | None


class LabInfo(BaseModel):
    id: str
    title: str
    chapter: int
    max_score: float


class Roster(BaseModel):
    join_code: str | None
    """the class join code (class mode), else None"""
    chapters: list[ChapterInfo]
    labs: list[LabInfo]
    students: list[StudentProgress]


def _labs() -> list[dict]:
    return [lab.summary() for lab in sorted(registry().all(), key=lambda l: l.chapter)]


_ROSTER = TypeAdapter(Roster)


@router.get("/students", response_model=Roster)
def students(request: Request, db: Session = Depends(get_db)) -> Response:
    """Every student with progress: chapters opened, runs per sim, quizzes (the first
    attempt's choice), and per lab the number of submissions and the best score."""
    state = request.app.state
    unwritten = visit_recorder(state).pending()      # taken before the statements
    view = class_view(state)
    snap = view.snapshot(state.db, db.connection)
    progress = with_unwritten(snap.progress, unwritten) if snap is not None \
        else class_progress(db, unwritten)
    # the few course rows through the model; the students' rows are already of its types
    # (progress.stored_progress), so they are written as they are: the same JSON, without
    # validating a few thousand values on every poll (and each kept while it is current)
    head = _ROSTER.dump_python(_ROSTER.validate_python(
        {"join_code": state.join_code, "labs": _labs(), "students": [],
         "chapters": [{"id": c.id, "title": c.title, "sims": c.sims, "lab": c.lab,
                       "quiz": c.quiz} for c in content.chapters()]}), mode="json")
    body = students_json(head, progress, view.json if snap is not None else to_json)
    return Response(body, media_type="application/json")


class QuizItems(BaseModel):
    id: str
    chapter: int
    question: str
    choices: list[str]
    answer: int
    """the key (index of the correct choice)"""
    first_attempts: int
    counts: list[int]
    """first attempts per choice"""
    shares: list[float]
    correct_share: float


_ITEMS = TypeAdapter(list[QuizItems])


@router.get("/quizzes", response_model=list[QuizItems])
def quizzes(request: Request, db: Session = Depends(get_db)) -> Response:
    """Item analysis: per quiz, how the students' first attempts split over the choices."""
    state = request.app.state
    view = class_view(state)
    snap = view.snapshot(state.db, db.connection)
    items = snap.items if snap is not None else item_analysis(db)
    body = view.texts.get("items", items,       # written as the model writes it; kept with it
                          lambda: _ITEMS.dump_json(_ITEMS.validate_python(items)))
    return Response(body, media_type="application/json")


# ---- submissions and regrade ----------------------------------------------------------------

class TestFeedback(BaseModel):
    name: str
    score: float
    max_score: float
    output: str
    visibility: str = "visible"


class SubmissionRow(BaseModel):
    id: str
    lab_id: str
    student_id: str
    student_name: str
    status: str
    score: float
    max_score: float
    created_at: UTCTime
    regraded_at: UTCTime | None
    code: str
    message: str | None = None
    tests: list[TestFeedback]


class SubmissionPage(BaseModel):
    total: int
    offset: int
    limit: int
    items: list[SubmissionRow]


_SUBMISSION_PAGE = TypeAdapter(SubmissionPage)
_SUBMISSION_COLUMNS = (Submission.id, Submission.lab_id, Submission.student_id, Student.name,
                       Submission.status, Submission.score, Submission.max_score,
                       Submission.created_at, Submission.regraded_at, Submission.code,
                       Submission.result)


@router.get("/submissions", response_model=SubmissionPage)
def submissions(lab_id: str | None = Query(None, max_length=64),
                student_id: str | None = Query(None, max_length=32),
                limit: int = Query(50, ge=1, le=200), offset: int = Query(0, ge=0),
                db: Session = Depends(get_db)) -> Response:
    """Submissions with code and result, newest first; filter by lab and/or student."""
    where = []
    if lab_id:
        where.append(Submission.lab_id == lab_id)
    if student_id:
        where.append(Submission.student_id == student_id)
    total = db.scalar(select(func.count()).select_from(Submission).where(*where))
    # the columns, not ORM objects; a page of code and results (≈ 100 KB for 50) validated
    # and written by the model in one pass each, not validated, converted and dumped again
    rows = db.execute(select(*_SUBMISSION_COLUMNS)
                      .join(Student, Student.id == Submission.student_id)
                      .where(*where).order_by(Submission.created_at.desc(), Submission.id)
                      .limit(limit).offset(offset)).all()
    items = [{"id": sid, "lab_id": lab, "student_id": student, "student_name": name,
              "status": status, "score": score, "max_score": max_score,
              "created_at": created, "regraded_at": regraded, "code": code,
              "message": (result or {}).get("message"), "tests": (result or {}).get("tests", [])}
             for sid, lab, student, name, status, score, max_score, created, regraded, code, result
             in rows]
    page = {"total": total, "offset": offset, "limit": limit, "items": items}
    return Response(_SUBMISSION_PAGE.dump_json(_SUBMISSION_PAGE.validate_python(page)),
                    media_type="application/json")


class Change(BaseModel):
    submission_id: str
    student_id: str
    old: float
    new: float


class RegradeStatus(BaseModel):
    id: str
    lab_id: str
    state: Literal["running", "done", "failed"]
    total: int
    done: int
    changed: int
    up: int
    down: int
    unchanged: int
    failed: int
    """submissions that could not be regraded (kept their old result)"""
    error: str | None
    started_at: UTCTime
    finished_at: UTCTime | None
    changes: list[Change]


def _regrades(request: Request) -> Regrades:
    state = request.app.state
    if getattr(state, "regrades", None) is None:
        state.regrades = Regrades()
    return state.regrades


@router.post("/labs/{lab_id}/regrade", response_model=RegradeStatus, status_code=202,
             responses=errors(404, 409, 503, _409="this lab is being regraded already",
                              _503="the grader is unavailable"))
def regrade(lab_id: str, request: Request) -> dict:
    """Grade every stored submission of the lab again with its current hidden tests. Answers
    at once (202); poll ``GET /api/instructor/regrades/{id}`` for progress and the summary."""
    lab = registry().get(lab_id)
    if lab is None:
        raise HTTPException(404, f"There is no lab {lab_id!r}; GET /api/labs lists them.")
    grader = getattr(request.app.state, "grader", None)
    status = grader.status() if grader is not None else {}
    if grader is None or not status.get("available"):
        reason = status.get("reason") or getattr(request.app.state, "grader_error", None) \
            or "the grader is not running"
        raise HTTPException(503, f"Cannot regrade: {reason}. Stored scores are unchanged.")
    try:
        job = _regrades(request).start(request.app.state.db, lab, grader)
    except Busy as b:
        raise HTTPException(409, f"{lab_id} is being regraded already ({b.job.done} of "
                                 f"{b.job.total}); follow /api/instructor/regrades/{b.job.id}.") from None
    return job.status()


@router.get("/regrades/{job_id}", response_model=RegradeStatus, responses=errors(404))
def regrade_status(job_id: str, request: Request) -> dict:
    """A regrade's progress; once ``state`` is ``done``, how many scores changed, up and down."""
    job = _regrades(request).get(job_id)
    if job is None:
        raise HTTPException(404, f"No regrade {job_id!r} on this server (jobs are kept until "
                                 f"it restarts).")
    return job.status()


# ---- live panel ------------------------------------------------------------------------------

class LiveSession(BaseModel):
    sim: str
    chapter: int | None
    running: bool | None
    since: float | None
    """seconds since the socket opened"""


class LiveStudent(BaseModel):
    id: str
    name: str
    sessions: list[LiveSession]


class LiveChapter(BaseModel):
    chapter: int
    title: str
    sessions: int
    running: int
    students: int
    sims: dict[str, int]


class Live(BaseModel):
    connected: int
    """students with at least one open simulation socket"""
    sessions: int
    anonymous: int
    """sockets without a student token"""
    chapters: list[LiveChapter]
    students: list[LiveStudent]


@router.get("/live", response_model=Live)
def live(request: Request, db: Session = Depends(get_db)) -> dict:
    """Who is connected now, which sim each is running, counted per chapter."""
    state = request.app.state
    sims = state.runtime.sims
    live_view = getattr(state, "live_view", None)    # every process's sessions (SPEC §11)
    entries = live_view() if live_view else [dict(e) for e in list(state.live_sessions.values())]
    now_wall, now_mono = time.time(), time.monotonic()
    by_student: dict[str, list[dict]] = {}
    per_chapter: dict[int, dict] = {c.id: {"chapter": c.id, "title": c.title, "sessions": 0,
                                           "running": 0, "students": set(), "sims": {}}
                                    for c in content.chapters()}
    anonymous = 0
    for e in entries:
        sim = str(e.get("sim"))
        cls = sims.get(sim)
        chapter = getattr(cls, "chapter", None)
        since = e.get("since")
        age = None
        if isinstance(since, (int, float)):
            # a wall-clock or monotonic stamp: whichever makes a non-negative age
            age = now_wall - since if since > 1e9 else now_mono - since
            age = round(max(0.0, age), 1)
        running = e.get("running")
        s = {"sim": sim, "chapter": chapter, "running": bool(running) if running is not None else None,
             "since": age}
        student = e.get("student")
        if student:
            by_student.setdefault(student, []).append(s)
        else:
            anonymous += 1
        if chapter in per_chapter:
            c = per_chapter[chapter]
            c["sessions"] += 1
            c["running"] += 1 if running else 0
            c["sims"][sim] = c["sims"].get(sim, 0) + 1
            if student:
                c["students"].add(student)
    names = dict(db.execute(select(Student.id, Student.name)
                            .where(Student.id.in_(list(by_student)))).all()) if by_student else {}
    chapters = [{**c, "students": len(c["students"])} for c in per_chapter.values()]
    return {"connected": len(by_student), "sessions": len(entries), "anonymous": anonymous,
            "chapters": chapters,
            "students": sorted(({"id": sid, "name": names.get(sid, "?"), "sessions": ss}
                                for sid, ss in by_student.items()), key=lambda x: x["name"].lower())}


# ---- gradebook -------------------------------------------------------------------------------

@router.get("/gradebook.csv", response_class=Response,
            responses={200: {"content": {"text/csv": {}},
                             "description": "one row per student (RFC 4180, UTF-8)"}})
def gradebook_csv(request: Request, format: Literal["plain", "canvas"] = "plain",
                  db: Session = Depends(get_db)) -> Response:
    """One row per student: id, name, email, each quiz (1 if the first attempt was right),
    each lab's best score, total. ``?format=canvas`` writes Canvas's import columns."""
    state = request.app.state
    view = class_view(state)
    snap = view.snapshot(state.db, db.connection)
    if snap is None:
        progress = class_progress(db)
        text = gradebook.canvas(progress) if format == "canvas" else gradebook.plain(progress)
    elif format == "canvas":
        text = view.texts.get("canvas", snap.progress,
                              lambda: gradebook.canvas(snap.progress, view.canvas_line))
    else:
        text = view.texts.get("plain", snap.progress,
                              lambda: gradebook.plain(snap.progress, view.plain_line))
    name = "gradebook-canvas.csv" if format == "canvas" else "gradebook.csv"
    return Response(text.encode("utf-8"), media_type="text/csv; charset=utf-8",
                    headers={"Content-Disposition": f'attachment; filename="{name}"',
                             "Cache-Control": "no-store"})
