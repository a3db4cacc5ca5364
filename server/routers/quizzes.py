from fastapi import APIRouter, Depends, HTTPException, Request
from pydantic import BaseModel, ConfigDict, StrictInt
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from .. import content
from ..auth import current_student, rate_limited
from ..db import QuizAttempt, Student, get_db
from .errors import errors

router = APIRouter(prefix="/api/quizzes", tags=["quizzes"], responses=errors(422))


class Answer(BaseModel):
    model_config = ConfigDict(extra="forbid")
    choice: StrictInt


class Feedback(BaseModel):
    correct: bool
    explanation: str
    attempt: int


class PublicQuiz(BaseModel):
    id: str
    chapter: int
    question: str
    choices: list[str]


@router.get("", response_model=list[PublicQuiz])
def list_quizzes() -> list[dict]:
    """Every quiz without its key."""
    return [q.public() for q in content.quizzes()]


@router.post("/{quiz_id}/answers", response_model=Feedback,
             responses=errors(401, 404, 429, _429="too many answers from this student"))
def answer(quiz_id: str, body: Answer, request: Request,
           student: Student = Depends(current_student),
           db: Session = Depends(get_db)) -> Feedback:
    """Answer a quiz; every attempt is kept (the first one counts in the gradebook)."""
    rate_limited("quiz", student.id, request, "quiz answers")
    try:
        quiz = content.quiz(quiz_id)
    except KeyError:
        raise HTTPException(404, f"There is no quiz {quiz_id!r}; GET /api/quizzes lists them.") from None
    if not 0 <= body.choice < len(quiz.choices):
        raise HTTPException(422, f"choice must be an index from 0 to {len(quiz.choices) - 1}.")
    correct = body.choice == quiz.answer
    db.add(QuizAttempt(student_id=student.id, quiz_id=quiz_id, choice=body.choice, correct=correct))
    db.commit()
    attempt = db.scalar(select(func.count()).select_from(QuizAttempt).where(
        QuizAttempt.student_id == student.id, QuizAttempt.quiz_id == quiz_id))
    return Feedback(correct=correct, explanation=quiz.explanations[body.choice], attempt=attempt or 1)
