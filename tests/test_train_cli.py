"""``lecture train``: trains what is missing, keeps what is cached, side by side in worker
processes when asked, and says what it did."""
from __future__ import annotations

import shutil

import pytest

from server import training
from server.cli import main


def test_the_longest_trainings_are_handed_out_first():
    assert training.order(["wind", "bench", "gail", "road"]) == ["bench", "road", "wind", "gail"]


@pytest.mark.parametrize("jobs", [1, 2])
def test_train_keeps_cached_models_and_trains_the_missing_one(tmp_path, model_cache, capsys, jobs):
    import sims
    from sims.cache import ModelCache

    cached = model_cache.path(sims.load("bounds"))
    model_cache.load_or_train(sims.load("bounds"))
    models = tmp_path / "data" / "models"
    models.mkdir(parents=True)
    shutil.copy(cached, models / cached.name)

    assert main(["train", "bounds", "wind", "--data-dir", str(tmp_path / "data"),
                 "--jobs", str(jobs)]) == 0
    out = capsys.readouterr().out
    assert "trained 2 sim(s)" in out and "cached" in out
    fresh = ModelCache(models)
    assert fresh.is_cached(sims.load("wind")) and fresh.is_cached(sims.load("bounds"))


def test_unknown_sims_and_bad_job_counts_are_refused(tmp_path, capsys):
    assert main(["train", "nope", "--data-dir", str(tmp_path)]) == 2
    assert "unknown sim(s): nope" in capsys.readouterr().err
    assert main(["train", "wind", "--jobs", "0", "--data-dir", str(tmp_path)]) == 2
    assert "--jobs" in capsys.readouterr().err
