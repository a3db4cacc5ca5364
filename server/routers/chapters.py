"""Chapters (SPEC §4): the lecture, the chapter list and each chapter with its HTML; opening a
chapter with a student token marks it as opened (a best-effort record, written in batches)."""
from __future__ import annotations

import asyncio
import functools
import json
import logging

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials
from pydantic import BaseModel
from sqlalchemy import Connection
from sqlalchemy.dialects import postgresql, sqlite
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from .. import content
from ..auth import bearer, cached_caller, signed_in, token_of
from ..db import ChapterVisit, utcnow
from .errors import errors

router = APIRouter(prefix="/api", tags=["chapters"], responses=errors(422))
log = logging.getLogger("lecture.chapters")
#: visits are kept in memory and written together this often (one statement per batch)
VISIT_FLUSH_S = 0.25


class ChapterSummary(BaseModel):
    id: int
    title: str
    slug: str
    summary: str
    sims: list[str]
    lab: str | None
    quiz: str | None


class Chapter(ChapterSummary):
    html: str
    prev: int | None
    next: int | None


def _meta(ch: content.ChapterMeta) -> dict:
    return {"id": ch.id, "title": ch.title, "slug": ch.slug, "summary": ch.summary,
            "sims": ch.sims, "lab": ch.lab, "quiz": ch.quiz}


@router.get("/lecture", response_model=content.Lecture)
def get_lecture() -> dict:
    return content.lecture().model_dump()


@router.get("/chapters", response_model=list[ChapterSummary])
def list_chapters() -> list[dict]:
    return [_meta(ch) for ch in content.chapters()]


@functools.cache
def chapter_json(chapter_id: int) -> bytes:
    """The body of ``GET /api/chapters/{id}``, validated against :class:`Chapter` once (the
    content does not change while the server runs); ``KeyError`` for an unknown chapter."""
    ch = content.chapter(chapter_id)
    ids = [c.id for c in content.chapters()]
    i = ids.index(chapter_id)
    body = Chapter(**_meta(ch), html=content.chapter_html(chapter_id),
                   prev=ids[i - 1] if i > 0 else None,
                   next=ids[i + 1] if i + 1 < len(ids) else None)
    return json.dumps(body.model_dump(), ensure_ascii=False, separators=(",", ":")).encode()


# public: a token is optional (it only marks the chapter as opened), so either way is declared
@router.get("/chapters/{chapter_id}", response_model=Chapter, responses=errors(404),
            openapi_extra={"security": [{}, {"HTTPBearer": []}]})
async def get_chapter(chapter_id: int, request: Request,
                      creds: HTTPAuthorizationCredentials | None = Depends(bearer)) -> Response:
    """The chapter with its HTML; opening it with a student token marks it as opened (within
    a fraction of a second; a best-effort record: visits of the last moment before the server
    stops may be lost)."""
    try:
        body = chapter_json(chapter_id)
    except KeyError:
        raise HTTPException(404, f"There is no chapter {chapter_id}; chapters are 0–9.") from None
    token = token_of(creds)
    if token:
        caller = cached_caller(request, token)
        if caller is None:   # not in the cache: one lookup on a worker thread
            caller = await run_in_threadpool(_look_up, request, token)
        if caller is not None:
            visit_recorder(request.app.state).add(caller.id, chapter_id)
    return Response(body, media_type="application/json")


def _look_up(request: Request, token: str):  # noqa: ANN202 - a Caller or None
    with request.app.state.db.engine.connect() as conn:
        return signed_in(request, conn, token)


# ---- visits, written in batches ----------------------------------------------------------------

def _insert_visits(conn: Connection, rows: list[dict]) -> None:
    insert = (sqlite.insert if conn.dialect.name == "sqlite" else postgresql.insert)(ChapterVisit)
    conn.execute(insert.on_conflict_do_nothing(), rows)


class VisitRecorder:
    """The chapters students opened, written in batches (``VISIT_FLUSH_S``): a class opening
    the next chapter together costs one commit, and no page waits for the database. Visits
    already stored (by this process) are remembered, so opening a chapter again costs nothing;
    readers of the progress add :meth:`pending` to what the database holds."""

    REMEMBER = 200_000

    def __init__(self, engine, every: float = VISIT_FLUSH_S):  # noqa: ANN001 - an Engine
        self.engine = engine
        self.every = every
        self.pending_visits: dict[tuple[str, int], object] = {}   # (student, chapter) → first at
        self._flushing: dict[tuple[str, int], object] = {}
        self.stored: set[tuple[str, int]] = set()
        self._task: asyncio.Future | None = None

    def add(self, student_id: str, chapter_id: int) -> None:
        key = (student_id, chapter_id)
        if key in self.stored or key in self.pending_visits or key in self._flushing:
            return
        self.pending_visits[key] = utcnow()
        if self._task is None or self._task.done():
            self._task = asyncio.ensure_future(self._flush_later())

    def pending(self, student_id: str | None = None) -> list[tuple[str, int]]:
        """Visits not yet written (of one student, or everyone's)."""
        keys = list(self._flushing) + list(self.pending_visits)
        return [k for k in keys if student_id is None or k[0] == student_id]

    async def _flush_later(self) -> None:
        await asyncio.sleep(self.every)
        await self.flush()

    async def flush(self) -> None:
        """Write what is pending now; a batch that fails is logged and dropped (a visit is a
        progress mark: better lost than retried forever, e.g. for a student removed)."""
        if self._flushing or not self.pending_visits:
            return
        self._flushing, self.pending_visits = self.pending_visits, {}
        rows = [{"student_id": s, "chapter_id": c, "first_at": at}
                for (s, c), at in self._flushing.items()]
        try:
            await run_in_threadpool(self._write, rows)
            if len(self.stored) > self.REMEMBER:
                self.stored.clear()
            self.stored.update(self._flushing)
        except Exception:
            log.exception("recording %d chapter visits failed; they are dropped", len(rows))
        finally:
            self._flushing = {}
        if self.pending_visits:
            self._task = asyncio.ensure_future(self._flush_later())

    def _write(self, rows: list[dict]) -> None:
        with self.engine.begin() as conn:
            _insert_visits(conn, rows)


def visit_recorder(state) -> VisitRecorder:  # noqa: ANN001 - the app's state
    """The app's one ``VisitRecorder`` (``app.state.visit_recorder``), made on first use."""
    recorder = getattr(state, "visit_recorder", None)
    if recorder is None:
        recorder = state.visit_recorder = VisitRecorder(state.db.engine)
    return recorder
