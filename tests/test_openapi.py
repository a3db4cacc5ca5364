"""The OpenAPI document describes what the server really does (SPEC §10): schemathesis
generates requests for every HTTP operation in ``/openapi.json`` — with a student's token and
with the instructor's — and checks each reply: no 5xx, no server exception, a status code
the document declares for that operation, and a body that matches the declared schema (the
error model ``{"detail": str}`` for 401/403/404/413/422/429/503).

A bounded number of cases per operation in ``make test``; more with
``LECTURE_OPENAPI_EXAMPLES`` (``make bench`` sets it)."""
from __future__ import annotations

import logging
import os

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (content_type_conformance, response_schema_conformance,
                                               status_code_conformance)

EXAMPLES = int(os.environ.get("LECTURE_OPENAPI_EXAMPLES", "8"))
INSTRUCTOR = "instructor-secret-for-tests"
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance,
          response_schema_conformance]


PUBLIC = ["/api/lecture", "/api/chapters", "/api/chapters/{chapter_id}", "/api/quizzes",
          "/api/sims", "/api/labs", "/api/labs/{lab_id}", "/healthz"]


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.settings import Settings
    from tests.conftest import MODELS_DIR
    from tests.labs.conftest import FakeGrader

    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("openapi"), models_dir=MODELS_DIR,
                              train_on_startup=False, start_grader=False, viser=False,
                              instructor_token=INSTRUCTOR, register_limit="0/minute",
                              quiz_limit="0/minute"))
    with TestClient(app) as client:
        app.state.grader = FakeGrader()
        token = client.post("/api/students", json={"name": "Schema"}).json()["token"]
        yield app, {"student": token, "instructor": INSTRUCTOR}


@pytest.fixture(scope="module")
def api_schema(served):
    app, _ = served
    return schemathesis.openapi.from_asgi("/openapi.json", app)


@pytest.fixture(autouse=True)
def no_server_exceptions(caplog):
    caplog.set_level(logging.ERROR)
    yield
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR and r.exc_info]
    assert not errors, errors[0].getMessage()


def _check_every_operation(schema, token: str) -> None:
    failures = []
    for result in schema.get_all_operations():
        operation = result.ok()

        @given(case=operation.as_strategy())
        @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                  suppress_health_check=list(HealthCheck), phases=[Phase.explicit, Phase.generate])
        def check(case):
            case.call_and_validate(headers={"Authorization": f"Bearer {token}"}, checks=CHECKS)

        try:
            check()
        except (Exception, BaseExceptionGroup) as e:  # noqa: BLE001 - all listed at the end
            parts = e.exceptions if isinstance(e, BaseExceptionGroup) else [e]
            failures.append(f"{operation.label}: " + " | ".join(
                " ".join(str(p).split())[:400] for p in parts))
    assert not failures, f"{len(failures)} operations:\n\n" + "\n\n".join(failures)


def test_every_reply_to_a_student_is_documented(api_schema, served):
    _check_every_operation(api_schema, served[1]["student"])


def test_every_reply_to_the_instructor_is_documented(api_schema, served):
    _check_every_operation(api_schema, served[1]["instructor"])


def test_the_document_declares_the_real_error_model_and_public_endpoints(served):
    app, _ = served
    doc = app.openapi()
    assert "HTTPValidationError" not in doc["components"]["schemas"]
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            for code, reply in op["responses"].items():
                if code.startswith(("4", "5")):
                    ref = reply["content"]["application/json"]["schema"]["$ref"]
                    assert ref.endswith("/ErrorOut"), (method, path, code)
    for path in PUBLIC:
        security = doc["paths"][path]["get"].get("security")
        assert security is None or {} in security, (path, security)   # no token needed
