"""The whole class's progress in a handful of queries (no query per student)."""
from __future__ import annotations

from collections import defaultdict
from typing import Iterable

from sqlalchemy import case, func, select
from sqlalchemy.orm import Session

from .. import content
from ..db import ChapterVisit, QuizAttempt, SimRun, Student, Submission


def first_attempts(db: Session):
    """``(student_id, quiz_id, choice, correct)`` of every student's first attempt per quiz."""
    first = (select(func.min(QuizAttempt.id).label("id"))
             .group_by(QuizAttempt.student_id, QuizAttempt.quiz_id).subquery())
    return db.execute(select(QuizAttempt.student_id, QuizAttempt.quiz_id, QuizAttempt.choice,
                             QuizAttempt.correct)
                      .join(first, first.c.id == QuizAttempt.id)).all()


def class_progress(db: Session, unwritten_visits: Iterable[tuple[str, int]] = ()) -> list[dict]:
    """One dict per student (registration order): identity and progress. ``unwritten_visits``:
    (student, chapter) opened but not written yet, taken before these statements run."""
    unwritten = list(unwritten_visits)
    students = db.execute(select(Student.id, Student.name, Student.email, Student.created_at,
                                 Student.join_hash, Student.joined_at)
                          .order_by(Student.created_at, Student.id)).all()
    opened: dict[str, list[int]] = defaultdict(list)
    for sid, ch in db.execute(select(ChapterVisit.student_id, ChapterVisit.chapter_id)
                              .order_by(ChapterVisit.chapter_id)):
        opened[sid].append(ch)
    for sid, ch in unwritten:
        if ch not in opened[sid]:
            opened[sid].append(ch)
            opened[sid].sort()
    runs: dict[str, dict[str, int]] = defaultdict(dict)
    for sid, sim, n in db.execute(select(SimRun.student_id, SimRun.sim_id, SimRun.runs)):
        runs[sid][sim] = n
    quizzes: dict[str, dict[str, dict]] = defaultdict(dict)
    # one statement, so one consistent snapshot while students keep answering
    agg = (select(QuizAttempt.student_id, QuizAttempt.quiz_id, func.count().label("n"),
                  func.max(case((QuizAttempt.correct, 1), else_=0)).label("ever"),
                  func.min(QuizAttempt.id).label("first_id"))
           .group_by(QuizAttempt.student_id, QuizAttempt.quiz_id).subquery())
    for sid, quiz, n, ever, choice, correct in db.execute(
            select(agg.c.student_id, agg.c.quiz_id, agg.c.n, agg.c.ever, QuizAttempt.choice,
                   QuizAttempt.correct).join(QuizAttempt, QuizAttempt.id == agg.c.first_id)):
        quizzes[sid][quiz] = {"attempts": n, "correct": bool(ever), "first_choice": choice,
                              "first_correct": bool(correct)}
    labs: dict[str, dict[str, dict]] = defaultdict(dict)
    for sid, lab, n, best, last in db.execute(
            select(Submission.student_id, Submission.lab_id, func.count(),
                   func.max(Submission.score), func.max(Submission.created_at))
            .group_by(Submission.student_id, Submission.lab_id)):
        labs[sid][lab] = {"submissions": n, "best": best, "last_at": last}
    return [{"id": s.id, "name": s.name, "email": s.email, "created_at": s.created_at,
             "roster": s.join_hash is not None, "joined": s.join_hash is None or s.joined_at is not None,
             "chapters_opened": opened.get(s.id, []), "sim_runs": runs.get(s.id, {}),
             "quizzes": quizzes.get(s.id, {}), "labs": labs.get(s.id, {})}
            for s in students]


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
