"""The gradebook CSV (SPEC §8): plain, or Canvas's import columns.

UTF-8 with a byte-order mark (so a spreadsheet reads the names right), RFC 4180 quoting and
CRLF line ends; a text cell that a spreadsheet would read as a formula (it begins with ``=``,
``+``, ``-``, ``@``, a tab or a carriage return) is prefixed with ``'``.
"""
from __future__ import annotations

import csv
import io
from typing import Callable, Iterable

from .. import content
from ..labs.registry import registry

FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def safe(cell) -> str:
    """A cell as text that no spreadsheet evaluates."""
    if isinstance(cell, float):
        text = f"{cell:g}"
    else:
        text = str(cell)
    if isinstance(cell, str) and text.startswith(FORMULA_START):
        return "'" + text
    return text


def items() -> list[tuple[str, str, float]]:
    """``(id, title, points)`` of every graded item: each quiz (1 point), then each lab."""
    quizzes = [(q.id, f"Quiz {q.chapter}", 1.0) for q in content.quizzes()]
    labs = [(lab.id, lab.title, float(lab.max_score))
            for lab in sorted(registry().all(), key=lambda l: l.chapter)]
    return quizzes + labs


#: the ids of the quizzes and of the labs, in the gradebook's order
Ids = tuple[tuple[str, ...], tuple[str, ...]]


def ids() -> Ids:
    return (tuple(q.id for q in content.quizzes()),
            tuple(lab.id for lab in sorted(registry().all(), key=lambda l: l.chapter)))


def row(s: dict, quiz_ids: Iterable[str], lab_ids: Iterable[str]) -> dict:
    """One student of :func:`rows`."""
    marks = {q: 1 if s["quizzes"].get(q, {}).get("first_correct") else 0 for q in quiz_ids}
    best = {lab: float(s["labs"][lab]["best"]) if lab in s["labs"] else 0.0 for lab in lab_ids}
    total = round(sum(marks.values()) + sum(best.values()), 4)
    return {"id": s["id"], "name": s["name"], "email": s["email"] or "",
            "scores": {**marks, **best}, "total": total}


def rows(progress: list[dict]) -> list[dict]:
    """Per student of ``progress`` (:func:`~server.instructor.progress.class_progress`): quiz
    first-attempt marks (1/0), each lab's best score, and the total."""
    quiz_ids, lab_ids = ids()
    return [row(s, quiz_ids, lab_ids) for s in progress]


def _line(cells: list) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\r\n", quoting=csv.QUOTE_MINIMAL).writerow(
        [safe(c) for c in cells])
    return buf.getvalue()


def plain_head() -> str:
    return _line(["id", "name", "email", *(i for i, _, _ in items()), "total"])


def plain_line(s: dict, of: Ids) -> str:
    """A student's row of :func:`plain` (``s``: their progress, ``of``: :func:`ids`)."""
    quiz_ids, lab_ids = of
    r = row(s, quiz_ids, lab_ids)
    return _line([r["id"], r["name"], r["email"], *(r["scores"][i] for i in quiz_ids + lab_ids),
                  r["total"]])


def canvas_head() -> str:
    its = items()
    return _line(["Student", "ID", "SIS User ID", "SIS Login ID", "Section",
                  *(f"{title} ({i})" for i, title, _ in its)]) \
        + _line(["Points Possible", "", "", "", "", *(p for _, _, p in its)])


def canvas_line(s: dict, of: Ids) -> str:
    """A student's row of :func:`canvas`."""
    quiz_ids, lab_ids = of
    r = row(s, quiz_ids, lab_ids)
    return _line([r["name"], r["id"], r["email"], r["email"], "",
                  *(r["scores"][i] for i in quiz_ids + lab_ids)])


def plain(progress: list[dict], line: Callable[[dict, Ids], str] = plain_line) -> str:
    """One row per student: id, name, email, each item (:func:`items`), total. ``line``: how
    a student's row is made (e.g. kept per student)."""
    of = ids()
    return "\ufeff" + plain_head() + "".join([line(s, of) for s in progress])


def canvas(progress: list[dict], line: Callable[[dict, Ids], str] = canvas_line) -> str:
    """Canvas's gradebook import: Student, ID, SIS User ID, SIS Login ID, Section, then one
    ``Title (id)`` column per item, a ``Points Possible`` row first."""
    of = ids()
    return "\ufeff" + canvas_head() + "".join([line(s, of) for s in progress])
