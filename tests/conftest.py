"""Shared fixtures. Trained models are cached across test runs under ``.cache/test-models``
(override with LECTURE_TEST_MODELS), so only the first run pays for training."""
from __future__ import annotations

import os
from pathlib import Path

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
