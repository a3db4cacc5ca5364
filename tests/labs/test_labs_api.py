"""The labs' HTTP API (SPEC §4, §7): listing, submitting, results, and every refusal."""
from __future__ import annotations

import threading

import pytest
from fastapi.testclient import TestClient

from tests.labs.conftest import FakeGrader, source

REF = source("mean-vs-mode", "reference.py")


@pytest.fixture
def app(app_factory):
    return app_factory()


@pytest.fixture
def grader():
    return FakeGrader()


@pytest.fixture
def client(app, grader):
    with TestClient(app) as c:
        app.state.grader = grader          # the lifespan left it None (start_grader=False)
        yield c


def new_student(client, name="Ada"):
    r = client.post("/api/students", json={"name": name})
    assert r.status_code == 201
    return {"Authorization": f"Bearer {r.json()['token']}"}


@pytest.fixture
def ada(client):
    return new_student(client)


def submit(client, headers, code=REF, lab="mean-vs-mode"):
    return client.post(f"/api/labs/{lab}/submissions", json={"code": code}, headers=headers)


def test_list_labs_in_chapter_order(client):
    r = client.get("/api/labs")
    assert r.status_code == 200
    assert r.json() == [
        {"id": "dagger-aggregate", "title": "DAgger's aggregation step", "chapter": 2, "max_score": 10.0},
        {"id": "mean-vs-mode", "title": "The mean of two good swerves", "chapter": 3, "max_score": 10.0},
        {"id": "gail-reward", "title": "GAIL's discriminator and reward", "chapter": 6, "max_score": 10.0},
    ]


def test_lab_detail_has_instructions_and_starter_but_no_reference(client):
    body = client.get("/api/labs/gail-reward").json()
    assert set(body) == {"id", "title", "chapter", "max_score", "instructions", "starter_code",
                         "functions"}
    assert body["starter_code"] == source("gail-reward", "starter.py")
    assert body["functions"] == ["discriminator", "reward"]
    assert "log1p" not in str(body) and "suite" not in str(body)


def test_unknown_lab_is_404(client, ada):
    assert client.get("/api/labs/nope").status_code == 404
    r = submit(client, ada, lab="nope")
    assert r.status_code == 404 and "mean-vs-mode" in r.json()["detail"]


def test_submission_is_graded_stored_and_readable_by_its_owner(client, ada, app):
    r = submit(client, ada)
    assert r.status_code == 201
    result = r.json()
    assert set(result) >= {"id", "lab_id", "student_id", "status", "score", "max_score", "tests",
                           "execution_time", "created_at", "outcome"}
    assert result["status"] == "graded" and result["score"] == result["max_score"] == 10
    for t in result["tests"]:
        assert set(t) == {"name", "score", "max_score", "output", "visibility"}
    # durably stored before the 201: a fresh session sees it
    from server.db import Submission
    with app.state.db.session() as s:
        row = s.get(Submission, result["id"])
        assert row.score == 10 and row.code == REF and row.result["tests"] == result["tests"]
    got = client.get(f"/api/submissions/{result['id']}", headers=ada)
    assert got.status_code == 200
    assert got.json() == {**result, "code": REF}


def test_starter_submission_gets_partial_feedback(client, ada):
    starter = client.get("/api/labs/mean-vs-mode").json()["starter_code"]
    result = submit(client, ada, code=starter).json()
    assert result["status"] == "graded" and result["score"] < result["max_score"]
    assert any("first demo" in t["output"] for t in result["tests"])


def test_other_students_get_403_and_the_instructor_gets_the_result(client, ada):
    sid = submit(client, ada).json()["id"]
    bob = new_student(client, "Bob")
    r = client.get(f"/api/submissions/{sid}", headers=bob)
    assert r.status_code == 403 and "another student" in r.json()["detail"]
    r = client.get(f"/api/submissions/{sid}",
                   headers={"Authorization": "Bearer instructor-secret-for-tests"})
    assert r.status_code == 200 and r.json()["id"] == sid
    assert client.get(f"/api/submissions/{sid}").status_code == 401
    assert client.get("/api/submissions/nothing", headers=bob).status_code == 404


def test_history_lists_only_the_callers_own_newest_first(client, ada):
    first = submit(client, ada, code="def mean_action(:\n").json()
    second = submit(client, ada).json()
    bob = new_student(client, "Bob")
    submit(client, bob)
    mine = client.get("/api/labs/mean-vs-mode/submissions", headers=ada).json()
    assert [s["id"] for s in mine] == [second["id"], first["id"]]
    assert first["status"] == "error" and "code" not in mine[0]
    assert client.get("/api/labs/gail-reward/submissions", headers=ada).json() == []
    assert client.get("/api/labs/mean-vs-mode/submissions").status_code == 401


def test_submitting_needs_a_student_token(client):
    r = client.post("/api/labs/mean-vs-mode/submissions", json={"code": REF})
    assert r.status_code == 401 and "detail" in r.json()


@pytest.mark.parametrize("body", [{}, {"code": 3}, {"code": "x", "extra": 1}, [], "just text"])
def test_malformed_body_is_422_with_detail(client, ada, body):
    r = client.post("/api/labs/mean-vs-mode/submissions", json=body, headers=ada)
    assert r.status_code == 422 and isinstance(r.json()["detail"], str)


def test_code_over_64_kib_is_413_and_not_stored(client, ada):
    r = submit(client, ada, code="#" * (64 * 1024 + 1))
    assert r.status_code == 413 and "64 KiB" in r.json()["detail"]
    assert client.get("/api/labs/mean-vs-mode/submissions", headers=ada).json() == []


def test_grader_unavailable_is_503_with_what_to_do(client, ada, grader):
    grader.is_available = False
    r = submit(client, ada)
    assert r.status_code == 503
    assert "seccomp" in r.json()["detail"] and "/healthz" in r.json()["detail"]
    assert client.get("/api/labs/mean-vs-mode/submissions", headers=ada).json() == []


def test_no_grader_at_all_is_503(client, ada, app):
    app.state.grader = None
    r = submit(client, ada)
    assert r.status_code == 503 and "not stored" in r.json()["detail"]


def test_rate_limit_is_429_with_retry_after(app_factory, grader):
    app = app_factory(rate_limit_per_minute=2)
    with TestClient(app) as client:
        app.state.grader = grader
        ada = new_student(client)
        assert submit(client, ada).status_code == 201
        assert submit(client, ada).status_code == 201
        r = submit(client, ada)
        assert r.status_code == 429 and "limit is 2" in r.json()["detail"]
        assert 1 <= int(r.headers["Retry-After"]) <= 60
        assert submit(client, new_student(client, "Bob")).status_code == 201


def test_one_submission_in_flight_per_student(client, ada, grader):
    grader.gate = threading.Event()
    first = {}
    t = threading.Thread(target=lambda: first.update(r=submit(client, ada)))
    t.start()
    try:
        assert grader.entered.wait(5)
        r = submit(client, ada)
        assert r.status_code == 429 and "still being graded" in r.json()["detail"]
        assert r.headers["Retry-After"] == "1"
    finally:
        grader.gate.set()
        t.join(10)
    assert first["r"].status_code == 201
    assert submit(client, ada).status_code == 201


def test_bounded_queue_refuses_with_429():
    from server.labs.service import LabService, Refused
    service = LabService(rate_limit_per_minute=100, workers=1, max_waiting=2)
    admitted = [service.admit(f"s{i}", f"10.0.0.{i}") for i in range(3)]
    with pytest.raises(Refused) as e:
        service.admit("s3", "10.0.0.3")
    assert "busy" in e.value.detail and e.value.retry_after >= 1
    admitted[0].release()
    service.admit("s3", "10.0.0.3")
    service.shutdown()
