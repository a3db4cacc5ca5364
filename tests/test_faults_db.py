"""Faults of the database under lab grading: locked by another program, or its disk full.
Either way the submission is answered 503 with what happened (never a 500), nothing of it is
half-written, and once the fault clears the next submission is stored as usual. Results
arriving together are committed together (one transaction), each still before its 201."""
from __future__ import annotations

import sqlite3
import threading

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import event

from tests.labs.conftest import FakeGrader, source

REF = source("mean-vs-mode", "reference.py")
URL = "/api/labs/mean-vs-mode/submissions"


@pytest.fixture
def api(app_factory, tmp_path):
    app = app_factory(database_url=f"sqlite:///{tmp_path / 'faults.db'}")
    with TestClient(app) as c:
        app.state.grader = FakeGrader()
        headers = {"Authorization": f"Bearer {c.post('/api/students', json={'name': 'F'}).json()['token']}"}
        yield c, headers, tmp_path / "faults.db"


def stored(path) -> int:
    with sqlite3.connect(path) as db:
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        return db.execute("SELECT count(*) FROM submissions").fetchone()[0]


def test_a_locked_database_is_a_clear_503_and_grading_resumes_when_it_clears(api):
    from server.routers.labs import result_writer
    client, headers, path = api
    result_writer(client.app.state.db).busy_seconds = 0.3
    other = sqlite3.connect(path, isolation_level=None)   # another program holds the write lock
    other.execute("BEGIN EXCLUSIVE")
    try:
        r = client.post(URL, json={"code": REF}, headers=headers)
    finally:
        other.execute("ROLLBACK")
        other.close()
    assert r.status_code == 503, r.text
    assert "busy" in r.json()["detail"] and "submit again" in r.json()["detail"]
    assert stored(path) == 0
    r = client.post(URL, json={"code": REF}, headers=headers)
    assert r.status_code == 201 and r.json()["score"] == r.json()["max_score"]
    assert stored(path) == 1


def test_a_full_disk_is_a_clear_503_nothing_half_written_and_service_resumes(api):
    client, headers, path = api
    engine = client.app.state.db.engine
    full = {"on": True}

    @event.listens_for(engine, "begin")
    def no_room(conn):  # SQLite refuses to grow the file: what a full disk looks like to it
        pages = conn.exec_driver_sql("PRAGMA page_count").scalar()
        conn.exec_driver_sql(f"PRAGMA max_page_count={pages if full['on'] else 1 << 30}")

    engine.pool.dispose()
    big = REF + "\n# " + "x" * 60_000 + "\n"         # a row that needs new pages
    r = client.post(URL, json={"code": big}, headers=headers)
    assert r.status_code == 503, r.text
    assert "disk is full" in r.json()["detail"] and "nothing was kept" in r.json()["detail"]
    assert client.get(URL, headers=headers).json() == []
    full["on"] = False
    r = client.post(URL, json={"code": big}, headers=headers)
    assert r.status_code == 201, r.text
    assert [s["id"] for s in client.get(URL, headers=headers).json()] == [r.json()["id"]]
    assert stored(path) == 1


def test_other_requests_on_a_full_disk_get_a_503_not_a_500(app_factory, tmp_path):
    app = app_factory(database_url=f"sqlite:///{tmp_path / 'full.db'}")
    with TestClient(app, raise_server_exceptions=False) as c:
        @event.listens_for(app.state.db.engine, "begin")
        def no_room(conn):
            pages = conn.exec_driver_sql("PRAGMA page_count").scalar()
            conn.exec_driver_sql(f"PRAGMA max_page_count={pages}")

        app.state.db.engine.pool.dispose()
        codes = {c.post("/api/students", json={"name": "N" * 200}).status_code for _ in range(60)}
    assert 500 not in codes and 503 in codes


def test_results_arriving_together_share_one_commit_each_before_its_answer(tmp_path):
    from server.db import Database, Student, Submission
    from server.labs.store import ResultWriter
    db = Database(f"sqlite:///{tmp_path / 'batch.db'}")
    db.init()
    with db.session() as s:
        s.add(Student(id="st", name="s", token_hash="h"))
        s.commit()
    writer = ResultWriter(db, Submission)
    hold, inside = threading.Event(), threading.Event()
    original = writer._commit

    def slow_first(rows):                # the first commit waits, so the rest gather
        if writer.commits == 0:
            inside.set()
            hold.wait(5)
        original(rows)

    writer._commit = slow_first
    row = dict(lab_id="l", student_id="st", code="", status="graded", score=1.0, max_score=1.0,
               result={})
    futures = [writer.store(id="r0", **row)]
    assert inside.wait(5)
    futures += [writer.store(id=f"r{i}", **row) for i in range(1, 10)]
    hold.set()
    for f in futures:
        assert f.result(timeout=10) is None
    assert writer.commits == 2            # the first alone, then the nine that waited, together
    with db.session() as s:
        assert s.query(Submission).count() == 10
    # one bad row (a duplicate id) fails alone; its neighbours in the batch are stored
    futures = [writer.store(id=i, **row) for i in ("r0", "n1", "n2")]
    outcomes = [f.exception(timeout=10) for f in futures]
    assert outcomes[0] is not None and outcomes[1:] == [None, None]
