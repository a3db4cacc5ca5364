"""sims/learn/ddpm.py against the trusted reference: diffusers' DDPMScheduler / DDIMScheduler.

diffusers is a test-only dependency; a plain import so a missing test extra fails loudly.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from diffusers import DDIMScheduler, DDPMScheduler

from sims.learn import ddpm
from sims.learn.ddpm import (EpsNetConfig, NumpyEpsNet, Schedule, denoise_step, sample,
                             train_eps_net)

T = 100


def reference_ddpm() -> DDPMScheduler:
    return DDPMScheduler(num_train_timesteps=T, beta_schedule="squaredcos_cap_v2",
                         clip_sample=True, prediction_type="epsilon", variance_type="fixed_small")


def reference_ddim() -> DDIMScheduler:
    return DDIMScheduler(num_train_timesteps=T, beta_schedule="squaredcos_cap_v2",
                         clip_sample=True, prediction_type="epsilon")


def test_betas_and_alphas_cumprod_match_diffusers():
    ours, ref = Schedule(T), reference_ddpm()
    # diffusers stores float32; ours is float64
    np.testing.assert_allclose(ours.betas, ref.betas.numpy(), rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(ours.alphas, ref.alphas.numpy(), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(ours.alphas_cumprod, ref.alphas_cumprod.numpy(), rtol=1e-5,
                               atol=1e-7)


def test_schedule_reference_values_from_the_notes():
    s = Schedule(T)
    assert s.betas[0] == pytest.approx(6.31e-4, rel=5e-3)
    assert s.betas[49] == pytest.approx(0.0306, rel=5e-3)
    assert s.betas[99] == 0.999
    assert s.alphas_cumprod[49] == pytest.approx(0.494, abs=1e-3)
    assert np.all(np.diff(s.alphas_cumprod) < 0)


def test_training_timesteps_match_diffusers():
    np.testing.assert_array_equal(Schedule(T).timesteps, reference_ddpm().timesteps.numpy())


@pytest.mark.parametrize("n", [1, 3, 7, 10, 16, 30, 50, 100])
def test_inference_timesteps_use_leading_spacing_like_diffusers(n):
    ref = reference_ddpm()
    ref.set_timesteps(n)
    ours = Schedule(T).set_timesteps(n)
    np.testing.assert_array_equal(ours, ref.timesteps.numpy())
    for t in ours:
        assert Schedule.previous_timestep(int(t), ours) == int(ref.previous_timestep(int(t)))


def test_add_noise_matches_diffusers():
    rng = np.random.default_rng(0)
    x0 = rng.uniform(-1, 1, (64, 5))
    noise = rng.standard_normal((64, 5))
    t = rng.integers(0, T, 64)
    ours = Schedule(T).add_noise(x0, noise, t)
    ref = reference_ddpm().add_noise(torch.tensor(x0, dtype=torch.float32),
                                     torch.tensor(noise, dtype=torch.float32), torch.tensor(t))
    np.testing.assert_allclose(ours, ref.numpy(), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("n", [100, 10, 7])
def test_ddpm_step_matches_diffusers_with_the_same_noise(n):
    """Both draw z from identically seeded torch generators, so the noise is the same."""
    ours, ref = Schedule(T), reference_ddpm()
    ref.set_timesteps(n)
    ts = ours.set_timesteps(n)
    rng = np.random.default_rng(1)
    g_ref, g_ours = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    x = rng.standard_normal((32, 4))
    for t in ts:
        t = int(t)
        eps = rng.standard_normal((32, 4)) * 1.5        # large ε̂ so clipping x̂0 matters
        x32 = torch.tensor(x, dtype=torch.float32)
        want = ref.step(torch.tensor(eps, dtype=torch.float32), t, x32, generator=g_ref)
        z = torch.randn(x32.shape, generator=g_ours, dtype=torch.float32).numpy() if t > 0 else None
        got = ours.ddpm_step(eps, t, x, Schedule.previous_timestep(t, ts), z=z)
        np.testing.assert_allclose(got, want.prev_sample.numpy(), rtol=1e-4, atol=1e-4)
        x = want.prev_sample.numpy().astype(np.float64)  # walk the reference trajectory


def test_ddpm_step_default_previous_timestep_is_t_minus_one():
    s = Schedule(T)
    x, eps, z = np.full((2, 1), 0.3), np.full((2, 1), 0.1), np.full((2, 1), 0.5)
    assert np.array_equal(s.ddpm_step(eps, 40, x, z=z), s.ddpm_step(eps, 40, x, 39, z=z))


def test_last_ddpm_step_adds_no_noise():
    s = Schedule(T)
    x, eps = np.full((3, 1), 0.2), np.zeros((3, 1))
    a = s.ddpm_step(eps, 0, x, -1, rng=np.random.default_rng(0))
    b = s.ddpm_step(eps, 0, x, -1, rng=np.random.default_rng(1))
    assert np.array_equal(a, b)


@pytest.mark.parametrize("n", [10, 8, 100])
def test_ddim_step_matches_diffusers_at_eta_zero(n):
    ours, ref = Schedule(T), reference_ddim()
    ref.set_timesteps(n)
    ts = ours.set_timesteps(n)
    np.testing.assert_array_equal(ts, ref.timesteps.numpy())
    rng = np.random.default_rng(2)
    x = rng.standard_normal((16, 3))
    for t in ts:
        t = int(t)
        eps = rng.standard_normal((16, 3)) * 1.5
        want = ref.step(torch.tensor(eps, dtype=torch.float32), t,
                        torch.tensor(x, dtype=torch.float32), eta=0.0).prev_sample.numpy()
        got = ours.ddim_step(eps, t, x, Schedule.previous_timestep(t, ts))
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
        x = want.astype(np.float64)


def test_x0_prediction_is_clipped_to_unit_range():
    s = Schedule(T)
    x0 = s.predict_x0(np.full((1, 1), -10.0), 50, np.full((1, 1), 0.0))
    assert x0[0, 0] == 1.0


def bimodal_data() -> np.ndarray:
    rng = np.random.default_rng(0)
    return (np.where(rng.random(4000) < 0.5, -0.6, 0.6) + 0.05 * rng.standard_normal(4000))[:, None]


BIMODAL_CFG = EpsNetConfig(iters=2500, hidden=64, batch_size=512, lr=3e-3)


@pytest.fixture(scope="module")
def bimodal_weights():
    return train_eps_net(bimodal_data(), None, BIMODAL_CFG)


@pytest.fixture(scope="module")
def bimodal_net(bimodal_weights):
    return NumpyEpsNet(bimodal_weights)


def near_the_two_modes(weights, seed=3) -> float:
    x = sample(NumpyEpsNet(weights), Schedule(T), None, 1000, 20, "ddim", np.random.default_rng(seed))
    return float((np.minimum(abs(x - 0.6), abs(x + 0.6)) < 0.2).mean())


@pytest.fixture(scope="module")
def small_net():
    """A barely trained net: enough for properties that hold for any ε-network."""
    rng = np.random.default_rng(1)
    return NumpyEpsNet(train_eps_net(rng.uniform(-1, 1, (64, 1)), None,
                                     EpsNetConfig(iters=20, hidden=16)))


def test_numpy_net_matches_the_torch_net():
    cfg = EpsNetConfig(iters=20, hidden=16, layers=2)
    rng = np.random.default_rng(0)
    w = train_eps_net(rng.uniform(-1, 1, (100, 3)), rng.standard_normal((100, 2)), cfg)
    net = NumpyEpsNet(w)
    from sims.learn.ddpm import _eps_mlp, timestep_embedding
    tnet = _eps_mlp(3 + cfg.t_dim + 2, 3, cfg)
    with torch.no_grad():
        for p, v in zip(tnet.parameters(), w["layers"]):
            p.copy_(v)
    x, c, t = rng.standard_normal((5, 3)), rng.standard_normal((5, 2)), np.array([0, 9, 50, 99, 3])
    inp = np.concatenate([x, timestep_embedding(t, cfg.t_dim), c], axis=1)
    want = tnet(torch.tensor(inp, dtype=torch.float32)).detach().numpy()
    np.testing.assert_allclose(net(x, t, c), want, rtol=1e-4, atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("sampler,steps", [("ddpm", 100), ("ddim", 20)])
def test_trained_sampler_lands_in_the_two_modes(bimodal_net, sampler, steps):
    x = sample(bimodal_net, Schedule(T), None, 1000, steps, sampler, np.random.default_rng(3))[:, 0]
    near = np.minimum(abs(x - 0.6), abs(x + 0.6)) < 0.2
    assert near.mean() >= 0.9
    assert 0.35 <= (x < 0).mean() <= 0.65


def test_sampling_is_deterministic_given_the_seed(small_net):
    s = Schedule(T)
    a, ta = sample(small_net, s, None, 8, 20, "ddpm", np.random.default_rng(5), True)
    b, tb = sample(small_net, s, None, 8, 20, "ddpm", np.random.default_rng(5), True)
    assert ta.shape == (21, 8, 1)
    assert np.array_equal(a, b) and np.array_equal(ta, tb)
    assert np.array_equal(ta[-1], a)


def test_denoise_step_rejects_an_unknown_sampler(small_net):
    with pytest.raises(ValueError):
        denoise_step(small_net, Schedule(T), np.zeros((1, 1)), 5, 4, None, "euler",
                     np.random.default_rng(0))


@pytest.mark.parametrize("steps, cond_dim", [(8, 3), (10, 0), (1, 2)])
def test_ddim_sampler_matches_the_reference_sampling_loop(steps, cond_dim):
    """The precomputed live sampler is the same DDIM as ``sample(..., "ddim")``."""
    rng = np.random.default_rng(0)
    x0 = rng.uniform(-0.8, 0.8, size=(64, 4))
    cond = rng.normal(size=(64, cond_dim)) if cond_dim else None
    weights = ddpm.train_eps_net(x0, cond, ddpm.EpsNetConfig(hidden=16, layers=2, iters=5))
    net, schedule = ddpm.NumpyEpsNet(weights), ddpm.Schedule(int(weights["T"]))
    x_T = rng.standard_normal((5, 4))
    c = rng.normal(size=(cond_dim,)) if cond_dim else None
    expected = ddpm.sample(net, schedule, c, 5, steps, "ddim", x_T=x_T)
    got = ddpm.DDIMSampler(weights, steps)(c, x_T)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)


def test_warm_start_with_no_steps_returns_the_initial_weights():
    rng = np.random.default_rng(2)
    x0, cond = rng.uniform(-1, 1, (64, 3)), rng.standard_normal((64, 2))
    cfg = EpsNetConfig(iters=30, hidden=16, layers=2)
    first = train_eps_net(x0, cond, cfg)
    again = train_eps_net(x0, cond, EpsNetConfig(iters=0, hidden=16, layers=2, seed=7), init=first)
    assert all(torch.equal(a, b) for a, b in zip(again["layers"], first["layers"]))
    fresh = train_eps_net(x0, cond, EpsNetConfig(iters=0, hidden=16, layers=2, seed=7))
    assert not torch.equal(fresh["layers"][0], first["layers"][0])


@pytest.mark.slow
def test_a_few_warm_started_steps_keep_what_the_init_learned(bimodal_weights):
    # the net and its EMA both start from the trained weights: 40 more steps (EMA 0.995) keep
    # the two modes, where 40 steps from a fresh init (plus the EMA's lag) are nowhere near
    few = EpsNetConfig(iters=40, hidden=64, batch_size=512, lr=3e-3, seed=1)
    assert near_the_two_modes(train_eps_net(bimodal_data(), None, few, init=bimodal_weights)) >= 0.9
    assert near_the_two_modes(train_eps_net(bimodal_data(), None, few)) <= 0.6


def test_warm_start_rejects_weights_of_another_net():
    rng = np.random.default_rng(3)
    x0 = rng.uniform(-1, 1, (32, 2))
    w = train_eps_net(x0, None, EpsNetConfig(iters=2, hidden=16, layers=2))
    with pytest.raises(ValueError, match="hidden layers"):
        train_eps_net(x0, None, EpsNetConfig(iters=2, hidden=32, layers=2), init=w)
    with pytest.raises(ValueError, match="d, c, T"):
        train_eps_net(x0[:, :1], None, EpsNetConfig(iters=2, hidden=16, layers=2), init=w)
