"""The dashboard's class view (``server.instructor.classview``): kept per table on SQLite and
folded forward by rowid. It must equal the plain definition after any sequence of writes,
read only what a write touched, and never answer older than a write committed before the
read began — also while other threads write."""
from __future__ import annotations

import importlib
import random
import threading
from collections import Counter

import pytest
from sqlalchemy import delete, event, insert, select, update

from server import content
from server.db import ANY_TABLE, ChapterVisit, QuizAttempt, SimRun, Student, Submission, utcnow, \
    write_target
from server.instructor.classview import ClassView
from server.routers.chapters import visit_recorder
from server.routers.sims import _record_runs

_dashboard = importlib.import_module("tests.class.test_instructor_dashboard")
BOTH, INSTRUCTOR, REF = _dashboard.BOTH, _dashboard.INSTRUCTOR, _dashboard.REF
assert_dashboard_is_the_definition = _dashboard.assert_dashboard_is_the_definition
count_statements, seed_class = _dashboard.count_statements, _dashboard.seed_class


class Connections:
    """``conn()`` for :meth:`ClassView.snapshot`: a new connection each call, all closed by
    :meth:`close`."""

    def __init__(self, database) -> None:  # noqa: ANN001
        self.database = database
        self.opened: list = []

    def __call__(self):  # noqa: ANN204
        conn = self.database.engine.connect()
        self.opened.append(conn)
        return conn

    def close(self) -> None:
        for conn in self.opened:
            conn.close()


@pytest.mark.parametrize("sql, target", [
    ("INSERT INTO quiz_attempts (a) VALUES (?)", ("quiz_attempts", False)),
    ('INSERT INTO "students" (id) VALUES (?)', ("students", False)),
    ("insert or ignore into chapter_visits (a) values (?)", ("chapter_visits", False)),
    ("INSERT INTO chapter_visits (a) VALUES (?) ON CONFLICT DO NOTHING", ("chapter_visits", False)),
    ("INSERT INTO sim_runs (a) VALUES (?) ON CONFLICT (a) DO UPDATE SET runs = 1",
     ("sim_runs", True)),
    ("INSERT OR REPLACE INTO students (id) VALUES (?)", ("students", True)),
    ("REPLACE INTO students (id) VALUES (?)", ("students", True)),
    ("UPDATE submissions SET score=? WHERE id = ?", ("submissions", True)),
    ("UPDATE OR IGNORE students SET name=?", ("students", True)),
    ("DELETE FROM chapter_visits WHERE 1", ("chapter_visits", True)),
    ("  delete from `Students`", ("students", True)),
    ("INSERT INTO main.students VALUES (1)", (ANY_TABLE, True)),   # a form not recognised
])
def test_a_write_statement_names_its_table_and_whether_it_edits(sql, target):
    assert write_target(sql) == target


@BOTH
def test_writes_are_counted_per_table_as_adding_or_editing(client, database_url):
    database = client.app.state.db
    if database_url is not None:
        assert database.table_writes() is None            # PostgreSQL: unknown
        return
    before = database.table_writes()

    def moved() -> dict:
        now = database.table_writes()
        assert now is not None and before is not None
        return {t: (now[t][0] - before.get(t, (0, 0))[0], now[t][1] - before.get(t, (0, 0))[1])
                for t in now if now[t] != before.get(t)}
    with database.engine.begin() as conn:
        conn.execute(insert(Student).values(id="w1", name="W", token_hash="h" * 64))
        conn.execute(insert(QuizAttempt).values(student_id="w1", quiz_id="q0", choice=0,
                                                correct=True))
        conn.execute(insert(QuizAttempt).values(student_id="w1", quiz_id="q1", choice=0,
                                                correct=True))
        assert moved() == {}                               # not before the transaction ends
    assert moved() == {"students": (1, 0), "quiz_attempts": (1, 0)}   # one transaction each
    before = database.table_writes()
    with database.engine.begin() as conn:
        conn.execute(update(Student).where(Student.id == "w1").values(name="V"))
        conn.execute(insert(ChapterVisit).values(student_id="w1", chapter_id=1))
    assert moved() == {"students": (0, 1), "chapter_visits": (1, 0)}
    before = database.table_writes()
    with pytest.raises(RuntimeError), database.engine.begin() as conn:
        conn.execute(delete(ChapterVisit))
        raise RuntimeError("rolled back")
    assert moved() == {"chapter_visits": (0, 1)}           # counted: it may have landed


def reads(seen: list[str], table: str) -> list[str]:
    return [s for s in seen if f"FROM {table}" in s]


def test_a_read_folds_in_only_the_new_rows_of_the_tables_written(client):
    cls = seed_class(client, 12)
    paths = ("/api/instructor/students", "/api/instructor/quizzes",
             "/api/instructor/gradebook.csv", "/api/instructor/gradebook.csv?format=canvas")
    for path in paths:
        assert client.get(path, headers=INSTRUCTOR).status_code == 200
    seen = count_statements(client)
    # a quiz answer: its new rows only, nothing of the other tables
    assert client.post("/api/quizzes/q3/answers", json={"choice": 1},
                       headers=cls[0]["headers"]).status_code == 200
    seen.clear()
    for path in paths:
        assert client.get(path, headers=INSTRUCTOR).status_code == 200
    attempts = reads(seen, "quiz_attempts")
    assert len(attempts) == 1 and "WHERE quiz_attempts.id > ?" in attempts[0]
    assert not [s for t in ("students", "submissions", "chapter_visits", "sim_runs")
                for s in reads(seen, t)]
    # a visit written: the visits after the highest rowid seen
    assert client.get("/api/chapters/5", headers=cls[1]["headers"]).status_code == 200
    client.portal.call(visit_recorder(client.app.state).flush)
    seen.clear()
    for path in paths:
        assert client.get(path, headers=INSTRUCTOR).status_code == 200
    visits = reads(seen, "chapter_visits")
    assert len(visits) == 1 and "rowid > ?" in visits[0]
    assert not reads(seen, "quiz_attempts") and not reads(seen, "submissions")
    # a rename edits a row already read: the students again, in full, and only them
    assert client.patch("/api/me", json={"name": "Renamed"},
                        headers=cls[2]["headers"]).status_code == 200
    seen.clear()
    body = client.get("/api/instructor/students", headers=INSTRUCTOR).json()
    assert [s["name"] for s in body["students"] if s["id"] == cls[2]["id"]] == ["Renamed"]
    students = reads(seen, "students")
    assert len(students) == 1 and "rowid >" not in students[0]
    assert not reads(seen, "quiz_attempts")
    assert_dashboard_is_the_definition(client)


def test_a_write_landing_while_the_view_reads_is_read_the_next_time(client):
    cls = seed_class(client, 6)
    database = client.app.state.db
    view, conns = ClassView(), Connections(client.app.state.db)
    view.snapshot(database, conns)
    landed: list[int] = []

    def during(conn, cursor, statement, *args):  # noqa: ANN001
        if "FROM quiz_attempts" in statement and not landed:
            # commits after the statement took its snapshot (it has run its first step),
            # before the view takes the rows: this read does not see it
            with database.engine.begin() as other:
                landed.append(other.execute(insert(QuizAttempt).values(
                    student_id=cls[0]["id"], quiz_id="q9", choice=0, correct=False)
                    .returning(QuizAttempt.id)).scalar_one())
    with database.engine.begin() as conn:                 # what makes the view read attempts
        conn.execute(insert(QuizAttempt).values(student_id=cls[1]["id"], quiz_id="q9",
                                                choice=1, correct=True))
    event.listen(database.engine, "after_cursor_execute", during)
    try:
        snap = view.snapshot(database, conns)
    finally:
        event.remove(database.engine, "after_cursor_execute", during)
    assert landed and snap is not None
    seen = {s["id"]: s for s in snap.progress}[cls[0]["id"]]["quizzes"]
    assert "q9" not in seen                               # (what makes this test a test)
    snap = view.snapshot(database, conns)
    conns.close()
    assert snap is not None
    by_id = {s["id"]: s for s in snap.progress}
    assert by_id[cls[0]["id"]]["quizzes"]["q9"]["first_choice"] == 0
    assert by_id[cls[1]["id"]]["quizzes"]["q9"]["first_choice"] == 1


def test_concurrent_writers_never_make_a_read_older_than_their_acknowledged_writes(client):
    """Writer threads add attempts and submissions and count each one once committed; a
    reader notes the counts, then reads the view: the view holds at least those rows."""
    cls = seed_class(client, 10)
    database = client.app.state.db
    view, conns = ClassView(), Connections(client.app.state.db)
    done = {"attempts": 0, "submissions": 0}
    lock = threading.Lock()
    stop = threading.Event()
    failures: list[str] = []

    def total(snap) -> tuple[int, int]:  # noqa: ANN001
        return (sum(m["attempts"] for s in snap.progress for m in s["quizzes"].values()),
                sum(m["submissions"] for s in snap.progress for m in s["labs"].values()))
    with database.engine.connect() as conn:
        base = (conn.scalar(select(QuizAttempt.id).order_by(QuizAttempt.id.desc())) or 0,
                len(conn.execute(select(Submission.id)).all()))
    first = view.snapshot(database, conns)
    assert first is not None
    start = total(first)

    def writer(k: int) -> None:
        rng = random.Random(k)
        for i in range(60):
            sid = cls[rng.randrange(len(cls))]["id"]
            with database.engine.begin() as conn:
                if i % 3:
                    conn.execute(insert(QuizAttempt).values(
                        student_id=sid, quiz_id=f"q{rng.randrange(10)}", choice=rng.randrange(3),
                        correct=rng.random() < 0.5))
                else:
                    conn.execute(insert(Submission).values(
                        id=f"w{k}-{i}", lab_id="mean-vs-mode", student_id=sid, code="", result={},
                        status="graded", score=rng.random(), max_score=1.0, created_at=utcnow()))
            with lock:
                done["attempts" if i % 3 else "submissions"] += 1

    def reader() -> None:
        while not stop.is_set():
            with lock:
                acked = (done["attempts"], done["submissions"])
            snap = view.snapshot(database, conns)
            got = total(snap)
            if got[0] < start[0] + acked[0] or got[1] < start[1] + acked[1]:
                failures.append(f"read {got} after {acked} acknowledged (start {start})")
    threads = [threading.Thread(target=writer, args=(k,)) for k in range(3)]
    readers = [threading.Thread(target=reader) for _ in range(2)]
    for t in threads + readers:
        t.start()
    for t in threads:
        t.join()
    stop.set()
    for t in readers:
        t.join()
    assert not failures, failures[:3]
    assert base[0] > 0
    final = view.snapshot(database, conns)
    assert total(final) == (start[0] + 120, start[1] + 60)
    conns.close()
    assert_dashboard_is_the_definition(client)


@BOTH
def test_the_dashboard_equals_its_definition_through_a_random_class(client, database_url):
    """A seeded mix of every kind of write, the dashboard checked after each."""
    rng = random.Random(11)
    cls = seed_class(client, 15)
    state = client.app.state
    quizzes = content.quizzes()
    steps = 40 if database_url is None else 12
    for step in range(steps):
        who = cls[rng.randrange(len(cls))]
        kind = rng.choice(["answer", "answer", "answer", "submit", "visit", "flush", "run",
                           "join", "rename", "regrade", "delete"])
        if kind == "answer":
            q = rng.choice(quizzes)
            r = client.post(f"/api/quizzes/{q.id}/answers",
                            json={"choice": rng.randrange(len(q.choices))}, headers=who["headers"])
            assert r.status_code in (200, 429), r.text
        elif kind == "submit":
            r = client.post("/api/labs/mean-vs-mode/submissions", json={"code": REF},
                            headers=who["headers"])
            assert r.status_code in (201, 429), r.text
        elif kind == "visit":
            assert client.get(f"/api/chapters/{rng.randrange(10)}",
                              headers=who["headers"]).status_code == 200
        elif kind == "flush":
            client.portal.call(visit_recorder(state).flush)
        elif kind == "run":
            _record_runs(state.db.session, Counter({(who["id"], "road"): rng.randint(1, 3)}))
        elif kind == "join":
            body = client.post("/api/students", json={"name": f"New {step}"}).json()
            cls.append({"id": body["id"], "headers": {"Authorization": f"Bearer {body['token']}"}})
        elif kind == "rename":
            assert client.patch("/api/me", json={"name": f"=Name {step}"},
                                headers=who["headers"]).status_code == 200
        elif kind == "regrade":
            with state.db.session() as s:
                s.execute(update(Submission).where(Submission.student_id == who["id"])
                          .values(score=rng.random() * 10, regraded_at=utcnow()))
                s.commit()
        else:
            table = rng.choice([QuizAttempt, Submission, ChapterVisit, SimRun])
            with state.db.engine.begin() as conn:
                conn.execute(delete(table).where(table.student_id == who["id"]))
        assert_dashboard_is_the_definition(client)
