"""The class as the dashboard reads it, kept up to date by folding in new rows (SQLite).

During a class something is written nearly always (visits, quiz answers, submissions), so a
view kept "until the next write" is almost never current. This one is kept per table instead
(:meth:`~server.db.Database.table_writes`): a table that only had rows added since the view was
read is read from the highest rowid seen on (a quiz answer costs the dashboard one new row,
not the class's three thousand); a table whose rows were changed or deleted (a rename, a roster
import or claim, a regrade, sim runs counted up) is read again in full; a table not written is
not read. Each student's dict is made again only when one of their rows changed, and each is
never changed once handed out (readers on other threads share them), so the JSON of the roster
and the gradebook's lines are kept per student too.

Why reading from the highest rowid is complete: this process is SQLite's only writer (as
:meth:`~server.db.Database.writes` assumes) and SQLite writes one transaction at a time, giving
a new row (the app never names a rowid) a rowid above every row the table holds. A row
committed after a read therefore has a higher rowid than every row that read saw, unless rows
were deleted, which counts as an edit: the table is read in full (nor does anything renumber
rowids: the server runs no VACUUM, which may). Each view is stamped with the
counts taken before its statements, so a write that lands while they run is read again next
time. PostgreSQL (several processes write; ids are committed out of order) keeps nothing: the
caller reads the class in full (:func:`~server.instructor.progress.stored_progress`).
"""
from __future__ import annotations

import bisect
import threading
from typing import Any, Callable

from pydantic_core import to_json
from sqlalchemy import Connection, bindparam, literal_column, select

from ..db import ANY_TABLE, ChapterVisit, Database, QuizAttempt, Student, Submission
from . import gradebook
from .progress import _RUNS, _raw, _utc, first_mark, items_of_counts, quiz_counts

ROWID: Any = literal_column("rowid")
AFTER: Any = bindparam("after")


def _after(columns: list, table: Any, rowid: Any = ROWID) -> tuple[Any, Any]:
    """The statements reading ``columns`` of ``table``: every row, and those after a rowid."""
    every = select(rowid, *columns).select_from(table).order_by(rowid)
    return every, every.where(rowid > AFTER)


_STUDENTS = _after([Student.id, Student.name, Student.email, _raw(Student.created_at),
                    Student.join_hash, _raw(Student.joined_at)], Student.__table__)
_VISITS = _after([ChapterVisit.student_id, ChapterVisit.chapter_id], ChapterVisit.__table__)
_ATTEMPTS = _after([QuizAttempt.student_id, QuizAttempt.quiz_id, QuizAttempt.choice,
                    QuizAttempt.correct], QuizAttempt.__table__, QuizAttempt.id)
_LABS = _after([Submission.student_id, Submission.lab_id, Submission.score,
                _raw(Submission.created_at)], Submission.__table__)

#: the tables the view reads
TABLES = ("students", "chapter_visits", "sim_runs", "quiz_attempts", "submissions")


class Snapshot:
    """One consistent state of the view: ``progress`` (one dict per student, registration
    order, as :func:`~server.instructor.progress.stored_progress` makes it) and the quiz item
    analysis. Read it, never change it."""

    __slots__ = ("progress", "items")

    def __init__(self, progress: list[dict], items: list[dict]) -> None:
        self.progress = progress
        self.items = items


class ClassView:
    """The dashboard's reads of one SQLite database, folded forward (see the module)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        #: a student's JSON, their plain and Canvas gradebook lines, kept per student
        self.json = Memo(to_json)
        self.plain_line = Memo(gradebook.plain_line)
        self.canvas_line = Memo(gradebook.canvas_line)
        #: texts of a whole snapshot's list (the gradebooks, the item analysis's JSON)
        self.texts = Whole()
        self._state: tuple[dict[str, tuple[int, int]], Snapshot] | None = None
        self._reset()

    def _reset(self) -> None:
        self._stamp: dict[str, tuple[int, int]] | None = None
        self._last: dict[str, int] = {}            # table → highest rowid read
        self._ident: dict[str, tuple] = {}         # student → their students row (raw)
        self._order: list[tuple[str, str]] = []    # (created_at text, id): SQLite's order
        self._opened: dict[str, list[int]] = {}
        self._runs: dict[str, dict[str, int]] = {}
        self._quizzes: dict[str, dict[str, dict]] = {}
        self._labs: dict[str, dict[str, dict]] = {}
        self._lab_last: dict[tuple[str, str], str] = {}   # (student, lab) → newest created text
        self._rows: dict[str, dict] = {}
        self._progress: list[dict] = []
        self._items: list[dict] = []
        self._counts: dict[str, list[int]] = quiz_counts(())   # quiz → first attempts per choice

    def snapshot(self, database: Database, conn: Callable[[], Connection]) -> Snapshot | None:
        """The view now (``conn()``: a connection to read with), or None where nothing can be
        kept (PostgreSQL)."""
        counts = database.table_writes()
        if counts is None:
            return None
        state = self._state
        if state is not None and state[0] == counts:
            return state[1]
        with self._lock:                  # one reader folds; the others wait and reuse it
            counts = database.table_writes() or {}
            state = self._state
            if state is not None and state[0] == counts:
                return state[1]
            try:
                snap = self._refresh(conn(), counts)
            except BaseException:
                self._reset()             # a fold cut short: start again from nothing
                self._state = None
                raise
            self._state = (counts, snap)
            return snap

    # ---- reading -------------------------------------------------------------------------

    def _how(self, counts: dict[str, tuple[int, int]], table: str) -> str | None:
        """"all", "new" (rows added only) or None (not written) for ``table`` since the stamp."""
        stamp = self._stamp
        if stamp is None or stamp.get(ANY_TABLE) != counts.get(ANY_TABLE):
            return "all"
        was, now = stamp.get(table, (0, 0)), counts.get(table, (0, 0))
        if was[1] != now[1]:
            return "all"
        return "new" if was[0] != now[0] else None

    def _rows_of(self, conn: Connection, table: str, statements: tuple, how: str) -> list:
        if how == "all":
            rows = list(conn.execute(statements[0]).all())
        else:
            rows = list(conn.execute(statements[1], {"after": self._last.get(table, 0)}).all())
        if rows:
            self._last[table] = rows[-1][0]
        elif how == "all":
            self._last[table] = 0
        return rows

    def _refresh(self, conn: Connection, counts: dict[str, tuple[int, int]]) -> Snapshot:
        dirty: set[str] = set()
        ordered = False
        how = {t: self._how(counts, t) for t in TABLES}
        if how["students"]:
            ordered = self._read_students(self._rows_of(conn, "students", _STUDENTS,
                                                        how["students"]), how["students"], dirty)
        if how["chapter_visits"]:
            self._read_visits(self._rows_of(conn, "chapter_visits", _VISITS,
                                            how["chapter_visits"]), how["chapter_visits"], dirty)
        if how["sim_runs"]:               # counted up in place: always read in full (small)
            self._read_runs(conn, dirty)
        items_changed = False
        if how["quiz_attempts"]:
            items_changed = self._read_attempts(self._rows_of(
                conn, "quiz_attempts", _ATTEMPTS, how["quiz_attempts"]), how["quiz_attempts"],
                dirty)
        if how["submissions"]:
            self._read_labs(self._rows_of(conn, "submissions", _LABS, how["submissions"]),
                            how["submissions"], dirty)
        self._stamp = counts
        dirty &= self._ident.keys()
        for sid in dirty:
            self._rows[sid] = self._row(sid)
        if dirty or ordered or self._state is None:
            self._progress = [self._rows[sid] for _, sid in self._order]
        if items_changed or self._state is None:
            self._items = items_of_counts(self._counts)
        return Snapshot(self._progress, self._items)

    def _row(self, sid: str) -> dict:
        _, name, email, created, join_hash, joined = self._ident[sid]
        return {"id": sid, "name": name, "email": email, "created_at": _utc(created),
                "roster": join_hash is not None, "joined": join_hash is None or joined is not None,
                "chapters_opened": self._opened.get(sid, []), "sim_runs": self._runs.get(sid, {}),
                "quizzes": self._quizzes.get(sid, {}), "labs": self._labs.get(sid, {})}

    def _read_students(self, rows: list, how: str, dirty: set[str]) -> bool:
        """Whether the order changed."""
        if how == "all":
            ident = {r[1]: tuple(r[1:]) for r in rows}
            dirty.update(sid for sid, row in ident.items() if self._ident.get(sid) != row)
            dirty.update(self._ident.keys() - ident.keys())
            for sid in self._ident.keys() - ident.keys():
                self._rows.pop(sid, None)
            self._ident = ident
            order = sorted((row[3], sid) for sid, row in ident.items())
            changed = order != self._order
            self._order = order
            return changed
        for r in rows:
            sid = r[1]
            self._ident[sid] = tuple(r[1:])
            bisect.insort(self._order, (r[4], sid))
            dirty.add(sid)
        return bool(rows)

    def _read_visits(self, rows: list, how: str, dirty: set[str]) -> None:
        new: dict[str, set[int]] = {}
        for _, sid, chapter in rows:
            new.setdefault(sid, set()).add(chapter)
        if how == "all":
            opened = {sid: sorted(chapters) for sid, chapters in new.items()}
            dirty.update(sid for sid in opened.keys() | self._opened.keys()
                         if opened.get(sid) != self._opened.get(sid))
            self._opened = opened
            return
        for sid, chapters in new.items():
            self._opened[sid] = sorted(chapters.union(self._opened.get(sid, ())))
            dirty.add(sid)

    def _read_runs(self, conn: Connection, dirty: set[str]) -> None:
        runs: dict[str, dict[str, int]] = {}
        for sid, sim, n in conn.execute(_RUNS):
            runs.setdefault(sid, {})[sim] = n
        dirty.update(sid for sid in runs.keys() | self._runs.keys()
                     if list(runs.get(sid, {}).items()) != list(self._runs.get(sid, {}).items()))
        self._runs = runs

    def _read_attempts(self, rows: list, how: str, dirty: set[str]) -> bool:
        """Fold attempts in id order (a student's first at a quiz comes first); whether any
        first attempt was added (the item analysis changes)."""
        old = self._quizzes
        if how == "all":
            self._quizzes, self._counts = {}, quiz_counts(())
        quizzes, counts = self._quizzes, self._counts
        copied: set[str] = set()
        new_key: set[str] = set()
        firsts = how == "all"
        for _, sid, quiz, choice, correct in rows:
            if sid not in copied:         # never change a dict handed out: copy it first
                copied.add(sid)
                quizzes[sid] = dict(quizzes.get(sid, {}))
            marks = quizzes[sid]
            mark = marks.get(quiz)
            if mark is None:
                marks[quiz] = first_mark(choice, correct)
                new_key.add(sid)
                firsts = True
                c = counts.get(quiz)       # the item analysis: first attempts per choice
                if c is not None and 0 <= choice < len(c):
                    c[choice] += 1
            else:
                marks[quiz] = {**mark, "attempts": mark["attempts"] + 1,
                               "correct": mark["correct"] or bool(correct)}
        for sid in new_key:               # the quizzes in SQLite's order, as a full read has them
            quizzes[sid] = dict(sorted(quizzes[sid].items()))
        dirty.update(_changed(how, quizzes, old, copied))
        return firsts

    def _read_labs(self, rows: list, how: str, dirty: set[str]) -> None:
        old = self._labs
        if how == "all":
            self._labs, self._lab_last = {}, {}
        labs, last = self._labs, self._lab_last
        copied: set[str] = set()
        new_key: set[str] = set()
        for _, sid, lab, score, created in rows:
            if sid not in copied:
                copied.add(sid)
                labs[sid] = dict(labs.get(sid, {}))
            marks = labs[sid]
            mark = marks.get(lab)
            if mark is None:
                last[sid, lab] = created
                marks[lab] = {"submissions": 1, "best": float(score), "last_at": _utc(created)}
                new_key.add(sid)
            else:
                newer = created is not None and (last[sid, lab] is None or created > last[sid, lab])
                if newer:
                    last[sid, lab] = created
                marks[lab] = {"submissions": mark["submissions"] + 1,
                              "best": max(mark["best"], float(score)),
                              "last_at": _utc(created) if newer else mark["last_at"]}
        for sid in new_key:
            labs[sid] = dict(sorted(labs[sid].items()))
        dirty.update(_changed(how, labs, old, copied))


def _changed(how: str, new: dict[str, dict], old: dict[str, dict], copied: set[str]) -> set[str]:
    """The students whose marks differ between ``old`` and ``new``: after a full read, those
    whose marks (in their order) are not what they were; after a fold, those it touched."""
    if how != "all":
        return copied
    return {sid for sid in new.keys() | old.keys()
            if list(new.get(sid, {}).items()) != list(old.get(sid, {}).items())}


def class_view(state) -> ClassView:  # noqa: ANN001 - the app's state
    """The app's :class:`ClassView` (``app.state.class_view``, made on first use)."""
    view = getattr(state, "class_view", None)
    if view is None:
        view = state.class_view = ClassView()
    return view


class Memo:
    """Text made of a student's dict (and of ``extra`` arguments), kept while the same dict
    object is current and the arguments are equal (the view never changes a dict it handed
    out, so the same object means the same text)."""

    def __init__(self, make: Callable[..., Any]) -> None:
        self._make = make
        self._kept: dict[str, tuple[dict, tuple, Any]] = {}

    def __call__(self, row: dict, *extra: Any) -> Any:
        kept = self._kept.get(row["id"])
        if kept is not None and kept[0] is row and kept[1] == extra:
            return kept[2]
        value = self._make(row, *extra)
        self._kept[row["id"]] = (row, extra, value)   # holds the dict: its id is not reused
        return value


class Whole:
    """Text made of a whole list (the progress, the item analysis), kept while the same list
    object is current."""

    def __init__(self) -> None:
        self._kept: dict[str, tuple[list, Any]] = {}

    def get(self, key: str, of: list, make: Callable[[], Any]) -> Any:
        kept = self._kept.get(key)
        if kept is not None and kept[0] is of:
            return kept[1]
        value = make()
        self._kept[key] = (of, value)
        return value


def students_json(head: dict, progress: list[dict],
                  student: Callable[[dict], bytes] = to_json) -> bytes:
    """``to_json({**head, "students": progress})`` (``students`` the last key of ``head``),
    each student's JSON made by ``student`` (e.g. kept per student: :attr:`ClassView.json`)."""
    empty = to_json({**head, "students": []})
    if not empty.endswith(b'"students":[]}'):
        raise ValueError("students must be the last key of the roster")
    return empty[:-2] + b",".join(student(s) for s in progress) + b"]}"
