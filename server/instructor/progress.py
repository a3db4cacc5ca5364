"""The whole class's progress in a handful of queries (no query per student)."""
from __future__ import annotations

import threading
from collections import defaultdict
from datetime import datetime, timezone
from typing import Callable, Iterable

from sqlalchemy import Connection, String, case, cast, func, select
from sqlalchemy.orm import Session

from .. import content
from ..db import ChapterVisit, Database, QuizAttempt, SimRun, Student, Submission


def first_attempts(db: Session):
    """``(student_id, quiz_id, choice, correct)`` of every student's first attempt per quiz."""
    first = (select(func.min(QuizAttempt.id).label("id"))
             .group_by(QuizAttempt.student_id, QuizAttempt.quiz_id).subquery())
    return db.execute(select(QuizAttempt.student_id, QuizAttempt.quiz_id, QuizAttempt.choice,
                             QuizAttempt.correct)
                      .join(first, first.c.id == QuizAttempt.id)).all()


def _utc(moment: datetime | None) -> datetime | None:
    """Times are stored in UTC; SQLite hands them back without their offset."""
    if moment is None or moment.tzinfo is not None:
        return moment
    return moment.replace(tzinfo=timezone.utc)


# built once: the dashboard polls these every few seconds
_STUDENTS = select(Student.id, Student.name, Student.email, Student.created_at,
                   Student.join_hash, Student.joined_at).order_by(Student.created_at, Student.id)
# a student's chapters as one text ("0,3,4"): a tenth of the rows to fetch
_VISITS = select(ChapterVisit.student_id,
                 func.aggregate_strings(cast(ChapterVisit.chapter_id, String), ",")) \
    .group_by(ChapterVisit.student_id)
_RUNS = select(SimRun.student_id, SimRun.sim_id, SimRun.runs)
# one statement, so one consistent snapshot while students keep answering
_AGG = (select(QuizAttempt.student_id, QuizAttempt.quiz_id, func.count().label("n"),
               func.max(case((QuizAttempt.correct, 1), else_=0)).label("ever"),
               func.min(QuizAttempt.id).label("first_id"))
        .group_by(QuizAttempt.student_id, QuizAttempt.quiz_id).subquery())
_QUIZZES = select(_AGG.c.student_id, _AGG.c.quiz_id, _AGG.c.n, _AGG.c.ever, QuizAttempt.choice,
                  QuizAttempt.correct).join(QuizAttempt, QuizAttempt.id == _AGG.c.first_id)
_LABS = select(Submission.student_id, Submission.lab_id, func.count(), func.max(Submission.score),
               func.max(Submission.created_at)).group_by(Submission.student_id, Submission.lab_id)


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
    for sid, quiz, n, ever, choice, correct in conn.execute(_QUIZZES):
        quizzes[sid][quiz] = {"attempts": n, "correct": bool(ever), "first_choice": choice,
                              "first_correct": bool(correct)}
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


class ProgressCache:
    """The stored progress of the class, kept while the database's :meth:`~server.db.Database.
    writes` count stands still: a dashboard polled by several tabs, and the gradebook read
    right after the roster, cost one set of statements until something is written. No cache
    where the count is unknown (PostgreSQL: other processes write too)."""

    def __init__(self) -> None:
        self._entry: tuple[int, list[dict]] | None = None
        self._lock = threading.Lock()

    def get(self, database: Database, compute: Callable[[], list[dict]]) -> list[dict]:
        """The cached progress, or ``compute()`` (kept when the count is known)."""
        count = database.writes()        # taken before the statements: see Database.writes
        entry = self._entry
        if count is not None and entry is not None and entry[0] == count:
            return entry[1]
        with self._lock:                 # one computation at a time; a second caller reuses it
            entry = self._entry
            if count is not None and entry is not None and entry[0] == count:
                return entry[1]
            count = database.writes()
            progress = compute()
            if count is not None:
                self._entry = (count, progress)
            return progress


def progress_cache(state) -> ProgressCache:  # noqa: ANN001 - the app's state
    """The app's :class:`ProgressCache` (``app.state.progress_cache``, made on first use)."""
    cache = getattr(state, "progress_cache", None)
    if cache is None:
        cache = state.progress_cache = ProgressCache()
    return cache


def class_progress(db: Session, unwritten_visits: Iterable[tuple[str, int]] = (),
                   cache: ProgressCache | None = None, database: Database | None = None
                   ) -> list[dict]:
    """One dict per student (registration order): identity and progress. ``unwritten_visits``:
    (student, chapter) opened but not written yet, taken before these statements run. With a
    ``cache`` (and its ``database``) the stored part may be a list other callers share: read
    it, do not change it."""
    unwritten = list(unwritten_visits)
    def compute() -> list[dict]:
        return stored_progress(db.connection())
    stored = cache.get(database, compute) if cache is not None and database is not None \
        else compute()
    return with_unwritten(stored, unwritten)


def item_analysis(db: Session) -> list[dict]:
    """Per quiz: how the first attempts split over the choices, with the key."""
    counts: dict[str, list[int]] = {q.id: [0] * len(q.choices) for q in content.quizzes()}
    for _, quiz, choice, _ in first_attempts(db):
        if quiz in counts and 0 <= choice < len(counts[quiz]):
            counts[quiz][choice] += 1
    out = []
    for q in content.quizzes():
        c = counts[q.id]
        n = sum(c)
        out.append({"id": q.id, "chapter": q.chapter, "question": q.question,
                    "choices": list(q.choices), "answer": q.answer, "first_attempts": n,
                    "counts": c, "shares": [round(x / n, 4) if n else 0.0 for x in c],
                    "correct_share": round(c[q.answer] / n, 4) if n else 0.0})
    return out
