import asyncio

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials
from pydantic import BaseModel, ConfigDict, StrictInt
from sqlalchemy import Engine, bindparam, func, insert, select
from starlette.concurrency import run_in_threadpool

from .. import content
from ..auth import bearer, caller_or_401, rate_limited_async, token_of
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
    student = await caller_or_401(request, token_of(creds))
    await rate_limited_async("quiz", student.id, request, "quiz answers")
    try:
        quiz = content.quiz(quiz_id)
    except KeyError:
        raise HTTPException(404, f"There is no quiz {quiz_id!r}; GET /api/quizzes lists them.") from None
    if not 0 <= body.choice < len(quiz.choices):
        raise HTTPException(422, f"choice must be an index from 0 to {len(quiz.choices) - 1}.")
    correct = body.choice == quiz.answer
    attempt = await answer_writer(request.app.state).store(
        {"student_id": student.id, "quiz_id": quiz_id, "choice": body.choice,
         "correct": correct, "created_at": utcnow()})
    return JSONResponse({"correct": correct, "explanation": quiz.explanations[body.choice],
                         "attempt": attempt})


_INSERT = insert(QuizAttempt)
_COUNT = select(func.count()).select_from(QuizAttempt).where(
    QuizAttempt.student_id == bindparam("sid"), QuizAttempt.quiz_id == bindparam("quiz"))


class AnswerWriter:
    """Stores the answers arriving together in one transaction — one commit (one fsync) for
    all of them, while the previous commit is being made — and answers each with its attempt
    number once that commit is done. A failed commit fails every answer of it (nothing was
    stored, so none is acknowledged: the storage error handler answers 503)."""

    def __init__(self, engine: Engine):
        self.engine = engine
        self.queue: list[tuple[dict, asyncio.Future]] = []
        self._writing = False
        self._task: asyncio.Future | None = None   # kept: the loop holds tasks only weakly

    async def store(self, row: dict) -> int:
        """Store one attempt; its number among this student's attempts at this quiz."""
        fut = asyncio.get_running_loop().create_future()
        self.queue.append((row, fut))
        if not self._writing:
            self._writing = True
            self._task = asyncio.ensure_future(self._drain())
        return await fut

    async def _drain(self) -> None:
        try:
            while self.queue:
                batch, self.queue = self.queue, []
                try:
                    numbers = await run_in_threadpool(self._write, [row for row, _ in batch])
                except Exception as e:  # noqa: BLE001 - every waiter gets the storage error
                    for _, fut in batch:
                        if not fut.done():
                            fut.set_exception(e)
                    continue
                for (_, fut), n in zip(batch, numbers):
                    if not fut.done():
                        fut.set_result(n)
        finally:
            self._writing = False

    def _write(self, rows: list[dict]) -> list[int]:
        numbers = []
        with self.engine.begin() as conn:   # committed (synchronous=FULL) when this ends
            for row in rows:
                conn.execute(_INSERT, row)
                numbers.append(conn.execute(_COUNT, {"sid": row["student_id"],
                                                     "quiz": row["quiz_id"]}).scalar() or 1)
        return numbers


def answer_writer(state) -> AnswerWriter:  # noqa: ANN001 - the app's state
    """The app's one ``AnswerWriter`` (``app.state.answer_writer``), made on first use."""
    writer = getattr(state, "answer_writer", None)
    if writer is None:
        writer = state.answer_writer = AnswerWriter(state.db.engine)
    return writer
