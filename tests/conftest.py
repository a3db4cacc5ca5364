"""Shared fixtures. Trained models are cached across test runs under ``.cache/test-models``
(override with LECTURE_TEST_MODELS), so only the first run pays for training."""
from __future__ import annotations

import os
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # as `lecture` does: before numpy is imported

import pytest

ROOT = Path(__file__).resolve().parent.parent
MODELS_DIR = Path(os.environ.get("LECTURE_TEST_MODELS", ROOT / ".cache" / "test-models"))


@pytest.fixture(scope="session")
def model_cache():
    from sims.cache import ModelCache
    return ModelCache(MODELS_DIR)


@pytest.fixture(scope="session")
def make_sim(model_cache):
    """``make_sim("road")`` → a fresh Sim instance with its (cached) trained models."""
    import sims

    loaded: dict[str, object] = {}

    def make(sim_id: str):
        cls = sims.load(sim_id)
        if sim_id not in loaded:
            loaded[sim_id] = model_cache.load_or_train(cls)
        return cls(loaded[sim_id])

    return make


pytest_plugins = ["tests.multi.pg"]   # PostgreSQL: the ``database_url`` fixture (SPEC §11)


@pytest.fixture
def app_factory(tmp_path, database_url):
    """``app_factory(**settings)`` → a FastAPI app on a temp data dir (no grader, no training);
    on SQLite, or on PostgreSQL where ``tests/multi/pg.py`` runs a test against both."""
    from server.app import create_app
    from server.settings import Settings

    def make(**overrides):
        opts = dict(data_dir=tmp_path / "data", train_on_startup=False, start_grader=False,
                    models_dir=MODELS_DIR, instructor_token="instructor-secret-for-tests",
                    database_url=database_url)
        opts.update(overrides)
        return create_app(Settings(**opts))

    return make


@pytest.fixture
def client(app_factory):
    from fastapi.testclient import TestClient

    with TestClient(app_factory()) as c:
        yield c


@pytest.fixture
def ws_client(app_factory):
    """A client of an app that also serves the tiny counter sim (``helpers.CounterSim``)."""
    from fastapi.testclient import TestClient
    from helpers import CounterSim

    app = app_factory()
    app.state.runtime.sims["counter"] = CounterSim
    with TestClient(app) as c:
        yield c


@pytest.fixture
def student(client):
    """A registered student: ``{"id", "name", "token", "headers"}``."""
    r = client.post("/api/students", json={"name": "Ada"})
    assert r.status_code == 201
    body = r.json()
    return {**body, "headers": {"Authorization": f"Bearer {body['token']}"}}
