from fastapi import APIRouter, Depends, HTTPException, Request
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from .. import content
from ..auth import current_student, hash_token, new_token
from ..db import ChapterVisit, QuizAttempt, SimRun, Student, Submission, get_db

router = APIRouter(prefix="/api", tags=["students"])


class NewStudent(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=200)
    join_code: str | None = Field(default=None, max_length=200)


class Created(BaseModel):
    id: str
    name: str
    token: str


@router.post("/students", status_code=201, response_model=Created)
def create_student(body: NewStudent, request: Request, db: Session = Depends(get_db)) -> Created:
    """Register a student; the token is shown once — keep it (the browser stores it)."""
    settings = request.app.state.settings
    if settings.class_mode:
        expected = getattr(request.app.state, "join_code", None)
        if not body.join_code or not expected or body.join_code.strip() != expected:
            raise HTTPException(403, "This class needs its join code: ask your instructor "
                                     "for it or use your personal join link.")
    token = new_token()
    student = Student(name=body.name.strip() or "Student", token_hash=hash_token(token))
    db.add(student)
    db.commit()
    return Created(id=student.id, name=student.name, token=token)


def progress_of(db: Session, student_id: str) -> dict:
    """Chapters opened, sims run, quiz attempts and the best lab scores of one student."""
    opened = sorted(db.scalars(select(ChapterVisit.chapter_id)
                               .where(ChapterVisit.student_id == student_id)))
    sims_run = sorted(db.scalars(select(SimRun.sim_id).where(SimRun.student_id == student_id)))
    quizzes: dict[str, dict] = {}
    attempts = db.scalars(select(QuizAttempt).where(QuizAttempt.student_id == student_id)
                          .order_by(QuizAttempt.id))
    for a in attempts:
        q = quizzes.setdefault(a.quiz_id, {"attempts": 0, "correct": False})
        q["attempts"] += 1
        q["correct"] = q["correct"] or a.correct
        q["last_choice"] = a.choice
        q["last_correct"] = a.correct
    for quiz_id, q in quizzes.items():
        try:
            q["explanation"] = content.quiz(quiz_id).explanations[q["last_choice"]]
        except (KeyError, IndexError):
            pass
    labs = dict(db.execute(select(Submission.lab_id, func.max(Submission.score))
                           .where(Submission.student_id == student_id)
                           .group_by(Submission.lab_id)).all())
    return {"chapters_opened": opened, "sims_run": sims_run, "quizzes": quizzes, "labs": labs}


class Rename(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=200)


@router.patch("/me")
def rename(body: Rename, student: Student = Depends(current_student),
           db: Session = Depends(get_db)) -> dict:
    """Change the caller's display name; progress is kept."""
    name = body.name.strip()
    if not name:
        raise HTTPException(422, "name: give at least one visible character")
    db.merge(student).name = name
    db.commit()
    return me(student=student, db=db) | {"name": name}


@router.get("/me")
def me(student: Student = Depends(current_student), db: Session = Depends(get_db)) -> dict:
    return {"id": student.id, "name": student.name, "email": student.email,
            "progress": progress_of(db, student.id)}
