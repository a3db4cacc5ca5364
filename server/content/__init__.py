"""The lecture's teaching content: metadata, chapter fragments and quizzes.

Everything is data on disk beside this module:

* ``lecture.toml`` — lecture-level metadata and the chapter table (SPEC §3);
* ``chapters/NN.html`` — one HTML fragment per chapter (no page shell, no script);
* ``quizzes.toml`` — one question per quiz, with the answer key and an explanation
  for every choice. The key never leaves the server: hand students ``Quiz.public()``.

Files are read and validated once (``functools.cache``); a malformed file fails loudly
on first use rather than serving half a lecture. Pure Python — no web framework here.
"""

from __future__ import annotations

import functools
import tomllib
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, model_validator

CONTENT_DIR = Path(__file__).resolve().parent
CHAPTERS_DIR = CONTENT_DIR / "chapters"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ChapterMeta(_Strict):
    id: int = Field(ge=0)
    slug: str = Field(pattern=r"^[a-z0-9]+(-[a-z0-9]+)*$")
    title: str = Field(min_length=1)
    summary: str = Field(min_length=1)
    """One sentence: what the chapter teaches."""
    sims: list[str] = []
    lab: str | None = None
    quiz: str | None = None


class Quiz(_Strict):
    id: str
    chapter: int = Field(ge=0)
    question: str = Field(min_length=1)
    choices: list[str] = Field(min_length=3, max_length=5)
    answer: int
    """Index into ``choices`` of the one correct choice. Server-side only."""
    explanations: list[str]
    """One per choice: why it is right, or which misconception it reflects."""

    @model_validator(mode="after")
    def _key_is_consistent(self) -> "Quiz":
        if not 0 <= self.answer < len(self.choices):
            raise ValueError(f"quiz {self.id}: answer {self.answer} is not a choice index")
        if len(self.explanations) != len(self.choices):
            raise ValueError(f"quiz {self.id}: one explanation per choice is required")
        return self

    def public(self) -> dict:
        """What a student may see: the question without its key or explanations."""
        return {
            "id": self.id,
            "chapter": self.chapter,
            "question": self.question,
            "choices": list(self.choices),
        }


class Lecture(_Strict):
    title: str
    subtitle: str
    course: str
    prerequisites: str


class _LectureFile(_Strict):
    lecture: Lecture
    chapters: list[ChapterMeta]

    @model_validator(mode="after")
    def _ids_are_contiguous(self) -> "_LectureFile":
        ids = [c.id for c in self.chapters]
        if sorted(ids) != list(range(len(ids))):
            raise ValueError(f"chapter ids must be 0..{len(ids) - 1} without gaps: {ids}")
        return self


class _QuizFile(_Strict):
    quizzes: list[Quiz]


@functools.cache
def _lecture_file() -> _LectureFile:
    with open(CONTENT_DIR / "lecture.toml", "rb") as f:
        return _LectureFile.model_validate(tomllib.load(f))


@functools.cache
def _quiz_file() -> _QuizFile:
    with open(CONTENT_DIR / "quizzes.toml", "rb") as f:
        data = _QuizFile.model_validate(tomllib.load(f))
    known = {c.id for c in chapters()}
    for q in data.quizzes:
        if q.chapter not in known:
            raise ValueError(f"quiz {q.id} names unknown chapter {q.chapter}")
    return data


def lecture() -> Lecture:
    return _lecture_file().lecture


@functools.cache
def chapters() -> list[ChapterMeta]:
    """The ten chapters, ordered by id. Treat the list as read-only."""
    return sorted(_lecture_file().chapters, key=lambda c: c.id)


def chapter(id: int) -> ChapterMeta:
    """The chapter with this id; ``KeyError`` if there is none."""
    for c in chapters():
        if c.id == id:
            return c
    raise KeyError(id)


@functools.cache
def chapter_html(id: int) -> str:
    """The chapter's HTML fragment; ``KeyError`` if the chapter is unknown."""
    meta = chapter(id)
    return (CHAPTERS_DIR / f"{meta.id:02d}.html").read_text(encoding="utf-8")


@functools.cache
def quizzes() -> list[Quiz]:
    """All quizzes, ordered by chapter then id. Treat the list as read-only."""
    return sorted(_quiz_file().quizzes, key=lambda q: (q.chapter, q.id))


def quiz(id: str) -> Quiz:
    """The quiz with this id; ``KeyError`` if there is none."""
    for q in quizzes():
        if q.id == id:
            return q
    raise KeyError(id)


__all__ = [
    "ChapterMeta",
    "Lecture",
    "Quiz",
    "chapter",
    "chapter_html",
    "chapters",
    "lecture",
    "quiz",
    "quizzes",
]
