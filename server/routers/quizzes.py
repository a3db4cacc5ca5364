from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials
from pydantic import BaseModel, ConfigDict, StrictInt
from sqlalchemy import bindparam, func, insert, select
from starlette.concurrency import run_in_threadpool

from .. import content
from ..auth import bearer, rate_limited, require_caller, token_of
from ..db import QuizAttempt, utcnow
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
async def answer(quiz_id: str, body: Answer, request: Request,
                 creds: HTTPAuthorizationCredentials | None = Depends(bearer)) -> JSONResponse:
    """Answer a quiz; every attempt is kept (the first one counts in the gradebook). The
    answer is stored (committed) before the feedback is sent."""
    return JSONResponse(await run_in_threadpool(_answer, request, token_of(creds), quiz_id,
                                                body.choice))


_ATTEMPTS = select(func.count()).select_from(QuizAttempt).where(
    QuizAttempt.student_id == bindparam("sid"), QuizAttempt.quiz_id == bindparam("quiz"))


def _answer(request: Request, token: str | None, quiz_id: str, choice: int) -> dict:
    """Check, store and count one answer: all on one worker thread, in one transaction."""
    with request.app.state.db.engine.connect() as conn:
        student = require_caller(request, conn, token)
        rate_limited("quiz", student.id, request, "quiz answers")
        try:
            quiz = content.quiz(quiz_id)
        except KeyError:
            raise HTTPException(404, f"There is no quiz {quiz_id!r}; GET /api/quizzes lists "
                                     f"them.") from None
        if not 0 <= choice < len(quiz.choices):
            raise HTTPException(422, f"choice must be an index from 0 to {len(quiz.choices) - 1}.")
        correct = choice == quiz.answer
        conn.execute(insert(QuizAttempt).values(student_id=student.id, quiz_id=quiz_id,
                                                choice=choice, correct=correct,
                                                created_at=utcnow()))
        attempt = conn.execute(_ATTEMPTS, {"sid": student.id, "quiz": quiz_id}).scalar()
        conn.commit()   # durable (synchronous=FULL) before the answer is acknowledged
    return {"correct": correct, "explanation": quiz.explanations[choice], "attempt": attempt or 1}
