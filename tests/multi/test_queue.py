"""Several processes on one PostgreSQL database (SPEC §11), in one test process: two apps on
the same database stand for two ``lecture serve`` processes; the worker runs in-process with the
labs' fake runner (the real sandbox runs in test_balancer.py). The grading queue hands each job
to exactly one worker, a dead worker's job is retried once and then fails cleanly, and limits,
the join code, the instructor token, the live panel and regrade progress are the same from
every process."""
from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
from fastapi import HTTPException
from fastapi.testclient import TestClient
from sqlalchemy import select

from server.db import Database, Submission
from server.queue import jobs
from server.queue.models import DONE, FAILED, QUEUED, RUNNING, GradeJob
from server.queue.worker import Worker, failed_result
from tests.labs.conftest import FakeGrader, source
from tests.multi.pg import new_database

REF = source("mean-vs-mode", "reference.py")
STARTER = source("mean-vs-mode", "starter.py")
INSTRUCTOR = {"Authorization": "Bearer instructor-secret-for-tests"}


@pytest.fixture
def url():
    return new_database("queue")


@pytest.fixture
def db(url):
    d = Database(url)
    d.init()
    yield d
    d.engine.dispose()


@pytest.fixture
def apps(url, tmp_path):
    """``apps(n, **settings)`` → n started TestClients on the same database (own data dirs)."""
    from server.app import create_app
    from server.settings import Settings
    from tests.conftest import MODELS_DIR
    clients = []

    def make(n=2, **overrides):
        out = []
        for i in range(n):
            opts = dict(data_dir=tmp_path / f"data{i}", train_on_startup=False, start_grader=False,
                        models_dir=MODELS_DIR, instructor_token="instructor-secret-for-tests",
                        database_url=url, viser=False, node=f"app{i}")
            opts.update(overrides)
            c = TestClient(create_app(Settings(**opts)))
            c.__enter__()
            c.app.state.grader = FakeGrader()
            clients.append(c)
            out.append(c)
        return out

    yield make
    for c in clients:
        c.__exit__(None, None, None)


@pytest.fixture
def worker(db):
    w = Worker(db, FakeGrader(), name="worker-test", threads=2)
    w.start()
    yield w
    w.stop()


def join(client, name="Ada", **extra):
    r = client.post("/api/students", json={"name": name, **extra})
    assert r.status_code == 201, r.text
    return {"Authorization": f"Bearer {r.json()['token']}"}, r.json()["id"]


def submit(client, headers, code=REF):
    return client.post("/api/labs/mean-vs-mode/submissions", json={"code": code}, headers=headers)


# ---- the queue itself -------------------------------------------------------------------------

def enqueue(db, n, student="s"):
    from server.db import Student
    with db.session() as s:
        s.add_all(Student(id=f"{student}{i}", name=f"S{i}", token_hash=f"h{student}{i}")
                  for i in range(n))
        s.flush()
        ids = [jobs.enqueue(s, submission_id=f"sub{i}", lab_id="mean-vs-mode",
                            student_id=f"{student}{i}", code=REF).id for i in range(n)]
        s.commit()
    return ids


def test_concurrent_workers_each_take_a_different_job(db):
    ids = enqueue(db, 40)
    taken: list[int] = []
    lock = threading.Lock()

    def drain(name):
        while (job := jobs.claim(db, name)) is not None:
            with lock:
                taken.append(job.id)

    with ThreadPoolExecutor(6) as pool:
        list(pool.map(drain, [f"w{i}" for i in range(6)]))
    assert sorted(taken) == ids                       # every job once, none twice
    with db.session() as s:
        assert set(s.scalars(select(GradeJob.state))) == {RUNNING}
        assert set(s.scalars(select(GradeJob.attempts))) == {1}


def test_a_dead_workers_job_is_retried_once_then_fails_cleanly(db, monkeypatch):
    from server.labs.registry import registry
    labs = registry()
    monkeypatch.setattr(jobs, "LEASE_SECONDS", 0.2)
    [job_id] = enqueue(db, 1)
    give_up = lambda job: failed_result(labs, job)  # noqa: E731
    first = jobs.claim(db, "w-dies-1")
    assert first.id == job_id and first.attempts == 1
    assert jobs.recover(db, give_up) == 0                 # its heartbeat is fresh: left alone
    time.sleep(0.3)                                       # no heartbeat: the worker is gone
    assert jobs.recover(db, give_up) == 1
    assert jobs.state_of(db, job_id)[0] == QUEUED
    second = jobs.claim(db, "w-dies-2")                   # the retry, on another worker
    assert second.id == job_id and second.attempts == 2
    # the first worker wakes up late: its result is dropped, the job stays the second's
    assert not jobs.finish(db, first, "w-dies-1", {"status": "graded"}, seconds=0.1, seed=1)
    time.sleep(0.3)
    assert jobs.recover(db, give_up) == 1
    state, result = jobs.state_of(db, job_id)
    assert state == FAILED and result["status"] == "error" and result["score"] == 0
    with db.session() as s:
        sub = s.get(Submission, "sub0")
        assert sub.status == "error" and "stopped twice" in sub.result["message"]
        assert all(t["score"] == 0 for t in sub.result["tests"]) and sub.result["tests"]
    assert jobs.claim(db, "w3") is None                   # nothing left to take


def test_a_finished_job_stores_its_submission_in_the_same_commit(db):
    [job_id] = enqueue(db, 1)
    job = jobs.claim(db, "w")
    result = {"id": "sub0", "lab_id": "mean-vs-mode", "student_id": "s0", "status": "graded",
              "score": 3.0, "max_score": 10.0, "tests": [], "execution_time": 0.1,
              "created_at": "2026-01-05T09:30:00+00:00"}
    assert jobs.finish(db, job, "w", result, seconds=0.1, seed=42)
    assert jobs.state_of(db, job_id) == (DONE, result)
    with db.session() as s:
        sub = s.get(Submission, "sub0")
        assert (sub.score, sub.grading_seed, sub.code) == (3.0, 42, REF)


# ---- through the apps ---------------------------------------------------------------------------

def test_queue_mode_answers_201_with_the_workers_graded_result(apps, worker, db):
    [app] = apps(1, grading="queue")
    headers, sid = join(app)
    r = submit(app, headers)
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["status"] == "graded" and body["score"] == body["max_score"] > 0
    low = submit(app, headers, STARTER).json()
    assert low["status"] == "graded" and low["score"] < low["max_score"]
    with db.session() as s:
        subs = {x.id: x for x in s.scalars(select(Submission))}
        assert set(subs) == {body["id"], low["id"]}
        assert subs[body["id"]].grading_seed is not None and subs[body["id"]].student_id == sid
        assert set(s.scalars(select(GradeJob.worker))) == {"worker-test"}
    assert app.get(f"/api/submissions/{body['id']}", headers=headers).json()["score"] == body["score"]


def test_queue_mode_without_a_worker_is_503_and_stores_nothing(apps, db):
    [app] = apps(1, grading="queue")
    headers, _ = join(app)
    r = submit(app, headers)
    assert r.status_code == 503 and "grade worker" in r.json()["detail"]
    assert "not stored" in r.json()["detail"]
    with db.session() as s:
        assert s.scalar(select(GradeJob.id)) is None and s.scalar(select(Submission.id)) is None


def test_one_submission_in_the_queue_per_student_across_processes(apps, db):
    a, b = apps(2, grading="queue")
    from server.queue.shared import beat_node
    beat_node(db, "worker-asleep", "worker")             # a worker that takes nothing
    _, sid = join(a)
    qa, qb = a.app.state.grading_queue, b.app.state.grading_queue
    qa._enqueue("mean-vs-mode", REF, sid, "127.0.0.1")
    with pytest.raises(HTTPException) as refused:
        qb._enqueue("mean-vs-mode", REF, sid, "127.0.0.1")   # the other process
    assert refused.value.status_code == 429 and "still being graded" in refused.value.detail
    _, other = join(b, "Bob")
    qb._enqueue("mean-vs-mode", REF, other, "127.0.0.1")      # another student is not held up


def test_the_submission_limit_holds_across_processes(apps, worker):
    a, b = apps(2, grading="queue", rate_limit_per_minute=3)
    headers, _ = join(a)
    codes = [submit(c, headers).status_code for c in (a, b, a)]
    assert codes == [201, 201, 201]
    r = submit(b, headers)
    assert r.status_code == 429 and "limit is 3" in r.json()["detail"]
    assert 1 <= int(r.headers["Retry-After"]) <= 60


def test_local_grading_limit_holds_across_processes(apps):
    a, b = apps(2, rate_limit_per_minute=2)
    headers, _ = join(a)
    assert [submit(c, headers).status_code for c in (a, b)] == [201, 201]
    r = submit(a, headers)
    assert r.status_code == 429 and "limit is 2" in r.json()["detail"]


def test_quiz_and_registration_limits_are_shared(apps):
    a, b = apps(2, quiz_limit="3/minute", register_limit="4/minute")
    headers, _ = join(a)
    answers = [c.post("/api/quizzes/q0/answers", json={"choice": 0}, headers=headers).status_code
               for c in (a, b, a, b)]
    assert answers == [200, 200, 200, 429]
    made = [c.post("/api/students", json={"name": "x"}).status_code for c in (b, a, b, a)]
    assert made == [201, 201, 201, 429]                   # 4 per address, one used by join()


def test_join_code_and_instructor_token_are_the_same_on_every_process(apps):
    a, b = apps(2, class_mode=True, instructor_token=None)
    ta, tb = a.app.state.instructor_token, b.app.state.instructor_token
    assert ta and ta == tb
    auth = {"Authorization": f"Bearer {ta}"}
    code = a.get("/api/instructor/join-code", headers=auth).json()["join_code"]
    assert b.get("/api/instructor/join-code", headers=auth).json()["join_code"] == code
    assert b.post("/api/students", json={"name": "Ada", "join_code": code}).status_code == 201
    assert b.post("/api/students", json={"name": "Eve", "join_code": "nope"}).status_code == 403


def test_the_live_panel_sees_the_sessions_of_every_process(apps):
    a, b = apps(2)
    _, sid = join(a)
    a.app.state.live_sessions[1] = {"sim": "road", "student": sid, "since": time.time(),
                                    "running": True}
    b.app.state.live_sessions[2] = {"sim": "rock", "student": None, "since": time.time(),
                                    "running": False}
    a.app.state.live_publisher.publish()
    b.app.state.live_publisher.publish()
    for c in (a, b):
        live = c.get("/api/instructor/live", headers=INSTRUCTOR).json()
        assert (live["sessions"], live["connected"], live["anonymous"]) == (2, 1, 1)
        assert live["students"][0]["id"] == sid and live["students"][0]["sessions"][0]["running"]
    del a.app.state.live_sessions[1]
    a.app.state.live_publisher.publish()
    assert b.get("/api/instructor/live", headers=INSTRUCTOR).json()["sessions"] == 1


def test_regrade_progress_is_readable_from_another_process(apps):
    a, b = apps(2)
    headers, _ = join(a)
    assert submit(a, headers, STARTER).status_code == 201
    job = a.post("/api/instructor/labs/mean-vs-mode/regrade", headers=INSTRUCTOR).json()
    for _ in range(100):
        status = b.get(f"/api/instructor/regrades/{job['id']}", headers=INSTRUCTOR)
        assert status.status_code == 200, status.text
        if status.json()["state"] == "done":
            break
        time.sleep(0.05)
    assert status.json()["state"] == "done" and status.json()["total"] == 1
