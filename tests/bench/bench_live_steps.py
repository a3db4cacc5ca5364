"""What a live step and an evaluate cost, per sim and method: the figures behind the live
session budget (200 sessions at 30 fps share one core, so a step should cost well under
0.1 ms). Prints a table; asserts nothing. Run: ``.venv/bin/python tests/bench/bench_live_steps.py``
(uses the test model cache; CPU time, since the machine may be shared)."""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import sims  # noqa: E402
from sims.cache import ModelCache  # noqa: E402

MODELS = Path(os.environ.get("LECTURE_TEST_MODELS", ROOT / ".cache" / "test-models"))
STEPS = {"gail": 5}
EVALUATE = {"road": {"episodes": 200}, "bounds": {"episodes": 1000, "max_horizon": 80},
            "rock": {"episodes": 200}, "wind": {"episodes": 200}, "gail": {"rounds": 30},
            "denoise": {"samples": 1000}, "bench": {"episodes": 200}}


def step_cost(sim, params: dict, n: int) -> float:
    """CPU seconds per live step over ``n`` steps (episodes restarted as they end)."""
    sim.reset(params, 0)
    t0, done = time.process_time(), 0
    while done < n:
        if sim.done:
            sim.reset(params, done)
        sim.step()
        done += 1
    return (time.process_time() - t0) / n


def main() -> None:
    cache = ModelCache(MODELS)
    print(f"{'sim':8} {'params':32} {'µs / step':>10}")
    for sim_id, cls in sims.all_sims().items():
        sim = cls(cache.load_or_train(cls))
        choice = next((k for k, p in cls.params.items() if p.choices), None)
        variants = [{choice: c} for c in cls.params[choice].choices] if choice else [{}]
        for params in variants:
            cost = step_cost(sim, params, STEPS.get(sim_id, 400))
            print(f"{sim_id:8} {str(params):32} {cost * 1e6:10.1f}")
        t0 = time.process_time()
        sim.command("evaluate", EVALUATE[sim_id])
        print(f"{sim_id:8} {'evaluate ' + str(EVALUATE[sim_id]):32} "
              f"{time.process_time() - t0:9.2f} s")


if __name__ == "__main__":
    main()
