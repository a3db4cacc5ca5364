"""Students: registration (open, by the class join code, or by a personal roster code), the
caller's identity and progress (SPEC §4, §8)."""
from __future__ import annotations

import hmac

from fastapi import APIRouter, Depends, HTTPException, Request
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from .. import content
from ..auth import current_student, hash_token, new_token, rate_limited
from ..db import ChapterVisit, QuizAttempt, SimRun, Student, Submission, get_db, utcnow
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


def register_limit(request: Request) -> None:
    """Student creation is rate limited per client address (SPEC §8)."""
    address = request.client.host if request.client else "unknown"
    rate_limited("register", address, request, "new students from your address")


@router.post("/students", status_code=201, response_model=Created,
             dependencies=[Depends(register_limit)],
             responses=errors(403, 429, _403="class mode: a wrong or missing join code",
                              _429="too many registrations from this address"))
def create_student(body: NewStudent, request: Request, db: Session = Depends(get_db)) -> Created:
    """Register a student; the token is shown once — keep it (the browser stores it).

    ``join_code`` may be the class's join code or a student's personal code from the roster
    (``/?join=<code>``): a personal code signs in as that roster student (their name and
    progress), with a fresh token; the token given out before for that student stops working.
    """
    code = (body.join_code or "").strip()
    if code:
        roster = db.scalar(select(Student).where(Student.join_hash == hash_token(code)))
        if roster is not None and hmac.compare_digest(roster.join_hash or "", hash_token(code)):
            token = new_token()
            roster.token_hash = hash_token(token)
            roster.joined_at = roster.joined_at or utcnow()
            db.commit()
            return Created(id=roster.id, name=roster.name, token=token)
    if request.app.state.settings.class_mode:
        expected = getattr(request.app.state, "join_code", None)
        if not code or not expected or not hmac.compare_digest(code.encode(), expected.encode()):
            raise HTTPException(403, "This class needs its join code: ask your instructor "
                                     "for it or use your personal join link.")
    token = new_token()
    student = Student(name=body.name.strip() or "Student", token_hash=hash_token(token))
    db.add(student)
    db.commit()
    return Created(id=student.id, name=student.name, token=token)


def progress_of(db: Session, student_id: str) -> dict:
    """Chapters opened, sims run (per sim), quiz attempts (the first one's choice kept) and the
    lab submissions with their best scores, of one student."""
    opened = sorted(db.scalars(select(ChapterVisit.chapter_id)
                               .where(ChapterVisit.student_id == student_id)))
    runs = dict(db.execute(select(SimRun.sim_id, SimRun.runs)
                           .where(SimRun.student_id == student_id)).all())
    quizzes: dict[str, dict] = {}
    # plain rows, not ORM objects: this runs for every page a student opens
    attempts = db.execute(select(QuizAttempt.quiz_id, QuizAttempt.choice, QuizAttempt.correct)
                          .where(QuizAttempt.student_id == student_id).order_by(QuizAttempt.id))
    for quiz_id, choice, correct in attempts:
        q = quizzes.setdefault(quiz_id, {"attempts": 0, "correct": False,
                                         "first_choice": choice, "first_correct": correct})
        q["attempts"] += 1
        q["correct"] = q["correct"] or correct
        q["last_choice"] = choice
        q["last_correct"] = correct
    for quiz_id, q in quizzes.items():
        try:
            q["explanation"] = content.quiz(quiz_id).explanations[q["last_choice"]]
        except (KeyError, IndexError):
            pass
    rows = db.execute(select(Submission.lab_id, func.max(Submission.score), func.count())
                      .where(Submission.student_id == student_id)
                      .group_by(Submission.lab_id)).all()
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


@router.patch("/me", response_model=Me, responses=errors(401))
def rename(body: Rename, student: Student = Depends(current_student),
           db: Session = Depends(get_db)) -> dict:
    """Change the caller's display name; progress is kept."""
    name = body.name.strip()
    if not name:
        raise HTTPException(422, "name: give at least one visible character")
    db.merge(student).name = name
    db.commit()
    return me(student=student, db=db) | {"name": name}


@router.get("/me", response_model=Me, responses=errors(401))
def me(student: Student = Depends(current_student), db: Session = Depends(get_db)) -> dict:
    """The caller's identity and progress."""
    return {"id": student.id, "name": student.name, "email": student.email,
            "progress": progress_of(db, student.id)}
