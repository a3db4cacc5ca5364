"""Fixtures for the class-server tests: the real app (TestClient) with the in-process fake
grader, an instructor, and helpers to make students."""
from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from tests.labs.conftest import FakeGrader

INSTRUCTOR = {"Authorization": "Bearer instructor-secret-for-tests"}


@pytest.fixture
def grader():
    return FakeGrader()


@pytest.fixture
def make_client(app_factory, grader):
    clients = []

    def make(**settings):
        app = app_factory(**settings)
        c = TestClient(app)
        c.__enter__()
        app.state.grader = grader            # the lifespan left it None (start_grader=False)
        clients.append(c)
        return c

    yield make
    for c in clients:
        c.__exit__(None, None, None)


@pytest.fixture
def client(make_client):
    return make_client()


def _join(client, name="Ada", **extra) -> dict:
    r = client.post("/api/students", json={"name": name, **extra})
    assert r.status_code == 201, r.text
    body = r.json()
    return {**body, "headers": {"Authorization": f"Bearer {body['token']}"}}


@pytest.fixture
def join():
    """``join(client, name, join_code=...)`` → the new student with ``headers``."""
    return _join


@pytest.fixture
def instructor():
    return dict(INSTRUCTOR)
