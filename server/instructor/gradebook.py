"""The gradebook CSV (SPEC §8): plain, or Canvas's import columns.

UTF-8 with a byte-order mark (so a spreadsheet reads the names right), RFC 4180 quoting and
CRLF line ends; a text cell that a spreadsheet would read as a formula (it begins with ``=``,
``+``, ``-``, ``@``, a tab or a carriage return) is prefixed with ``'``.
"""
from __future__ import annotations

import csv
import io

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


def rows(progress: list[dict]) -> list[dict]:
    """Per student of ``progress`` (:func:`~server.instructor.progress.class_progress`): quiz
    first-attempt marks (1/0), each lab's best score, and the total."""
    quiz_ids = [q.id for q in content.quizzes()]
    lab_ids = [lab.id for lab in sorted(registry().all(), key=lambda l: l.chapter)]
    out = []
    for s in progress:
        marks = {q: 1 if s["quizzes"].get(q, {}).get("first_correct") else 0 for q in quiz_ids}
        best = {lab: float(s["labs"][lab]["best"]) if lab in s["labs"] else 0.0 for lab in lab_ids}
        total = round(sum(marks.values()) + sum(best.values()), 4)
        out.append({"id": s["id"], "name": s["name"], "email": s["email"] or "",
                    "scores": {**marks, **best}, "total": total})
    return out


def _write(table: list[list]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\r\n", quoting=csv.QUOTE_MINIMAL)
    for row in table:
        writer.writerow([safe(c) for c in row])
    return "\ufeff" + buf.getvalue()


def plain(progress: list[dict]) -> str:
    ids = [i for i, _, _ in items()]
    table: list[list] = [["id", "name", "email", *ids, "total"]]
    for r in rows(progress):
        table.append([r["id"], r["name"], r["email"], *(r["scores"][i] for i in ids), r["total"]])
    return _write(table)


def canvas(progress: list[dict]) -> str:
    """Canvas's gradebook import: Student, ID, SIS User ID, SIS Login ID, Section, then one
    ``Title (id)`` column per item, a ``Points Possible`` row first."""
    its = items()
    table: list[list] = [["Student", "ID", "SIS User ID", "SIS Login ID", "Section",
                          *(f"{title} ({i})" for i, title, _ in its)],
                         ["Points Possible", "", "", "", "", *(p for _, _, p in its)]]
    for r in rows(progress):
        table.append([r["name"], r["id"], r["email"], r["email"], "",
                      *(r["scores"][i] for i, _, _ in its)])
    return _write(table)
