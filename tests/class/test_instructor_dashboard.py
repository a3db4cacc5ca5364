"""The instructor's dashboard reads (``/api/instructor/students`` and the gradebook CSV) give
exactly what the plain definition gives — per student ORM queries' worth of progress through
the response model — on a seeded class, and again after each kind of change lands: their
cheaper statements, the class view kept per table and folded forward by rowid
(``server.instructor.classview``), the JSON and gradebook lines kept per student must never
show a stale or different dashboard.

Their cost is measured, not tested: in-process CPU per request with 300 students
(``seed_class(client, 300)``), read twice with nothing written (kept), and after one quiz answer
or one visit written (folded), beside a request that does no work (e.g. a 404), medians of a
few dozen rounds."""
from __future__ import annotations

import csv
import io
import json
import random
from collections import Counter, defaultdict
from datetime import datetime, timedelta, timezone

import pytest
from pydantic import TypeAdapter
from sqlalchemy import case, delete, event, func, insert, select, update

from server import content
from server.auth import hash_token
from server.db import ChapterVisit, QuizAttempt, SimRun, Student, Submission, utcnow
from server.instructor import gradebook
from server.labs.registry import registry
from server.routers.chapters import visit_recorder
from server.routers.sims import _record_runs
from server.routers.instructor import QuizItems, Roster, _labs
from tests.labs.conftest import source

#: SQLite and PostgreSQL (the cache is kept on one, not on the other)
BOTH = pytest.mark.parametrize("database_url", ["sqlite", "postgresql"], indirect=True)

INSTRUCTOR = {"Authorization": "Bearer instructor-secret-for-tests"}
REF = source("mean-vs-mode", "reference.py")


def reference_progress(db, unwritten=()) -> list[dict]:
    """The dashboard's progress as first defined (before it was made cheap): kept here as
    the definition the endpoints are checked against."""
    unwritten = list(unwritten)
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


def reference_students_json(client) -> bytes:
    """What ``GET /api/instructor/students`` answered: the dict validated and written by its
    response model (FastAPI's own path)."""
    state = client.app.state
    with state.db.session() as db:
        body = {"join_code": state.join_code,
                "chapters": [{"id": c.id, "title": c.title, "sims": c.sims, "lab": c.lab,
                              "quiz": c.quiz} for c in content.chapters()],
                "labs": _labs(),
                "students": reference_progress(db, visit_recorder(state).pending())}
    model = Roster.model_validate(body)
    return model.model_dump_json().encode()


def reference_items_json(client) -> bytes:
    """What ``GET /api/instructor/quizzes`` answered: per quiz the first attempts' choices,
    each first attempt found by a join on its id."""
    with client.app.state.db.session() as db:
        first = (select(func.min(QuizAttempt.id).label("id"))
                 .group_by(QuizAttempt.student_id, QuizAttempt.quiz_id).subquery())
        firsts = db.execute(select(QuizAttempt.quiz_id, QuizAttempt.choice)
                            .join(first, first.c.id == QuizAttempt.id)).all()
    counts = {q.id: [0] * len(q.choices) for q in content.quizzes()}
    for quiz, choice in firsts:
        if quiz in counts and 0 <= choice < len(counts[quiz]):
            counts[quiz][choice] += 1
    out = []
    for q in content.quizzes():
        c, n = counts[q.id], sum(counts[q.id])
        out.append({"id": q.id, "chapter": q.chapter, "question": q.question,
                    "choices": list(q.choices), "answer": q.answer, "first_attempts": n,
                    "counts": c, "shares": [round(x / n, 4) if n else 0.0 for x in c],
                    "correct_share": round(c[q.answer] / n, 4) if n else 0.0})
    items = TypeAdapter(list[QuizItems])
    return items.dump_json(items.validate_python(out))


def same_json(got: bytes, want: bytes, database_url) -> None:
    """Equal JSON; on SQLite byte for byte. (PostgreSQL grouped a student's quizzes in no
    particular order, so there only the key order of an object may differ.)"""
    assert json.loads(got) == json.loads(want)
    if database_url is None:
        assert got == want


def reference_gradebook(client, fmt: str) -> str:
    """The gradebook as first written: the whole table through one csv writer."""
    with client.app.state.db.session() as db:
        progress = reference_progress(db)
    quiz_ids = [q.id for q in content.quizzes()]
    lab_ids = [lab.id for lab in sorted(registry().all(), key=lambda l: l.chapter)]
    its = gradebook.items()
    rows = []
    for s in progress:
        marks = {q: 1 if s["quizzes"].get(q, {}).get("first_correct") else 0 for q in quiz_ids}
        best = {lab: float(s["labs"][lab]["best"]) if lab in s["labs"] else 0.0 for lab in lab_ids}
        rows.append({"id": s["id"], "name": s["name"], "email": s["email"] or "",
                     "scores": {**marks, **best},
                     "total": round(sum(marks.values()) + sum(best.values()), 4)})
    if fmt == "canvas":
        table: list[list] = [["Student", "ID", "SIS User ID", "SIS Login ID", "Section",
                              *(f"{title} ({i})" for i, title, _ in its)],
                             ["Points Possible", "", "", "", "", *(p for _, _, p in its)]]
        table += [[r["name"], r["id"], r["email"], r["email"], "",
                   *(r["scores"][i] for i, _, _ in its)] for r in rows]
    else:
        table = [["id", "name", "email", *(i for i, _, _ in its), "total"]]
        table += [[r["id"], r["name"], r["email"], *(r["scores"][i] for i, _, _ in its),
                   r["total"]] for r in rows]
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\r\n", quoting=csv.QUOTE_MINIMAL)
    for row in table:
        writer.writerow([gradebook.safe(c) for c in row])
    return "\ufeff" + buf.getvalue()


def assert_dashboard_is_the_definition(client) -> None:
    url = client.app.state.settings.database_url
    for _ in range(2):                   # the second read may come from the cache
        r = client.get("/api/instructor/students", headers=INSTRUCTOR)
        assert r.status_code == 200 and r.headers["content-type"] == "application/json"
        same_json(r.content, reference_students_json(client), url)
        r = client.get("/api/instructor/quizzes", headers=INSTRUCTOR)
        assert r.status_code == 200
        same_json(r.content, reference_items_json(client), url)
        for fmt in ("plain", "canvas"):
            r = client.get(f"/api/instructor/gradebook.csv?format={fmt}", headers=INSTRUCTOR)
            assert r.status_code == 200
            assert r.content.decode("utf-8") == reference_gradebook(client, fmt)


def seed_class(client, n: int = 40) -> list[dict]:
    """``n`` students with tokens ``token-<i>``: some from a roster (joined or not), with
    visits, sim runs, several quiz attempts and submissions with awkward scores and times."""
    rng = random.Random(7)
    quizzes = content.quizzes()
    labs = [lab.id for lab in registry().all()]
    sims = [s for c in content.chapters() for s in c.sims]
    start = datetime(2026, 3, 1, 9, 0, 0, 123456, tzinfo=timezone.utc)
    students = []
    for i in range(n):
        roster = i % 5 == 0
        students.append({"id": f"s{i:03d}", "name": f"Stüdent {i} =1+1" if i % 7 else f"Ada {i}",
                         "email": f"s{i}@example.org" if roster or i % 3 == 0 else None,
                         "token_hash": hash_token(f"token-{i}"),
                         # two share a moment: the order falls back to the id
                         "created_at": start + timedelta(seconds=i // 2 * 3, microseconds=i % 2),
                         "join_hash": hash_token(f"code-{i}") if roster else None,
                         "joined_at": start + timedelta(minutes=5) if roster and i % 2 else None})
    with client.app.state.db.engine.begin() as conn:
        conn.execute(insert(Student), students)
        conn.execute(insert(ChapterVisit), [
            {"student_id": s["id"], "chapter_id": c.id, "first_at": start}
            for s in students for c in content.chapters() if rng.random() < 0.6])
        conn.execute(insert(SimRun), [
            {"student_id": s["id"], "sim_id": sim, "runs": rng.randint(1, 9), "last_at": start}
            for s in students for sim in sims if rng.random() < 0.4])
        attempts = []
        for s in students:
            for q in quizzes:
                for _ in range(rng.choice([0, 1, 1, 2, 3])):
                    choice = rng.randrange(len(q.choices))
                    attempts.append({"student_id": s["id"], "quiz_id": q.id, "choice": choice,
                                     "correct": choice == q.answer, "created_at": start})
        rng.shuffle(attempts)            # the first attempt is the lowest id, not the first row
        conn.execute(insert(QuizAttempt), attempts)
        conn.execute(insert(Submission), [
            {"id": f"{s['id']}-{lab}-{k}", "lab_id": lab, "student_id": s["id"], "code": "pass",
             "status": "graded", "score": rng.choice([0.0, 1.0, 2 / 3, 9.999999999999998, 10.0]),
             "max_score": 10.0, "result": {},
             "created_at": start + timedelta(seconds=rng.randint(0, 3000), microseconds=rng.randint(0, 999999))}
            for s in students for lab in labs for k in range(rng.choice([0, 1, 2, 3]))])
    return [{"id": s["id"], "headers": {"Authorization": f"Bearer token-{i}"}}
            for i, s in enumerate(students)]


@BOTH
def test_the_dashboard_equals_its_definition_after_every_kind_of_change(client):
    cls = seed_class(client)
    assert_dashboard_is_the_definition(client)
    ada, bob = cls[1], cls[2]
    # a quiz answer (a first one, then another: the first choice stays)
    for choice in (1, 0):
        r = client.post("/api/quizzes/q2/answers", json={"choice": choice}, headers=ada["headers"])
        assert r.status_code == 200, r.text
        assert_dashboard_is_the_definition(client)
    # a submission, graded
    r = client.post("/api/labs/mean-vs-mode/submissions", json={"code": REF}, headers=bob["headers"])
    assert r.status_code == 201, r.text
    assert_dashboard_is_the_definition(client)
    # a visit: not written yet, then written
    assert client.get("/api/chapters/9", headers=bob["headers"]).status_code == 200
    assert visit_recorder(client.app.state).pending()
    assert_dashboard_is_the_definition(client)
    client.portal.call(visit_recorder(client.app.state).flush)
    assert_dashboard_is_the_definition(client)
    # a rename, a roster student joining by their link, a new student, a roster import
    assert client.patch("/api/me", json={"name": "Bob B."}, headers=bob["headers"]).status_code == 200
    assert_dashboard_is_the_definition(client)
    r = client.post("/api/students", json={"name": "x", "join_code": "code-0"})
    assert r.status_code == 201, r.text
    assert_dashboard_is_the_definition(client)
    assert client.post("/api/students", json={"name": "Newcomer"}).status_code == 201
    assert_dashboard_is_the_definition(client)
    r = client.post("/api/instructor/roster", content="name,email\nEve,eve@example.org\n",
                    headers={**INSTRUCTOR, "Content-Type": "text/csv"})
    assert r.status_code == 201, r.text
    assert_dashboard_is_the_definition(client)
    # a score changed in place (as a regrade stores it)
    with client.app.state.db.session() as s:
        s.execute(update(Submission).where(Submission.student_id == ada["id"])
                  .values(score=0.1, regraded_at=utcnow()))
        s.commit()
    assert_dashboard_is_the_definition(client)
    # sim runs: a first run of a sim, then counted up in place
    for _ in range(2):
        _record_runs(client.app.state.db.session, Counter({(ada["id"], "road"): 2}))
        assert_dashboard_is_the_definition(client)
    # the newcomer's first answer and submission (a student the view added row by row)
    newcomer = client.post("/api/students", json={"name": "Late"}).json()
    late = {"Authorization": f"Bearer {newcomer['token']}"}
    assert client.post("/api/quizzes/q0/answers", json={"choice": 2}, headers=late).status_code == 200
    assert client.post("/api/labs/mean-vs-mode/submissions", json={"code": REF},
                       headers=late).status_code == 201
    assert_dashboard_is_the_definition(client)
    # rows deleted: a submission (its student's best falls back), an attempt (the first choice
    # moves to the next), a visit, a student's sim runs
    with client.app.state.db.engine.begin() as conn:
        best = conn.execute(select(Submission.id).where(Submission.student_id == bob["id"])
                            .order_by(Submission.score.desc())).scalars().first()
        conn.execute(delete(Submission).where(Submission.id == best))
    assert_dashboard_is_the_definition(client)
    with client.app.state.db.engine.begin() as conn:
        first = conn.scalar(select(func.min(QuizAttempt.id)).where(QuizAttempt.student_id == ada["id"]))
        conn.execute(delete(QuizAttempt).where(QuizAttempt.id == first))
    assert_dashboard_is_the_definition(client)
    with client.app.state.db.engine.begin() as conn:
        conn.execute(delete(ChapterVisit).where(ChapterVisit.student_id == bob["id"]))
        conn.execute(delete(SimRun).where(SimRun.student_id == ada["id"]))
    assert_dashboard_is_the_definition(client)
    # a student removed with all their rows
    gone = cls[3]["id"]
    with client.app.state.db.engine.begin() as conn:
        for table in (ChapterVisit, SimRun, QuizAttempt, Submission):
            conn.execute(delete(table).where(table.student_id == gone))
        conn.execute(delete(Student).where(Student.id == gone))
    assert_dashboard_is_the_definition(client)


def count_statements(client):
    seen: list[str] = []

    def before(conn, cursor, statement, *args):  # noqa: ANN001
        seen.append(statement)
    event.listen(client.app.state.db.engine, "before_cursor_execute", before)
    return seen


@BOTH
def test_the_progress_is_read_again_only_after_a_write(client, database_url):
    cls = seed_class(client, 5)
    paths = ("/api/instructor/students", "/api/instructor/gradebook.csv",
             "/api/instructor/gradebook.csv?format=canvas", "/api/instructor/quizzes")
    for path in paths:
        client.get(path, headers=INSTRUCTOR)
    seen = count_statements(client)
    for path in paths:
        assert client.get(path, headers=INSTRUCTOR).status_code == 200
    reads = [s for s in seen if "quiz_attempts" in s]
    if database_url is None:             # SQLite: this process writes alone; kept
        assert reads == []
    else:                                # PostgreSQL: other processes write too; never kept
        assert len(reads) == len(paths)
    seen.clear()
    r = client.post("/api/quizzes/q0/answers", json={"choice": 0}, headers=cls[0]["headers"])
    assert r.status_code == 200
    seen.clear()
    body = client.get("/api/instructor/students", headers=INSTRUCTOR).json()
    assert [s for s in seen if "quiz_attempts" in s]
    assert body["students"][0]["quizzes"]["q0"]["attempts"] >= 1


@BOTH
def test_the_write_count_moves_after_a_commit_only(client, database_url):
    database = client.app.state.db
    before = database.writes()
    if database_url is not None:
        assert before is None
        return
    with database.engine.connect() as conn:
        conn.execute(select(Student.id)).all()
    assert database.writes() == before
    with database.engine.begin() as conn:
        conn.execute(insert(Student).values(id="w1", name="W", token_hash="h" * 64))
        assert database.writes() == before          # not before the commit
    assert database.writes() == before + 1
