"""The whole class's progress in a handful of queries (no query per student)."""
from __future__ import annotations

import threading
from collections import defaultdict
from datetime import datetime, timezone
from typing import Any, Callable, Iterable, TypeVar

from sqlalchemy import Connection, String, cast, func, select, type_coerce
from sqlalchemy.orm import Session

from .. import content
from ..db import ChapterVisit, Database, QuizAttempt, SimRun, Student, Submission

T = TypeVar("T")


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
            correct = bool(correct)
            marks[quiz] = {"attempts": 1, "correct": correct, "first_choice": choice,
                           "first_correct": correct}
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


class ProgressCache:
    """What the dashboard reads of the class (``key``: the progress, the item analysis, the
    gradebooks), each kept while the database's :meth:`~server.db.Database.writes` count
    stands still: a dashboard polled by several tabs, and the gradebook read right after the
    roster, cost one set of statements until something is written. Nothing is kept where the
    count is unknown (PostgreSQL: other processes write too)."""

    def __init__(self) -> None:
        self._entries: dict[str, tuple[int, Any]] = {}
        self._lock = threading.RLock()   # a value may be made of another (the gradebook)

    def get(self, database: Database, compute: Callable[[], T], key: str = "progress") -> T:
        """The kept value of ``key``, or ``compute()`` (kept when the count is known)."""
        count = database.writes()        # taken before the statements: see Database.writes
        entry = self._entries.get(key)
        if count is not None and entry is not None and entry[0] == count:
            return entry[1]
        with self._lock:                 # one computation at a time; a second caller reuses it
            count = database.writes()
            entry = self._entries.get(key)
            if count is not None and entry is not None and entry[0] == count:
                return entry[1]
            value = compute()
            if count is not None:
                self._entries[key] = (count, value)
            return value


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


def first_choices(conn: Connection) -> list[tuple[str, int]]:
    """``(quiz_id, choice)`` of every student's first attempt at each quiz."""
    out: list[tuple[str, int]] = []
    last = None
    for sid, quiz, choice, _ in conn.execute(_ATTEMPTS):
        if (sid, quiz) != last:          # the first row of a student's quiz: its first attempt
            last = (sid, quiz)
            out.append((quiz, choice))
    return out


def item_analysis(db: Session, cache: ProgressCache | None = None,
                  database: Database | None = None) -> list[dict]:
    """Per quiz: how the first attempts split over the choices, with the key (kept in
    ``cache`` while nothing is written, like :func:`class_progress`)."""
    def compute() -> list[dict]:
        return _items(first_choices(db.connection()))
    return cache.get(database, compute, "items") if cache is not None and database is not None \
        else compute()


def _items(firsts: list[tuple[str, int]]) -> list[dict]:
    counts: dict[str, list[int]] = {q.id: [0] * len(q.choices) for q in content.quizzes()}
    for quiz, choice in firsts:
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
