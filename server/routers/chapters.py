from fastapi import APIRouter, Depends, HTTPException
from pydantic import BaseModel
from sqlalchemy.orm import Session

from .. import content
from ..auth import optional_student
from ..db import ChapterVisit, Student, get_db
from .errors import errors

router = APIRouter(prefix="/api", tags=["chapters"], responses=errors(422))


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


# public: a token is optional (it only marks the chapter as opened), so either way is declared
@router.get("/chapters/{chapter_id}", response_model=Chapter, responses=errors(404),
            openapi_extra={"security": [{}, {"HTTPBearer": []}]})
def get_chapter(chapter_id: int, student: Student | None = Depends(optional_student),
                db: Session = Depends(get_db)) -> dict:
    """The chapter with its HTML; opening it with a student token marks it as opened."""
    try:
        ch = content.chapter(chapter_id)
    except KeyError:
        raise HTTPException(404, f"There is no chapter {chapter_id}; chapters are 0–9.") from None
    if student is not None and db.get(ChapterVisit, (student.id, chapter_id)) is None:
        db.add(ChapterVisit(student_id=student.id, chapter_id=chapter_id))
        db.commit()
    ids = [c.id for c in content.chapters()]
    i = ids.index(chapter_id)
    return {**_meta(ch), "html": content.chapter_html(chapter_id),
            "prev": ids[i - 1] if i > 0 else None,
            "next": ids[i + 1] if i + 1 < len(ids) else None}
