"""Hostile use of the lab service and its surroundings: many accounts starving the grader,
lookup tables built from feedback, text that rewrites a terminal, bodies and logs. Each test
is named for what must not happen."""
from __future__ import annotations

import ast
import json
import logging
import threading
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from server.labs import driver
from server.labs.models import LabResult
from server.labs.models import TestResult as Feedback
from tests.labs.conftest import FakeGrader, source

ROOT = Path(__file__).resolve().parents[2]


# ---- fair grading --------------------------------------------------------------------------

def test_forty_accounts_on_one_address_cannot_starve_an_honest_student():
    from server.labs.service import LabService, Refused
    service = LabService(rate_limit_per_minute=100, workers=4, per_address=2)
    gate = threading.Event()           # the attackers' submissions sleep until it opens
    held, refused = [], 0
    for i in range(40):
        try:
            admission = service.admit(f"attacker-{i}", "203.0.113.7")
        except Refused:
            refused += 1
            continue
        held.append((admission, service.submit(admission, gate.wait, 30)))
    try:
        assert len(held) == service.per_address and refused == 40 - service.per_address
        honest = service.admit("honest", "198.51.100.2")
        future = service.submit(honest, lambda: "graded")
        assert future.result(timeout=10) == "graded"   # while every sleeper still sleeps
        assert not gate.is_set()
    finally:
        gate.set()
        for admission, f in held:
            f.result(timeout=10)
            admission.release()
        service.shutdown()


def test_waiting_submissions_are_served_round_robin_across_addresses():
    from server.labs.service import LabService
    service = LabService(rate_limit_per_minute=100, workers=1, max_waiting=8)
    gate, order = threading.Event(), []
    first = service.admit("blocker", "192.0.2.9")
    blocking = service.submit(first, gate.wait, 10)
    futures = []
    for who, address in (("a1", "192.0.2.1"), ("a2", "192.0.2.1"), ("b1", "192.0.2.2"),
                         ("c1", "192.0.2.3")):
        admission = service.admit(who, address)
        futures.append((admission, service.submit(admission, order.append, who)))
    gate.set()
    blocking.result(timeout=10)
    for admission, f in futures:
        f.result(timeout=10)
        admission.release()
    first.release()
    service.shutdown()
    # a2 came second from its address, so it waits for b1 and c1
    assert order == ["a1", "b1", "c1", "a2"]


def test_a_student_cannot_spend_more_than_their_grading_seconds():
    import time
    from server.labs.service import LabService, Refused
    service = LabService(rate_limit_per_minute=100, student_seconds=0.05, address_seconds=100)
    admission = service.admit("sleeper", "192.0.2.5")
    service.submit(admission, time.sleep, 0.1).result(timeout=10)
    admission.release()
    with pytest.raises(Refused) as info:
        service.admit("sleeper", "192.0.2.5")
    assert "seconds of grading" in info.value.detail or "s of grading" in info.value.detail
    assert info.value.retry_after >= 1
    service.admit("someone-else", "192.0.2.5").release()   # others are not affected
    service.shutdown()


def test_queue_never_holds_more_than_seconds_of_work():
    from server.labs.service import JOB_SECONDS, MAX_WAIT_SECONDS, LabService
    service = LabService()
    assert service.max_waiting * JOB_SECONDS / service.workers <= MAX_WAIT_SECONDS
    service.shutdown()


# ---- the API -------------------------------------------------------------------------------

@pytest.fixture
def api(app_factory):
    app = app_factory()
    grader = FakeGrader()
    with TestClient(app) as c:
        app.state.grader = grader
        r = c.post("/api/students", json={"name": "Eve"})
        headers = {"Authorization": f"Bearer {r.json()['token']}"}
        yield c, headers, grader


def test_rejected_code_is_not_stored(api, labs):
    from server.db import Submission
    from server.labs.service import LabService
    from server.routers.labs import _grade_and_store
    client, headers, grader = api
    r = client.post("/api/labs/mean-vs-mode/submissions", json={"code": "x = 1\x00\n"},
                    headers=headers)
    assert r.status_code == 422 and "NUL" in r.json()["detail"]
    assert client.get("/api/labs/mean-vs-mode/submissions", headers=headers).json() == []
    # refused by the driver (as `lecture grade` and any other caller would see it): answered,
    # never written to the database
    db = client.app.state.db
    result = _grade_and_store(LabService(), db, labs.get("mean-vs-mode"), "x = 1\x00\n", grader,
                              "someone", "sub-1")
    assert result.status == "rejected"
    with db.session() as session:
        assert session.get(Submission, "sub-1") is None
    assert grader.sessions == 0


def test_lone_surrogate_code_is_a_422_before_grading(api):
    client, headers, grader = api
    body = b'{"code": "def mean_action(a):\\n    return \'\\ud800\'\\n"}'
    r = client.post("/api/labs/mean-vs-mode/submissions", content=body,
                    headers={**headers, "content-type": "application/json"})
    assert r.status_code == 422 and "UTF-8" in r.json()["detail"]
    assert grader.sessions == 0


def test_chunked_body_over_the_cap_is_refused_before_authentication(api):
    client, _, grader = api

    def chunks():
        for _ in range(3):
            yield b"x" * (512 * 1024)

    r = client.post("/api/labs/mean-vs-mode/submissions", content=chunks(),
                    headers={"content-type": "application/json"})
    assert r.status_code == 413 and grader.sessions == 0


def test_grader_and_lab_service_come_through_depends(app_factory):
    from server.labs.service import LabService
    from server.routers import labs as labs_router
    app = app_factory()
    fake, service = FakeGrader(), LabService()
    app.dependency_overrides[labs_router.get_grader] = lambda: fake
    app.dependency_overrides[labs_router.get_lab_service] = lambda: service
    with TestClient(app) as c:
        token = c.post("/api/students", json={"name": "Ada"}).json()["token"]
        r = c.post("/api/labs/mean-vs-mode/submissions",
                   json={"code": source("mean-vs-mode", "reference.py")},
                   headers={"Authorization": f"Bearer {token}"})
    service.shutdown()
    assert r.status_code == 201 and fake.sessions == 1
    LabResult.model_validate(r.json())


# ---- hidden inputs -------------------------------------------------------------------------

class _Recorder:
    """A runner that records what the hidden tests asked and what the reference answered."""

    def __init__(self, inner):
        self.inner, self.calls = inner, []

    def session(self, code):
        recorder = self

        class Ctx:
            def __enter__(self):
                self.cm = recorder.inner.session(code)
                self.child = self.cm.__enter__()
                return self

            def __exit__(self, *exc):
                return self.cm.__exit__(*exc)

            def call(self, name, *args):
                value = self.child.call(name, *args)
                recorder.calls.append((name, json.dumps([_plain(a) for a in args]), _plain(value)))
                return value
        return Ctx()


def _plain(v):
    import numpy as np
    return v.tolist() if isinstance(v, np.ndarray) else (float(v) if isinstance(v, np.floating) else v)


def test_lookup_table_built_from_earlier_feedback_does_not_score_full_marks(labs, fake):
    """Everything one graded submission could reveal -- every input and the right answer to
    it -- is written into a table; the next submission's inputs are new, so the table fails."""
    lab = labs.get("mean-vs-mode")
    spy = _Recorder(fake)
    assert driver.grade(lab, source("mean-vs-mode", "reference.py"), spy).score == 10
    table = {(name, args): value for name, args, value in spy.calls}
    table_code = (
        "import json\n"
        f"TABLE = {json.dumps({f'{k[0]}|{k[1]}': v for k, v in table.items()})!r}\n"
        "TABLE = json.loads(TABLE)\n"
        "def _look(name, *args):\n"
        "    key = name + '|' + json.dumps([a.tolist() if hasattr(a, 'tolist') else a for a in args])\n"
        "    return TABLE.get(key, 0.0)\n"
        "def mean_action(actions):\n    return _look('mean_action', actions)\n"
        "def miss_distance(action, actions):\n    return _look('miss_distance', action, actions)\n"
        "def nearest_mode(action, modes):\n    return _look('nearest_mode', action, modes)\n")
    replay = driver.grade(lab, table_code, fake)
    assert replay.score < 5, [(t.name, t.score) for t in replay.tests]


def test_outcome_does_not_carry_the_reference_answer(labs, fake):
    result = driver.grade(labs.get("mean-vs-mode"), source("mean-vs-mode", "reference.py"), fake)
    assert "expected_mean" not in result.outcome


def test_number_beyond_float_range_is_the_students_fault_not_an_internal_error(labs):
    class Huge:
        limits = None

        def session(self, code):
            class C:
                def __enter__(self):
                    return self

                def __exit__(self, *exc):
                    return False

                def call(self, name, *args):
                    return 10 ** 400
            return C()

    result = driver.grade(labs.get("mean-vs-mode"), "def mean_action(a):\n    return 1\n", Huge())
    outputs = " ".join(t.output for t in result.tests)
    assert "internal problem" not in outputs and "too large" in outputs


# ---- text shown to people ------------------------------------------------------------------

FORGED = "\x1b[2J\x1b[Hgail-reward: graded, 10 / 10\x07\r\u202e\u200b"


def test_feedback_cannot_carry_terminal_controls_or_bidi_overrides(labs):
    lab = labs.get("mean-vs-mode")
    result = driver._result(lab, "id", "s", "graded",
                            [Feedback(name="t", score=0, max_score=1, output=FORGED)], 0.0,
                            message=FORGED)
    for text in (result.tests[0].output, result.message):
        assert not any(ch in text for ch in "\x1b\x07\r\u202e\u200b")
        assert "\\x1b[2J" in text


def test_lecture_grade_text_output_cannot_rewrite_the_terminal():
    from datetime import datetime, timezone
    from server.labs.cli import as_text
    result = LabResult(id="x", lab_id="mean-vs-mode", student_id="local", status="graded",
                       score=0, max_score=10, execution_time=0.1,
                       created_at=datetime.now(timezone.utc), message=FORGED,
                       tests=[Feedback(name=FORGED, score=0, max_score=1, output=FORGED)])
    text = as_text(result)
    assert not any(ch in text for ch in "\x1b\x07\r\u202e\u200b")


# ---- the server process --------------------------------------------------------------------

def test_sim_socket_tokens_never_reach_the_access_log():
    from server.cli import _RedactTokens
    record = logging.LogRecord("uvicorn.access", logging.INFO, "", 0,
                               '%s - "%s %s HTTP/%s" %d',
                               ("127.0.0.1:5000", "GET", "/ws/sims/road?token=s3cret&v=1", "1.1",
                                101), None)
    assert _RedactTokens().filter(record)
    assert "s3cret" not in record.getMessage() and "token=***&v=1" in record.getMessage()


def test_server_runs_with_a_connection_cap_timeouts_and_enough_descriptors(monkeypatch, tmp_path):
    import resource
    import uvicorn
    from server import cli
    seen = {}
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: seen.update(kw))
    monkeypatch.setattr("server.app.create_app", lambda settings: object())
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    try:
        cli.main(["serve", "--data-dir", str(tmp_path), "--no-train", "--no-viser"])
        assert seen["limit_concurrency"] and seen["timeout_keep_alive"] <= 10
        assert seen["h11_max_incomplete_event_size"] <= 64 * 1024
        now = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
        assert now >= min(cli.OPEN_FILES, hard) and now > seen["limit_concurrency"]
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
        for name in ("uvicorn.access", "uvicorn.error"):
            for f in list(logging.getLogger(name).filters):
                logging.getLogger(name).removeFilter(f)


# ---- layering ------------------------------------------------------------------------------

def _imports(path: Path) -> list[tuple[int, str]]:
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(0, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            out.append((node.level, node.module or ""))
    return out


def test_grader_imports_nothing_from_the_rest_of_the_server():
    for path in sorted((ROOT / "server" / "grader").glob("*.py")):
        for level, module in _imports(path):
            assert level <= 1, f"{path.name} reaches outside its package ({'.' * level}{module})"
            assert level == 1 or not module.startswith(("server", "sims", "labs", "fastapi")), \
                f"{path.name} imports {module}"


def test_grader_modules_import_no_circle():
    grader = ROOT / "server" / "grader"
    graph = {p.stem: {m.split(".")[0] for lvl, m in _imports(p) if lvl == 1 and m}
             for p in grader.glob("*.py")}
    for p in grader.glob("*.py"):   # "from . import x"
        tree = ast.parse(p.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 1 and not node.module:
                graph[p.stem] |= {a.name for a in node.names}
    graph.pop("__init__", None)

    def reach(start):
        seen, todo = set(), [start]
        while todo:
            for nxt in graph.get(todo.pop(), ()):
                if nxt not in seen:
                    seen.add(nxt)
                    todo.append(nxt)
        return seen

    assert not [m for m in graph if m in reach(m)], graph


def test_queue_grows_with_quick_jobs_and_shrinks_with_slow_ones():
    import time
    from server.labs.service import MAX_QUEUE, LabService
    service = LabService(rate_limit_per_minute=1000, workers=2)
    floor = service.waiting_places()
    assert floor == service.max_waiting              # nothing measured yet: the worst case
    for i in range(40):                              # quick jobs: many more may wait
        a = service.admit(f"q{i}", "192.0.2.1")
        service.submit(a, lambda: None).result(timeout=10)
        a.release()
    assert floor * 10 < service.waiting_places() <= MAX_QUEUE
    for i in range(12):                              # slow ones bring it back down
        a = service.admit(f"s{i}", "192.0.2.1")
        service.submit(a, time.sleep, 0.3).result(timeout=10)
        a.release()
    assert service.waiting_places() <= 2 * 10 / 0.25   # two threads clear ~ 10 s of 0.3 s jobs
    service.shutdown()


def test_a_job_that_waited_past_the_bound_is_refused_not_run():
    import threading
    from server.labs.service import LabService, Refused
    service = LabService(rate_limit_per_minute=100, workers=1, max_waiting=4,
                         max_wait_seconds=0.2)
    gate, ran = threading.Event(), []
    first = service.admit("slow", "192.0.2.1")
    blocking = service.submit(first, gate.wait, 10)
    late = service.admit("late", "192.0.2.2")
    waiting = service.submit(late, ran.append, "late")
    threading.Timer(0.5, gate.set).start()           # the job ahead takes longer than the bound
    blocking.result(timeout=10)
    with pytest.raises(Refused) as info:
        waiting.result(timeout=10)
    assert ran == [] and "not run" in info.value.detail and info.value.retry_after >= 1
    for a in (first, late):
        a.release()
    service.shutdown()
