"""The instructor endpoints (SPEC §4, §8) through the real app, and who may read what."""
from __future__ import annotations

import csv
import io
import time

import pytest

from server import content
from server.labs.harness import HiddenTest, Verdict
from server.labs.registry import registry
from tests.labs.conftest import source

REF = source("mean-vs-mode", "reference.py")
# right on every case the lab checks today, wrong for very wide left swerves (action < -5)
WRONG_FAR_LEFT = REF.replace("def miss_distance(action, actions):",
                             "def miss_distance(action, actions):\n    if action < -5:\n        return 0.0")
# returns the median where the mean is asked for
MEDIAN = REF.replace("return float(np.mean(np.asarray(actions, dtype=float)))",
                     "return float(np.median(np.asarray(actions, dtype=float)))")
ENDPOINTS = [("get", "/api/instructor/students"), ("get", "/api/instructor/quizzes"),
             ("get", "/api/instructor/submissions"), ("get", "/api/instructor/live"),
             ("get", "/api/instructor/gradebook.csv"),
             ("get", "/api/instructor/gradebook.csv?format=canvas"),
             ("post", "/api/instructor/labs/mean-vs-mode/regrade"),
             ("get", "/api/instructor/regrades/x"),
             ("post", "/api/instructor/roster"), ("post", "/api/instructor/students/x/join-link")]


def key(quiz_id: str) -> int:
    return content.quiz(quiz_id).answer


def wrong(quiz_id: str) -> int:
    return (key(quiz_id) + 1) % len(content.quiz(quiz_id).choices)


def answer(client, who, quiz_id, choice):
    r = client.post(f"/api/quizzes/{quiz_id}/answers", json={"choice": choice}, headers=who["headers"])
    assert r.status_code == 200, r.text
    return r.json()


def submit(client, who, code, lab="mean-vs-mode"):
    r = client.post(f"/api/labs/{lab}/submissions", json={"code": code}, headers=who["headers"])
    assert r.status_code == 201, r.text
    return r.json()


@pytest.mark.parametrize("method,path", ENDPOINTS)
def test_instructor_endpoints_refuse_no_token_and_student_tokens(client, join, method, path):
    ada = join(client)
    assert getattr(client, method)(path).status_code == 401
    assert getattr(client, method)(path, headers={"Authorization": "Bearer forged"}).status_code == 401
    r = getattr(client, method)(path, headers=ada["headers"])
    assert r.status_code == 403 and "instructor" in r.json()["detail"]


def test_students_cannot_read_each_others_data(client, join):
    ada, bob = join(client, "Ada"), join(client, "Bob")
    sub = submit(client, ada, REF)
    r = client.get(f"/api/submissions/{sub['id']}", headers=bob["headers"])
    assert r.status_code == 403
    assert client.get(f"/api/submissions/{sub['id']}", headers=ada["headers"]).status_code == 200
    assert client.get("/api/labs/mean-vs-mode/submissions", headers=bob["headers"]).json() == []
    assert client.get("/api/me", headers=bob["headers"]).json()["progress"]["labs"] == {}
    assert client.get("/api/submissions/nope", headers=bob["headers"]).status_code == 404


@pytest.fixture
def cls(client, join):
    """Three students with known quiz attempts and submissions."""
    ada = join(client, "Ada")
    bob = join(client, "=HYPERLINK(\"http://x\")")
    zoe = join(client, "Zoë <img src=x onerror=alert(1)>")
    client.get("/api/chapters/0", headers=ada["headers"])
    client.get("/api/chapters/3", headers=ada["headers"])
    client.get("/api/chapters/0", headers=bob["headers"])
    answer(client, ada, "q0", wrong("q0"))       # first wrong, then right: counts 0
    answer(client, ada, "q0", key("q0"))
    answer(client, ada, "q1", key("q1"))         # 1
    answer(client, bob, "q0", key("q0"))         # 1
    answer(client, bob, "q1", wrong("q1"))       # 0
    subs = {"ada_median": submit(client, ada, MEDIAN), "ada_ref": submit(client, ada, REF),
            "bob_far": submit(client, bob, WRONG_FAR_LEFT), "zoe_median": submit(client, zoe, MEDIAN)}
    return {"ada": ada, "bob": bob, "zoe": zoe, "subs": subs}


def test_roster_with_progress(client, cls, instructor):
    body = client.get("/api/instructor/students", headers=instructor).json()
    assert [c["id"] for c in body["chapters"]] == list(range(10))
    assert [l["id"] for l in body["labs"]] == ["dagger-aggregate", "mean-vs-mode", "gail-reward"]
    by = {s["id"]: s for s in body["students"]}
    ada = by[cls["ada"]["id"]]
    assert ada["chapters_opened"] == [0, 3]
    assert ada["quizzes"]["q0"] == {"attempts": 2, "correct": True, "first_choice": wrong("q0"),
                                    "first_correct": False}
    assert ada["labs"]["mean-vs-mode"]["submissions"] == 2
    assert ada["labs"]["mean-vs-mode"]["best"] == 10.0
    assert by[cls["zoe"]["id"]]["name"] == "Zoë <img src=x onerror=alert(1)>"


def test_item_analysis_counts_first_attempts(client, cls, instructor):
    items = {q["id"]: q for q in client.get("/api/instructor/quizzes", headers=instructor).json()}
    assert len(items) == 8
    q0 = items["q0"]
    assert q0["answer"] == key("q0") and q0["first_attempts"] == 2
    assert q0["counts"][key("q0")] == 1 and q0["counts"][wrong("q0")] == 1 and sum(q0["counts"]) == 2
    assert q0["correct_share"] == 0.5 and q0["shares"][wrong("q0")] == 0.5
    assert items["q5"]["first_attempts"] == 0 and items["q5"]["shares"] == [0.0] * len(items["q5"]["choices"])


def test_submissions_filter_and_paginate(client, cls, instructor):
    r = client.get("/api/instructor/submissions", headers=instructor).json()
    assert r["total"] == 4 and len(r["items"]) == 4
    first = r["items"][0]
    assert set(first) >= {"code", "tests", "student_name", "score", "created_at"}
    ada = cls["ada"]["id"]
    mine = client.get(f"/api/instructor/submissions?student_id={ada}", headers=instructor).json()
    assert mine["total"] == 2 and {i["student_id"] for i in mine["items"]} == {ada}
    assert {i["code"] for i in mine["items"]} == {MEDIAN, REF}
    page = client.get("/api/instructor/submissions?limit=3&offset=3", headers=instructor).json()
    assert page["total"] == 4 and len(page["items"]) == 1
    ids = [i["id"] for i in r["items"]]
    assert page["items"][0]["id"] == ids[3]
    none = client.get("/api/instructor/submissions?lab_id=gail-reward", headers=instructor).json()
    assert none == {"total": 0, "offset": 0, "limit": 50, "items": []}
    assert client.get("/api/instructor/submissions?limit=0", headers=instructor).status_code == 422


def _expected(cls):
    median_score = cls["subs"]["zoe_median"]["score"]
    assert 0 < median_score < 10
    far = cls["subs"]["bob_far"]["score"]
    assert far == 10.0
    return {cls["ada"]["id"]: ({"q0": 0, "q1": 1}, 10.0),
            cls["bob"]["id"]: ({"q0": 1, "q1": 0}, far),
            cls["zoe"]["id"]: ({}, median_score)}


def test_gradebook_rows_equal_what_the_students_did(client, cls, instructor):
    r = client.get("/api/instructor/gradebook.csv", headers=instructor)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert "attachment" in r.headers["content-disposition"]
    raw = r.content
    assert raw.startswith("\ufeff".encode()) and b"\r\n" in raw
    rows = list(csv.DictReader(io.StringIO(raw.decode("utf-8-sig"), newline="")))
    quizzes = [q.id for q in content.quizzes()]
    assert list(rows[0]) == ["id", "name", "email", *quizzes, "dagger-aggregate", "mean-vs-mode",
                             "gail-reward", "total"]
    expected = _expected(cls)
    assert {row["id"] for row in rows} == set(expected)
    for row in rows:
        marks, lab = expected[row["id"]]
        for q in quizzes:
            assert row[q] == str(marks.get(q, 0)), (row["name"], q)
        assert float(row["mean-vs-mode"]) == lab
        assert row["dagger-aggregate"] == row["gail-reward"] == "0"
        assert float(row["total"]) == pytest.approx(sum(marks.values()) + lab)
    names = {row["id"]: row["name"] for row in rows}
    assert names[cls["bob"]["id"]] == "'=HYPERLINK(\"http://x\")"     # no formula
    assert names[cls["zoe"]["id"]] == "Zoë <img src=x onerror=alert(1)>"


def test_canvas_gradebook(client, cls, instructor):
    r = client.get("/api/instructor/gradebook.csv?format=canvas", headers=instructor)
    assert r.status_code == 200
    table = list(csv.reader(io.StringIO(r.content.decode("utf-8-sig"), newline="")))
    head, points, *rows = table
    assert head[:5] == ["Student", "ID", "SIS User ID", "SIS Login ID", "Section"]
    assert head[5] == "Quiz 0 (q0)" and head[-1] == "GAIL's discriminator and reward (gail-reward)"
    assert points[0] == "Points Possible" and points[5:] == ["1"] * 8 + ["10"] * 3
    expected = _expected(cls)
    col = {h: i for i, h in enumerate(head)}
    for row in rows:
        marks, lab = expected[row[1]]
        assert row[col["Quiz 0 (q0)"]] == str(marks.get("q0", 0))
        assert float(row[col["The mean of two good swerves (mean-vs-mode)"]]) == lab
    assert sorted(row[0] for row in rows)[0].startswith("'=")
    assert client.get("/api/instructor/gradebook.csv?format=xls", headers=instructor).status_code == 422


def wait_for(client, instructor, job_id, timeout=30):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        status = client.get(f"/api/instructor/regrades/{job_id}", headers=instructor).json()
        if status["state"] != "running":
            return status
        time.sleep(0.05)
    raise AssertionError("the regrade did not finish")


def test_regrade_after_a_changed_hidden_test_changes_exactly_the_affected_scores(client, cls, instructor):
    lab = registry().get("mean-vs-mode")
    tests = lab.tests
    saved = list(tests)
    balanced, miss = tests[0], tests[2]
    assert miss.name.startswith("miss_distance")


    def lenient(call, ctx):
        try:
            return balanced.fn(call, ctx)
        except Exception:
            return Verdict(balanced.max_score, "accepted")

    def stricter(call, ctx):                   # a new case: a wide swerve to the left
        import numpy as np
        actions = np.array([-0.6, 0.6])
        got = float(call("miss_distance", -9.0, actions))
        if abs(got - 8.4) > 1e-6:
            return Verdict(0, "wrong on a wide left swerve")
        return miss.fn(call, ctx)

    try:
        tests[0] = HiddenTest(balanced.name, balanced.max_score, lenient, balanced.visibility)
        tests[2] = HiddenTest(miss.name, miss.max_score, stricter, miss.visibility)
        r = client.post("/api/instructor/labs/mean-vs-mode/regrade", headers=instructor)
        assert r.status_code == 202
        done = wait_for(client, instructor, r.json()["id"])
    finally:
        tests[:] = saved
    assert done["state"] == "done" and done["total"] == done["done"] == 4
    assert (done["changed"], done["up"], done["down"], done["unchanged"]) == (3, 2, 1, 1)
    changed = {c["submission_id"]: (c["old"], c["new"]) for c in done["changes"]}
    subs = cls["subs"]
    assert set(changed) == {subs["ada_median"]["id"], subs["zoe_median"]["id"], subs["bob_far"]["id"]}
    assert changed[subs["bob_far"]["id"]] == (10.0, 8.0)
    old = subs["zoe_median"]["score"]
    assert changed[subs["zoe_median"]["id"]] == (old, old + 2)
    # stored: the owner reads the new result, the gradebook uses it
    bob = client.get(f"/api/submissions/{subs['bob_far']['id']}", headers=cls["bob"]["headers"]).json()
    assert bob["score"] == 8.0 and any("wide left" in t["output"] for t in bob["tests"])
    assert client.get(f"/api/submissions/{subs['ada_ref']['id']}", headers=cls["ada"]["headers"]).json()["score"] == 10
    gb = list(csv.DictReader(io.StringIO(client.get("/api/instructor/gradebook.csv", headers=instructor)
                                         .content.decode("utf-8-sig"))))
    assert {r["id"]: float(r["mean-vs-mode"]) for r in gb}[cls["bob"]["id"]] == 8.0
    # with the original tests again, a second regrade puts every score back
    again = wait_for(client, instructor, client.post("/api/instructor/labs/mean-vs-mode/regrade",
                                                     headers=instructor).json()["id"])
    assert (again["changed"], again["up"], again["down"]) == (3, 1, 2)


def test_regrade_needs_a_grader_and_a_lab(client, instructor):
    assert client.post("/api/instructor/labs/nope/regrade", headers=instructor).status_code == 404
    client.app.state.grader = None
    r = client.post("/api/instructor/labs/mean-vs-mode/regrade", headers=instructor)
    assert r.status_code == 503 and "unchanged" in r.json()["detail"]


def test_live_panel_reads_the_open_sessions(client, join, instructor):
    ada = join(client, "Ada")
    sessions = client.app.state.live_sessions
    sessions[1] = {"sim": "road", "student": ada["id"], "since": time.time() - 5, "running": True}
    sessions[2] = {"sim": "bench", "student": ada["id"], "since": time.time(), "running": False}
    sessions[3] = {"sim": "road", "student": None}
    live = client.get("/api/instructor/live", headers=instructor).json()
    assert live["connected"] == 1 and live["sessions"] == 3 and live["anonymous"] == 1
    ch = {c["chapter"]: c for c in live["chapters"]}
    assert ch[0]["sessions"] == 2 and ch[0]["running"] == 1 and ch[0]["students"] == 1
    assert ch[8]["sims"] == {"bench": 1} and ch[5]["sessions"] == 0
    (student,) = live["students"]
    assert student["name"] == "Ada" and {s["sim"] for s in student["sessions"]} == {"road", "bench"}
    assert 4 <= next(s["since"] for s in student["sessions"] if s["sim"] == "road") <= 60


def test_a_stored_seed_makes_every_regrade_draw_the_same_inputs(client, join, instructor, monkeypatch):
    from itertools import count

    from server.db import Submission
    from server.labs import driver
    seeds = count(1)
    monkeypatch.setattr(driver.secrets, "randbits", lambda bits: next(seeds))   # fresh each time
    starter = source("mean-vs-mode", "starter.py")       # partial credit that depends on the inputs
    ids = [submit(client, join(client, f"S{i}"), starter)["id"] for i in range(6)]
    with client.app.state.db.session() as s:
        for n, sub_id in enumerate(ids):
            s.get(Submission, sub_id).grading_seed = 1000 + n
        s.commit()
    start = lambda: client.post("/api/instructor/labs/mean-vs-mode/regrade", headers=instructor).json()["id"]  # noqa: E731
    first = wait_for(client, instructor, start())
    with client.app.state.db.session() as s:
        after_first = {i: s.get(Submission, i).score for i in ids}
    second = wait_for(client, instructor, start())
    assert first["total"] == second["total"] == 6
    assert second["changed"] == 0
    with client.app.state.db.session() as s:
        assert {i: s.get(Submission, i).score for i in ids} == after_first


def test_each_submission_keeps_the_seed_of_its_hidden_inputs(client, cls):
    """Hidden inputs are drawn per submission; the seed is stored with it, so a regrade with
    unchanged tests gives every submission its old score (no spurious changes)."""
    from server.db import Submission
    with client.app.state.db.session() as s:
        seeds = [row.grading_seed for row in s.query(Submission).all()]
    assert len(seeds) == 4 and all(isinstance(x, int) for x in seeds) and len(set(seeds)) == 4
