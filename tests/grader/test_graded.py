"""A graded result crosses from the grading process to the web process as its JSON: the 201's
body and the stored row are the bytes the grading process encoded, and the row's fields sent
beside them are the result's own."""
from datetime import datetime, timezone

from server.labs.host import _graded
from server.labs.models import Graded, LabResult
from server.labs.models import TestResult as Check


def result() -> LabResult:
    return LabResult(id="sub-1", lab_id="mean-vs-mode", student_id="s1", status="graded",
                     score=7.5, max_score=10, execution_time=0.04,
                     created_at=datetime(2026, 1, 2, 3, 4, 5, 678901, tzinfo=timezone.utc),
                     tests=[Check(name="t", score=7.5, max_score=10, output="ok")],
                     outcome={"drift": [0.5, 0.25]})


def done(r: LabResult) -> dict:
    """What the grading process answers for ``r`` (host_child.Host._grade)."""
    return {"t": "done", "id": 1, "result": r.model_dump_json().encode(), "status": r.status,
            "score": r.score, "max_score": r.max_score, "created_at": r.created_at.isoformat()}


def test_the_body_is_the_grading_process_json_and_the_fields_are_the_results():
    r = result()
    graded = _graded(done(r))
    assert graded.body == r.model_dump_json().encode()
    assert (graded.status, graded.score, graded.max_score, graded.created_at) == \
        (r.status, r.score, r.max_score, r.created_at)
    assert graded.created_at.tzinfo is not None
    assert graded.result() == r


def test_an_answer_without_the_fields_is_read_from_its_json():
    r = result()
    reply = {"t": "done", "id": 1, "result": r.model_dump_json().encode()}
    graded = _graded(reply)
    assert graded == Graded.of(r)
    assert graded.created_at == r.created_at and graded.score == 7.5


def test_graded_of_a_result_round_trips():
    r = result()
    assert Graded.of(r).result() == r
    assert Graded.of(r).body == r.model_dump_json().encode()
