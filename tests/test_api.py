"""HTTP API (SPEC §4): chapters, quizzes, students, health, and the error contract."""
from __future__ import annotations

import os
import stat


def test_healthz_answers_at_once_with_grader_and_models(client):
    r = client.get("/healthz")
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "ok"
    assert "available" in body["grader"] and "models" in body


def test_openapi_docs_are_served(client):
    assert client.get("/docs").status_code == 200
    paths = client.get("/openapi.json").json()["paths"]
    assert "/api/chapters" in paths and "/api/quizzes/{quiz_id}/answers" in paths


def test_chapters_list_ten_in_spec_order(client):
    chapters = client.get("/api/chapters").json()
    assert [c["id"] for c in chapters] == list(range(10))
    assert {c["id"]: c["sims"] for c in chapters if c["sims"]} == {
        0: ["road"], 2: ["bounds"], 3: ["rock"], 4: ["wind"], 5: ["gail"], 7: ["denoise"], 8: ["bench"]}
    assert {c["id"]: c["lab"] for c in chapters if c["lab"]} == {
        2: "dagger-aggregate", 3: "mean-vs-mode", 6: "gail-reward"}
    assert [c["quiz"] for c in chapters] == [f"q{i}" for i in range(8)] + [None, None]
    for c in chapters:
        assert set(c) >= {"id", "title", "sims", "lab", "quiz"}


def test_chapter_has_html_and_neighbours(client):
    ch = client.get("/api/chapters/0").json()
    assert ch["id"] == 0 and ch["prev"] is None and ch["next"] == 1
    assert 'data-sim="road"' in ch["html"]
    assert client.get("/api/chapters/9").json()["next"] is None


def test_unknown_chapter_is_404_with_detail(client):
    r = client.get("/api/chapters/42")
    assert r.status_code == 404 and "chapter" in r.json()["detail"]


def test_quizzes_come_without_their_key(client):
    quizzes = client.get("/api/quizzes").json()
    assert len(quizzes) == 8
    for q in quizzes:
        assert set(q) == {"id", "chapter", "question", "choices"}
        assert 3 <= len(q["choices"]) <= 5


def test_answering_needs_a_student(client):
    r = client.post("/api/quizzes/q0/answers", json={"choice": 0})
    assert r.status_code == 401 and "token" in r.json()["detail"]
    r = client.post("/api/quizzes/q0/answers", json={"choice": 0},
                    headers={"Authorization": "Bearer forged"})
    assert r.status_code == 401


def test_every_choice_is_explained_and_exactly_one_is_correct(client, student):
    for q in client.get("/api/quizzes").json():
        results = [client.post(f"/api/quizzes/{q['id']}/answers", json={"choice": i},
                               headers=student["headers"]).json()
                   for i in range(len(q["choices"]))]
        assert sum(r["correct"] for r in results) == 1, q["id"]
        assert all(len(r["explanation"]) > 40 for r in results)
        assert [r["attempt"] for r in results] == list(range(1, len(q["choices"]) + 1))


def test_bad_quiz_answers_are_refused(client, student):
    h = student["headers"]
    assert client.post("/api/quizzes/q0/answers", json={"choice": 99}, headers=h).status_code == 422
    assert client.post("/api/quizzes/q0/answers", json={"choice": "1"}, headers=h).status_code == 422
    assert client.post("/api/quizzes/q0/answers", json={}, headers=h).status_code == 422
    r = client.post("/api/quizzes/q0/answers", content=b"{oops", headers={**h, "content-type": "application/json"})
    assert r.status_code == 422 and isinstance(r.json()["detail"], str)
    assert client.post("/api/quizzes/zz/answers", json={"choice": 0}, headers=h).status_code == 404


def test_students_get_random_tokens_stored_hashed(client, app_factory):
    a = client.post("/api/students", json={"name": "A"}).json()
    b = client.post("/api/students", json={"name": "B"}).json()
    assert a["token"] != b["token"] and len(a["token"]) >= 22  # ≥ 128 bits, URL-safe
    from sqlalchemy import select

    from server.db import Student
    with client.app.state.db.session() as s:
        stored = s.scalars(select(Student.token_hash)).all()
    assert a["token"] not in stored and len(stored[0]) == 64


def test_me_reports_progress_that_survives(client, student):
    h = student["headers"]
    client.get("/api/chapters/3", headers=h)
    client.post("/api/quizzes/q3/answers", json={"choice": 0}, headers=h)
    me = client.get("/api/me", headers=h).json()
    assert me["name"] == "Ada"
    assert me["progress"]["chapters_opened"] == [3]
    q3 = me["progress"]["quizzes"]["q3"]
    assert q3["attempts"] == 1 and q3["last_choice"] == 0 and q3["explanation"]


def test_student_name_is_validated(client):
    assert client.post("/api/students", json={"name": ""}).status_code == 422
    assert client.post("/api/students", json={"name": "x" * 500}).status_code == 422


def test_oversize_body_is_413(client, student):
    r = client.post("/api/quizzes/q0/answers", content=b"x" * (2 * 1024 * 1024),
                    headers={**student["headers"], "content-type": "application/json"})
    assert r.status_code == 413 and "KiB" in r.json()["detail"]


def test_unknown_path_is_404_with_a_hint(client):
    r = client.get("/api/nothing")
    assert r.status_code == 404 and "/docs" in r.json()["detail"]


def test_instructor_token_is_generated_with_mode_0600(app_factory, tmp_path, monkeypatch):
    from fastapi.testclient import TestClient
    monkeypatch.delenv("LECTURE_INSTRUCTOR_TOKEN", raising=False)
    app = app_factory(instructor_token=None, data_dir=tmp_path / "fresh")
    with TestClient(app):
        path = tmp_path / "fresh" / "instructor-token"
        assert path.exists()
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
        assert app.state.instructor_token == path.read_text().strip()


def test_database_is_sqlite_in_wal_mode(client):
    with client.app.state.db.engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"


def test_a_student_can_rename_without_losing_progress(client, student):
    h = student["headers"]
    client.get("/api/chapters/1", headers=h)
    r = client.patch("/api/me", json={"name": "  Grace  "}, headers=h)
    assert r.status_code == 200 and r.json()["name"] == "Grace"
    me = client.get("/api/me", headers=h).json()
    assert me["name"] == "Grace" and me["progress"]["chapters_opened"] == [1]
    assert client.patch("/api/me", json={"name": "   "}, headers=h).status_code == 422
    assert client.patch("/api/me", json={"name": "X"}).status_code == 401


def test_class_mode_needs_the_join_code(app_factory):
    from fastapi.testclient import TestClient
    with TestClient(app_factory(class_mode=True)) as c:
        assert c.get("/api/instructor/join-code").status_code == 401
        code = c.get("/api/instructor/join-code",
                     headers={"Authorization": "Bearer instructor-secret-for-tests"}).json()
        assert code["join_link"].endswith(code["join_code"])
        r = c.post("/api/students", json={"name": "Eve"})
        assert r.status_code == 403 and "join code" in r.json()["detail"]
        assert c.post("/api/students", json={"name": "Eve", "join_code": "nope"}).status_code == 403
        assert c.post("/api/students", json={"name": "Ann", "join_code": code["join_code"]}).status_code == 201


def test_self_study_has_no_join_code(client):
    r = client.get("/api/instructor/join-code",
                   headers={"Authorization": "Bearer instructor-secret-for-tests"})
    assert r.status_code == 404 and "--class-mode" in r.json()["detail"]


def test_sims_list_all_seven_with_schemas_and_commands(client):
    sims = client.get("/api/sims").json()
    assert [s["id"] for s in sims] == ["road", "bounds", "rock", "wind", "gail", "denoise", "bench"]
    by_id = {s["id"]: s for s in sims}
    assert by_id["road"]["params"]["epsilon"]["default"] == 0.06
    assert by_id["road"]["params"]["method"]["choices"] == ["bc", "dagger"]
    assert by_id["bench"]["params"]["noise"]["default"] == 0.08   # SPEC v2 §6
    assert by_id["wind"]["params"]["wind"]["default"] == 0.8
    assert by_id["bounds"]["params"]["max_horizon"]["default"] == 200
    assert set(by_id["denoise"]["params"]) >= {"sampler", "steps"}
    assert set(by_id["rock"]["params"]) >= {"policy", "cars"}
    assert all("evaluate" in s["commands"] for s in sims)
