"""The whole class's progress in a handful of queries (no query per student)."""
from __future__ import annotations

from collections import defaultdict
from datetime import datetime, timezone
from typing import Iterable

from sqlalchemy import Connection, String, cast, func, select, type_coerce
from sqlalchemy.orm import Session

from .. import content
from ..db import ChapterVisit, QuizAttempt, SimRun, Student, Submission


def _utc(moment: datetime | str | None) -> datetime | None:
    """A stored time with its UTC offset. SQLite hands it back as text without one (read as
    text here: ``fromisoformat`` costs a fraction of the type's own parsing), PostgreSQL as a
    datetime."""
    if isinstance(moment, str):
        moment = datetime.fromisoformat(moment)
    if moment is None or moment.tzinfo is not None:
        return moment
    return moment.replace(tzinfo=timezone.utc)


def _raw(column):  # noqa: ANN001, ANN202 - a column expression
    """``column`` as the driver gives it (no conversion of each value by its type)."""
    return type_coerce(column, String)


# built once: the dashboard polls these every few seconds
_STUDENTS = select(Student.id, Student.name, Student.email, _raw(Student.created_at),
                   Student.join_hash, _raw(Student.joined_at)) \
    .order_by(Student.created_at, Student.id)
# a student's chapters as one text ("0,3,4"): a tenth of the rows to fetch
_VISITS = select(ChapterVisit.student_id,
                 func.aggregate_strings(cast(ChapterVisit.chapter_id, String), ",")) \
    .group_by(ChapterVisit.student_id)
_RUNS = select(SimRun.student_id, SimRun.sim_id, SimRun.runs)
# every attempt in the order given (the first of a student's quiz comes first): one statement,
# so one consistent snapshot while students keep answering, and no join to find the first
_ATTEMPTS = select(QuizAttempt.student_id, QuizAttempt.quiz_id, QuizAttempt.choice,
                   QuizAttempt.correct).order_by(QuizAttempt.student_id, QuizAttempt.quiz_id,
                                                 QuizAttempt.id)
_LABS = select(Submission.student_id, Submission.lab_id, func.count(), func.max(Submission.score),
               _raw(func.max(Submission.created_at))) \
    .group_by(Submission.student_id, Submission.lab_id)


def first_mark(choice: int, correct) -> dict:
    """A student's mark for a quiz after their first attempt at it."""
    correct = bool(correct)
    return {"attempts": 1, "correct": correct, "first_choice": choice, "first_correct": correct}


def stored_progress(conn: Connection) -> list[dict]:
    """:func:`class_progress` of what the database holds (plain rows, no ORM objects)."""
    opened = {sid: sorted(map(int, chapters.split(","))) for sid, chapters in conn.execute(_VISITS)}
    runs: dict[str, dict[str, int]] = {}
    for sid, sim, n in conn.execute(_RUNS):
        got_runs = runs.get(sid)
        if got_runs is None:
            runs[sid] = {sim: n}
        else:
            got_runs[sim] = n
    quizzes: dict[str, dict[str, dict]] = defaultdict(dict)
    for sid, quiz, choice, correct in conn.execute(_ATTEMPTS):
        marks = quizzes[sid]
        mark = marks.get(quiz)
        if mark is None:
            marks[quiz] = first_mark(choice, correct)
        else:
            mark["attempts"] += 1
            if correct:
                mark["correct"] = True
    labs: dict[str, dict[str, dict]] = defaultdict(dict)
    for sid, lab, n, best, last in conn.execute(_LABS):
        labs[sid][lab] = {"submissions": n, "best": float(best), "last_at": _utc(last)}
    return [{"id": sid, "name": name, "email": email, "created_at": _utc(created),
             "roster": join_hash is not None, "joined": join_hash is None or joined is not None,
             "chapters_opened": opened.get(sid, []), "sim_runs": runs.get(sid, {}),
             "quizzes": quizzes.get(sid, {}), "labs": labs.get(sid, {})}
            for sid, name, email, created, join_hash, joined in conn.execute(_STUDENTS)]


def with_unwritten(progress: list[dict], unwritten: Iterable[tuple[str, int]]) -> list[dict]:
    """``progress`` with the chapters of ``unwritten`` visits added (new dicts where they
    change anything: ``progress`` may be a cached list that other requests read too)."""
    extra: dict[str, set[int]] = defaultdict(set)
    for sid, ch in unwritten:
        extra[sid].add(ch)
    if not extra:
        return progress
    out = []
    for s in progress:
        more = extra.get(s["id"])
        if more and not more.issubset(s["chapters_opened"]):
            s = {**s, "chapters_opened": sorted(set(s["chapters_opened"]) | more)}
        out.append(s)
    return out


def class_progress(db: Session, unwritten_visits: Iterable[tuple[str, int]] = ()) -> list[dict]:
    """One dict per student (registration order): identity and progress, read in full.
    ``unwritten_visits``: (student, chapter) opened but not written yet, taken before these
    statements run. (The server reads through :class:`~.classview.ClassView` where it can.)"""
    unwritten = list(unwritten_visits)
    return with_unwritten(stored_progress(db.connection()), unwritten)


def first_choices(conn: Connection) -> list[tuple[str, int]]:
    """``(quiz_id, choice)`` of every student's first attempt at each quiz."""
    out: list[tuple[str, int]] = []
    last = None
    for sid, quiz, choice, _ in conn.execute(_ATTEMPTS):
        if (sid, quiz) != last:          # the first row of a student's quiz: its first attempt
            last = (sid, quiz)
            out.append((quiz, choice))
    return out


def item_analysis(db: Session) -> list[dict]:
    """Per quiz: how the first attempts split over the choices, with the key (read in full)."""
    return items_of_counts(quiz_counts(first_choices(db.connection())))


def quiz_counts(firsts: Iterable[tuple[str, int]]) -> dict[str, list[int]]:
    """Per quiz of the course, the first attempts ``(quiz_id, choice)`` per choice."""
    counts: dict[str, list[int]] = {q.id: [0] * len(q.choices) for q in content.quizzes()}
    for quiz, choice in firsts:
        c = counts.get(quiz)
        if c is not None and 0 <= choice < len(c):
            c[choice] += 1
    return counts


def items_of_counts(counts: dict[str, list[int]]) -> list[dict]:
    """The item analysis of :func:`quiz_counts` (its lists copied: they may be counted on)."""
    out = []
    for q in content.quizzes():
        c = counts[q.id]
        n = sum(c)
        out.append({"id": q.id, "chapter": q.chapter, "question": q.question,
                    "choices": list(q.choices), "answer": q.answer, "first_attempts": n,
                    "counts": list(c), "shares": [round(x / n, 4) if n else 0.0 for x in c],
                    "correct_share": round(c[q.answer] / n, 4) if n else 0.0})
    return out
