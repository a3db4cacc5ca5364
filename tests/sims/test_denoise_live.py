"""The denoise sim's live episode is ``ddpm.denoise_step``'s, frame for frame: over many seeded
episodes (either sampler, several step counts and batch sizes, params moved between batches),
every frame — candidates, step, timestep, noise level, landing, batch, tally — equals the one
the plain reverse steps give."""
import math

import numpy as np
import pytest

from sims.denoise import HOLD_FRAMES, landing_counts
from sims.learn import ddpm


@pytest.fixture(scope="module")
def sim(make_sim):
    return make_sim("denoise")


def _frame(sim, x, ts: list[int], k: int, batch: int, sampler: str, tally: dict) -> dict:
    landed = k >= len(ts)
    return {"candidates": np.round(x[:, 0], 4).tolist(), "step": k, "steps": len(ts),
            "t": -1 if landed else ts[k],
            "noise_level": 0.0 if landed else round(
                math.sqrt(1 - float(sim.schedule.alphas_cumprod[ts[k]])), 4),
            "landed": landed, "batch": batch, "sampler": sampler, "tally": dict(tally)}


def reference_frames(sim, seed: int, params_by_batch: list[dict]):
    """The episode's frames as ``ddpm.denoise_step`` draws it: the frame after reset, then one
    per step; batch b uses ``params_by_batch[b]`` (what the sliders say when it drops)."""
    rng = np.random.default_rng(seed)
    tally = {"left": 0, "right": 0, "valley": 0, "near_mode": 0, "total": 0}
    for b, p in enumerate(params_by_batch):
        ts = [int(t) for t in sim.schedule.set_timesteps(p["steps"])]
        x = rng.standard_normal((p["count"], 1))
        yield _frame(sim, x, ts, 0, b + 1, p["sampler"], tally)
        for k, t in enumerate(ts):
            prev_t = ts[k + 1] if k + 1 < len(ts) else -1
            x = ddpm.denoise_step(sim.net, sim.schedule, x, t, prev_t, None, p["sampler"], rng)
            if k + 1 == len(ts):
                for key, v in landing_counts(x[:, 0]).items():
                    tally[key] += v
                tally["total"] += len(x)
            yield _frame(sim, x, ts, k + 1, b + 1, p["sampler"], tally)
        for _ in range(HOLD_FRAMES - 1):             # the landed batch rests ...
            yield _frame(sim, x, ts, len(ts), b + 1, p["sampler"], tally)
        # ... and the step after the rest is the next batch's first frame


def random_params(rng) -> dict:
    sampler = ("ddpm", "ddim")[int(rng.integers(2))]
    return {"sampler": sampler, "steps": int(rng.choice([2, 5, 10, 33, 100])),
            "count": int(rng.integers(1, 65))}


def test_live_episodes_equal_ddpms_denoise_steps(sim):
    rng = np.random.default_rng(2024)
    for seed in range(24):
        batches = [random_params(rng) for _ in range(3)]
        expected = reference_frames(sim, seed, batches)
        assert sim.reset(batches[0], seed) == next(expected)
        for b in range(3):
            if b + 1 < len(batches):
                sim.set_params(batches[b + 1])      # moved mid-batch: applies from the next
            for _ in range(batches[b]["steps"] + HOLD_FRAMES - (b == 2)):
                frame = next(expected)
                assert sim.step() == frame, (seed, b)
        assert sim.state() == frame and next(expected, None) is None


def test_the_sample_command_drops_a_batch_that_follows_the_reference(sim):
    """A batch dropped by ``sample`` mid-batch draws the next noise from the same generator."""
    for seed in range(6):
        p0 = {"sampler": "ddim", "steps": 10, "count": 12}
        p1 = {"sampler": "ddpm", "steps": 20, "count": 7}
        sim.reset(p0, seed)
        for _ in range(4):
            sim.step()
        sim.command("sample", p1)
        rng = np.random.default_rng(seed)
        x = rng.standard_normal((12, 1))
        ts = [int(t) for t in sim.schedule.set_timesteps(10)]
        for k in range(4):
            x = ddpm.denoise_step(sim.net, sim.schedule, x, ts[k], ts[k + 1], None, "ddim", rng)
        x = rng.standard_normal((7, 1))
        assert sim.state()["candidates"] == np.round(x[:, 0], 4).tolist()
        ts = [int(t) for t in sim.schedule.set_timesteps(20)]
        for k, t in enumerate(ts):
            x = ddpm.denoise_step(sim.net, sim.schedule, x, t, ts[k + 1] if k + 1 < 20 else -1,
                                  None, "ddpm", rng)
            frame = sim.step()
            assert frame["candidates"] == np.round(x[:, 0], 4).tolist() and frame["step"] == k + 1
        assert frame["landed"] and frame["batch"] == 2
