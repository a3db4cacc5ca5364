"""SPEC §11 end to end on loopback: PostgreSQL, two ``lecture serve --grading queue`` processes,
one ``lecture grade-worker`` and HAProxy with docs/deploy.md's configuration (TLS at the
balancer). A class of simulated students joins, answers quizzes, submits labs and runs sims
through the balancer; a 3-D scene is routed to the process that holds its session; the live
panel sees both processes. Then one app process and the worker are killed (SIGKILL) in the
middle of a burst of submissions: after a restart every acknowledged submission is there and
graded, no job is left behind, and the gradebook agrees with the submissions."""
from __future__ import annotations

import csv
import io
import json
import os
import shutil
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from sqlalchemy import create_engine, text
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from tests.labs.conftest import source
from tests.multi.cluster import HAPROXY, TOKEN, Cluster, no_verify
from tests.multi.pg import new_database

STUDENTS = 24
REF = source("mean-vs-mode", "reference.py")
STARTER = source("mean-vs-mode", "starter.py")
INSTRUCTOR = {"Authorization": f"Bearer {TOKEN}"}


def _need_haproxy() -> None:
    if os.path.exists(HAPROXY) and shutil.which("openssl"):
        return
    message = "HAProxy and openssl are needed (apt-get install haproxy openssl)"
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(message)
    pytest.skip(message)


@pytest.fixture
def cluster(tmp_path, model_cache):
    _need_haproxy()
    import sims
    for sim_id in ("road", "wind"):
        model_cache.load_or_train(sims.load(sim_id))     # the apps start with --no-train
    c = Cluster(root=tmp_path, database_url=new_database("class"), models_dir=model_cache.root)
    try:
        c.start_app("app1")
        c.wait_app("app1")               # the first one migrates; the second finds it done
        c.start_app("app2")
        c.start_worker()
        c.wait_app("app2")
        c.wait_worker()
        c.start_balancer()
        c.wait_balanced()
        yield c
    finally:
        c.stop()


class Student:
    def __init__(self, cluster: Cluster, i: int, code: str):
        self.cluster, self.i = cluster, i
        self.http = httpx.Client(base_url=cluster.url, verify=False, timeout=90)
        r = self.http.post("/api/students", json={"name": f"Student {i:02d}", "join_code": code})
        assert r.status_code == 201, r.text
        self.id, self.token = r.json()["id"], r.json()["token"]
        self.http.headers["Authorization"] = f"Bearer {self.token}"
        self.acked: dict[str, float] = {}        # submission id → score answered with 201

    def quizzes(self) -> None:
        for quiz, choice in (("q0", self.i % 3), ("q3", (self.i + 1) % 3)):
            r = self.http.post(f"/api/quizzes/{quiz}/answers", json={"choice": choice})
            assert r.status_code == 200, r.text

    def submit(self, code: str, *, tolerate_failure: bool = False) -> None:
        try:
            r = self.http.post("/api/labs/mean-vs-mode/submissions", json={"code": code})
        except httpx.HTTPError:
            if tolerate_failure:
                return                          # the process died mid-request: not acknowledged
            raise
        if r.status_code == 201:
            body = r.json()
            assert body["status"] == "graded", body
            self.acked[body["id"]] = body["score"]
        elif not tolerate_failure:
            raise AssertionError(f"{r.status_code}: {r.text}")

    def sim(self, sim_id: str = "road"):
        # as the page's socket does, a handshake the balancer refused or timed out is retried
        # (a 408 or a slow handshake happens when a busy machine delays a whole class's sockets)
        for attempt in range(3):
            try:
                ws = connect(f"{self.cluster.ws_url}/ws/sims/{sim_id}?token={self.token}",
                             ssl=no_verify(), open_timeout=60)
                break
            except (InvalidStatus, TimeoutError):
                if attempt == 2:
                    raise
                time.sleep(1 + attempt)
        while json.loads(ws.recv(60))["type"] != "ready":
            pass
        ws.send(json.dumps({"type": "reset", "seed": self.i}))
        assert json.loads(ws.recv(30))["type"] == "frame"
        return ws

    def run_sim(self) -> None:
        with self.sim() as ws:
            ws.send(json.dumps({"type": "run", "fps": 60}))
            frames = 0
            while frames < 5:
                msg = json.loads(ws.recv(30))
                frames += msg["type"] == "frame"
            ws.send(json.dumps({"type": "pause"}))


def _db(cluster):
    return create_engine(cluster.database_url)


def test_a_class_through_the_balancer_survives_losing_an_app_process_and_the_worker(cluster):
    admin = httpx.Client(base_url=cluster.url, verify=False, timeout=30, headers=INSTRUCTOR)
    code = admin.get("/api/instructor/join-code").json()["join_code"]
    # both processes answer with the same join code and accept the same instructor token
    for port in cluster.app_ports.values():
        direct = httpx.get(f"http://127.0.0.1:{port}/api/instructor/join-code", headers=INSTRUCTOR)
        assert direct.json()["join_code"] == code

    # ---- a class: joins, quizzes, submissions, sims, all through the balancer ------------------
    with ThreadPoolExecutor(8) as pool:
        students = list(pool.map(lambda i: Student(cluster, i, code), range(STUDENTS)))

        def session(s: Student) -> None:
            s.quizzes()
            s.submit(STARTER if s.i % 2 else REF)
            s.run_sim()
        list(pool.map(session, students))
    assert all(len(s.acked) == 1 for s in students)

    engine = _db(cluster)
    with engine.connect() as conn:
        served = set(conn.execute(text("SELECT DISTINCT node FROM server_nodes WHERE kind = 'serve'"))
                     .scalars())
    assert served == {"app1", "app2"}

    # ---- sims live in one process each; the live panel sees every process ---------------------
    open_sockets = [students[i].sim() for i in range(4)]      # leastconn spreads them
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            live = admin.get("/api/instructor/live").json()
            if live["sessions"] == 4:
                break
            time.sleep(0.3)
        assert live["sessions"] == 4 and live["connected"] == 4
        # the process that answered counts its own sockets as they are now and the other's as
        # that one last wrote them; the table itself holds all four once both have published
        deadline = time.monotonic() + 10
        while True:
            with engine.connect() as conn:
                nodes = list(conn.execute(text("SELECT node FROM live_sessions")).scalars())
            if len(nodes) == 4 or time.monotonic() > deadline:
                break
            time.sleep(0.3)
        assert set(nodes) == {"app1", "app2"}, f"the balancer put every socket on one process: {nodes}"

        # a 3-D scene is reached through the balancer at the process holding its session
        with students[5].sim("wind") as ws:
            ws.send(json.dumps({"type": "command", "name": "view3d"}))
            while (msg := json.loads(ws.recv(30)))["type"] not in ("result", "error"):
                pass
            assert msg["type"] == "result", msg
            url = msg["data"]["url"]
            node, _, key = url.split("/")[2].partition(".")
            assert node in ("app1", "app2") and len(key) >= 22
            pages = {students[5].http.get(url).status_code for _ in range(6)}
            assert pages == {200}
            other = "app2" if node == "app1" else "app1"
            assert students[5].http.get(f"/viser/{other}.{key}/").status_code == 404
    finally:
        for ws in open_sockets:
            ws.close()

    # ---- a burst of submissions; one app process and the worker die in the middle -------------
    def burst(s: Student) -> None:
        for _ in range(3):
            s.submit(REF if s.i % 3 else STARTER, tolerate_failure=True)

    threads = [threading.Thread(target=burst, args=(s,)) for s in students]
    for t in threads:
        t.start()
    time.sleep(1.0)
    cluster.kill("app1")
    cluster.kill("worker")
    time.sleep(1.0)
    cluster.start_worker()
    cluster.start_app("app1")
    for t in threads:
        t.join(120)
    cluster.wait_app("app1")
    cluster.wait_balanced()

    # every stored job gets graded by the restarted worker (a dead worker's job after its lease)
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        with engine.connect() as conn:
            pending = conn.execute(text("SELECT count(*) FROM grade_jobs WHERE state IN "
                                        "('queued', 'running')")).scalar()
        if not pending:
            break
        time.sleep(0.5)
    assert pending == 0, "jobs were left in the queue"

    with engine.connect() as conn:
        rows = conn.execute(text("SELECT id, student_id, status, score, result FROM "
                                 "submissions")).all()
        jobs = conn.execute(text("SELECT submission_id, state, attempts FROM grade_jobs")).all()
    stored = {r.id: r for r in rows}
    acked = {sid: score for s in students for sid, score in s.acked.items()}
    assert len(acked) > STUDENTS                        # the burst got answers too
    for sid, score in acked.items():
        assert sid in stored, f"acknowledged submission {sid} is missing"
        assert stored[sid].status == "graded" and stored[sid].score == score
    # every job is done or failed cleanly, and each has its stored submission
    assert {j.state for j in jobs} <= {"done", "failed"}
    assert {j.submission_id for j in jobs} == set(stored)
    assert all(j.attempts <= 2 for j in jobs)
    failed = {j.submission_id for j in jobs if j.state == "failed"}
    assert all(stored[f].status == "error" for f in failed)

    # ---- the gradebook (from either process) agrees with the submissions -----------------------
    book = admin.get("/api/instructor/gradebook.csv")
    assert book.status_code == 200
    table = list(csv.DictReader(io.StringIO(book.text.lstrip("\ufeff"))))
    assert len(table) == STUDENTS
    best: dict[str, float] = {}
    for r in rows:
        best[r.student_id] = max(best.get(r.student_id, 0.0), r.score)
    for row in table:
        assert float(row["mean-vs-mode"]) == pytest.approx(best.get(row["id"], 0.0))
        i = int(row["name"].split()[-1])
        quiz_ok = students[i].http.get("/api/me").json()["progress"]["quizzes"]
        assert int(row["q0"]) == int(quiz_ok["q0"]["first_correct"])
    engine.dispose()
