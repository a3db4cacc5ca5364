"""denoise (SPEC §6): a DDPM over two-peaked demo actions lands in the peaks, not between."""
from __future__ import annotations

import json

import numpy as np
import pytest

from sims.base import CommandError
from sims.denoise import CFG, DEFAULT_STEPS, HOLD_FRAMES, demo_actions, landing_stats


@pytest.fixture
def sim(make_sim):
    return make_sim("denoise")


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("sampler", ["ddpm", "ddim"])
def test_samples_land_in_a_peak_never_the_valley(sim, sampler, seed):
    m = sim.evaluate(sampler=sampler, steps=DEFAULT_STEPS[sampler], samples=1000, seed=seed)
    assert m["near_mode_fraction"] >= 0.92          # SPEC: ≥ 0.9
    assert m["valley_fraction"] <= 0.04             # SPEC: ≤ 0.05
    assert 0.39 <= m["left_fraction"] <= 0.61       # SPEC: each side in [0.35, 0.65]
    assert 0.39 <= m["right_fraction"] <= 0.61


def test_evaluate_compares_both_samplers_with_mean_regression(sim):
    m = sim.evaluate(samples=1000, seed=5)
    assert set(m["methods"]) == {"ddpm", "ddim", "mean"}
    assert m["methods"]["ddim"]["steps"] == DEFAULT_STEPS["ddim"]
    for name in ("ddpm", "ddim"):
        assert m["methods"][name]["near_mode_fraction"] >= 0.9
    # the MSE regressor's single action sits in the dead valley between the peaks
    assert m["methods"]["mean"]["valley_fraction"] == 1.0
    assert m["methods"]["mean"]["near_mode_fraction"] == 0.0
    # ... and counts as neither side: it never swerved
    assert m["methods"]["mean"]["left_fraction"] == m["methods"]["mean"]["right_fraction"] == 0.0
    json.dumps(m)


@pytest.mark.parametrize("sampler", ["ddpm", "ddim"])
def test_your_row_at_a_reference_setting_gives_the_reference_numbers(sim, sampler):
    m = sim.evaluate(sampler=sampler, steps=DEFAULT_STEPS[sampler], samples=300, seed=4)
    ref = {k: v for k, v in m["methods"][sampler].items() if k != "steps"}
    assert {k: m[k] for k in ref} == ref
    other = sim.evaluate(sampler=sampler, steps=DEFAULT_STEPS[sampler] - 1, samples=300, seed=4)
    assert other["methods"][sampler] == m["methods"][sampler]   # the reference rows stand


def test_sample_is_played_by_the_page(sim):
    spec = sim.manifest()["commands"]["sample"]
    assert spec["returns_state"] and spec["then_run"]


def test_mean_regression_learns_the_demos_average(sim):
    scene = sim.scene()
    assert abs(scene["mean_action"] - scene["demo_mean"]) < 0.02
    assert abs(scene["mean_action"]) < 0.05
    lo, hi = scene["modes"]
    assert abs(scene["mean_action"]) < 0.1 * (hi - lo) / 2


def test_demos_are_two_peaked_and_normalised():
    a = demo_actions(CFG, np.random.default_rng(0))
    assert a.min() >= -1 and a.max() <= 1
    s = landing_stats(a)
    assert s["near_mode_fraction"] > 0.99 and s["valley_fraction"] == 0
    assert 0.45 < s["left_fraction"] < 0.55


def test_scene_density_has_two_peaks_and_a_valley(sim):
    scene = sim.scene()
    x, d = np.array(scene["grid"]), np.array(scene["density"])
    assert len(x) == len(d)
    peak_left, peak_right = x[np.argmax(np.where(x < 0, d, 0))], x[np.argmax(np.where(x > 0, d, 0))]
    assert peak_left == pytest.approx(-0.6, abs=0.05) and peak_right == pytest.approx(0.6, abs=0.05)
    assert d[np.abs(x) < 0.2].max() < 0.01 * d.max()
    json.dumps(scene)


def test_a_batch_streams_every_denoising_step_then_lands(sim):
    first = sim.reset({"sampler": "ddpm", "steps": 100, "count": 16}, seed=3)
    assert first["step"] == 0 and first["steps"] == 100 and len(first["candidates"]) == 16
    frames = [sim.step() for _ in range(100)]
    assert [f["step"] for f in frames] == list(range(1, 101))
    last = frames[-1]
    assert last["landed"] and last["tally"]["total"] == 16
    assert sum(min(abs(a - 0.6), abs(a + 0.6)) < 0.2 for a in last["candidates"]) >= 13
    assert len(json.dumps(last)) < 2048
    assert not sim.done


def test_the_next_batch_drops_after_a_pause(sim):
    sim.reset({"sampler": "ddim", "steps": 10, "count": 8}, seed=0)
    states = [sim.step() for _ in range(10 + HOLD_FRAMES)]
    assert states[9]["landed"] and states[-1]["batch"] == 2 and states[-1]["step"] == 0
    assert all(s["landed"] and s["batch"] == 1 for s in states[9:-1])   # held, not redealt
    assert HOLD_FRAMES >= 30                                            # ≥ 1 s at 30 fps


def test_sample_command_drops_fresh_noise_with_new_params(sim):
    sim.reset({}, seed=1)
    for _ in range(5):
        sim.step()
    out = sim.command("sample", {"sampler": "ddim", "steps": 8, "count": 5})
    assert out == {"batch": 2, "count": 5, "sampler": "ddim", "steps": 8}
    st = sim.state()
    assert st["step"] == 0 and st["steps"] == 8 and len(st["candidates"]) == 5
    with pytest.raises(CommandError):
        sim.command("sample", {"steps": 0})



def _reference_batches(sim, params: dict, seed: int, batches: int):
    """The live episode as ``ddpm.denoise_step`` draws it (a batch at x_T from the episode's
    generator, then every reverse step): x after every step, batch after batch."""
    from sims.learn import ddpm
    rng = np.random.default_rng(seed)
    for _ in range(batches):
        ts = sim.schedule.set_timesteps(params["steps"])
        x = rng.standard_normal((params["count"], 1))
        for i, t in enumerate(ts):
            prev_t = int(ts[i + 1]) if i + 1 < len(ts) else -1
            x = ddpm.denoise_step(sim.net, sim.schedule, x, int(t), prev_t, None,
                                  params["sampler"], rng)
            yield x, int(ts[i + 1]) if i + 1 < len(ts) else -1


@pytest.mark.parametrize("params, seed", [({"sampler": "ddpm", "steps": 100, "count": 24}, 0),
                                          ({"sampler": "ddpm", "steps": 7, "count": 3}, 1),
                                          ({"sampler": "ddim", "steps": 10, "count": 24}, 2),
                                          ({"sampler": "ddim", "steps": 100, "count": 64}, 3)])
def test_the_live_step_is_ddpms_denoise_step(sim, params, seed):
    """The live batch's steps (``LiveSteps``: the scalars worked out once, arrays updated in
    place) give exactly the candidates of ``ddpm.denoise_step``, step by step, over two
    batches and the pause between them; the frame's timestep and noise level agree too."""
    sim.reset(params, seed)
    expected = _reference_batches(sim, params, seed, batches=2)
    steps = compared = 0
    while sim.batch <= 2 and steps < 2 * (params["steps"] + HOLD_FRAMES):
        frame = sim.step()
        steps += 1
        if frame["landed"] and frame["step"] == params["steps"] and sim.hold:
            continue                                   # resting: nothing denoised
        if frame["step"] == 0:
            continue                                   # a fresh batch just dropped
        x, t = next(expected)
        assert np.array_equal(sim.x, x), f"step {steps}"
        assert frame["candidates"] == np.round(x[:, 0], 4).tolist()
        assert frame["t"] == t
        abar = sim.schedule.alphas_cumprod[t]
        assert frame["noise_level"] == (round(float(np.sqrt(1 - abar)), 4) if t >= 0 else 0.0)
        compared += 1
    assert compared == 2 * params["steps"] and next(expected, None) is None
