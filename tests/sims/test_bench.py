"""The imitation bench (chapter 8): BC drifts, DAgger stays in the lane but averages the fork
into the rock, diffusion stays in the lane and picks a fork; BC over the same chunks, data and
servo keeps the lane too, and averages the fork into the rock; the extras behave as their
nature says. Statistics over 200 seeded episodes at the default noise 0.08 (and at 0 and
the slider's top where said), two seeds each."""
from __future__ import annotations

import json

import numpy as np
import pytest

from sims import bench_policies as bp
from sims import bench_world as bw
from sims.base import CommandError
from sims.bench import METHODS

SEEDS = (0, 1)
NOISE = 0.08
EPISODES = 200


@pytest.fixture(scope="module")
def sim(make_sim):
    return make_sim("bench")


@pytest.fixture(scope="module", params=SEEDS)
def results(request, sim):
    return sim.evaluate(noise=NOISE, episodes=EPISODES, seed=request.param)["methods"]


@pytest.mark.slow
def test_bc_fails_by_drifting_or_on_the_rock(results):
    bc = results["bc"]
    assert bc["lane_departure_rate"] + bc["rock_hit_rate"] >= 0.7
    assert bc["lane_departure_rate"] >= 0.35   # it is the drift that does most of the damage


@pytest.mark.slow
def test_dagger_stays_in_lane_but_averages_into_the_rock(results):
    dagger = results["dagger"]
    assert dagger["lane_departure_rate"] <= 0.06
    assert dagger["rock_hit_rate"] >= 0.58


@pytest.mark.slow
def test_diffusion_stays_in_lane_and_picks_a_fork(results):
    diffusion = results["diffusion"]
    assert diffusion["success_rate"] >= 0.89
    assert diffusion["left_fraction"] >= 0.32
    assert diffusion["right_fraction"] >= 0.32


@pytest.mark.slow
def test_chunks_tracked_by_the_servo_keep_the_lane_without_recovery_data(results):
    assert results["bc_chunks"]["lane_departure_rate"] <= 0.05     # spec: ≤ 10 %


@pytest.mark.slow
def test_chunk_regression_averages_the_fork_at_noise_0_08(results):
    assert results["bc_chunks"]["rock_hit_rate"] >= 0.6      # spec: ≥ 50 %


@pytest.mark.slow
def test_chunk_regression_on_the_clean_runs_alone_keeps_the_lane():
    # the lane is kept by the chunk and its servo, not by the off-path states of asked_both:
    # the same regressor on the clean runs (perceived with jitter) leaves the lane as rarely
    cfg, rng = bp.TrainConfig(), np.random.default_rng(0)
    S, sides = bp.demonstrations()
    obs = bp.jitter(bw.observe(*S.T), rng, cfg.jitter_copies, cfg)
    chunks = np.tile(bw.expert_chunk(sides, *S.T), (cfg.jitter_copies, 1))
    policy = bp.make_policy(bp.train_chunk_regressor(obs, chunks, cfg))
    for seed in SEEDS:
        assert bp.drive(policy, EPISODES, NOISE, seed).departed.mean() <= 0.05


@pytest.fixture(scope="module", params=SEEDS)
def noiseless(request, sim):
    return sim.evaluate(noise=0.0, episodes=EPISODES, seed=request.param)["methods"]


@pytest.mark.slow
def test_with_no_skid_to_break_the_tie_the_mean_chunk_hits_the_rock_and_diffusion_splits(noiseless):
    assert noiseless["bc_chunks"]["rock_hit_rate"] >= 0.9
    assert noiseless["dagger"]["rock_hit_rate"] >= 0.9
    d = noiseless["diffusion"]
    assert d["success_rate"] >= 0.85 and min(d["left_fraction"], d["right_fraction"]) >= 0.3


@pytest.mark.slow
@pytest.mark.parametrize("method", ["gmm", "cvae"])
def test_sampled_generative_policies_pick_a_fork(results, method):
    r = results[method]
    assert r["rock_hit_rate"] <= 0.08
    assert r["success_rate"] >= 0.85
    assert min(r["left_fraction"], r["right_fraction"]) >= 0.3


@pytest.mark.slow
def test_diffusion_on_dagger_data_stays_in_lane_and_picks_a_fork(results):
    r = results["diffusion_dagger"]
    assert r["success_rate"] >= 0.72
    assert r["lane_departure_rate"] <= 0.05
    assert min(r["left_fraction"], r["right_fraction"]) >= 0.25


@pytest.mark.slow
def test_the_methods_still_differ_at_the_top_of_the_noise_slider(sim):
    top = sim.params["noise"].max
    m = sim.evaluate(noise=top, episodes=EPISODES, seed=0)["methods"]
    success = {k: v["success_rate"] for k, v in m.items()}
    assert max(success.values()) - min(success.values()) >= 0.3
    assert success["bc"] <= 0.1 and success["diffusion"] >= 0.3


def test_the_default_noise_is_the_chapters(sim):
    assert sim.params["noise"].default == NOISE
    assert sim.evaluate.__kwdefaults__["noise"] == NOISE


def test_bc_chunks_is_mean_regression_over_the_generative_methods_chunks(sim):
    entry = sim.models["methods"]["bc_chunks"]
    policy = bp.make_policy(entry)
    diffusion = bp.make_policy(sim.models["methods"]["diffusion"])
    assert isinstance(policy, bp.ChunkPolicy) and policy.latent_dim == 0
    assert policy.n_exec == diffusion.n_exec                 # the same re-planning
    obs = bw.observe(*np.stack(bp.start_states(3)))
    assert policy.sampler(obs, np.zeros((3, 0))).shape == (3, bw.CHUNK_H)   # the same chunks
    assert "bc_chunks" in sim.scene()["chunk_methods"]


@pytest.mark.parametrize("method", ["diffusion", "gmm", "cvae", "diffusion_dagger"])
def test_every_chunk_is_a_fresh_sample(sim, method):
    policy = bp.make_policy(sim.models["methods"][method])
    seen = []
    inner = policy.sampler
    policy.sampler = lambda obs, latent: (seen.append(latent.copy()), inner(obs, latent))[1]
    ep_rng = np.random.default_rng(0)
    policy.begin(4)
    x, y, th = bp.start_states(4)
    for _ in range(3 * policy.n_exec):
        u = policy.act(x, y, th, ep_rng)
        x, y, th = bw.step_cars(x, y, th, u, 0.0, ep_rng)
    assert len(seen) == 3 and all(z.shape == (4, policy.latent_dim) for z in seen)
    for a, b in zip(seen, seen[1:]):                         # a new draw at every re-plan
        assert not np.allclose(a, b)


def test_the_demonstrators_split_between_the_forks_and_are_noise_free(sim):
    paths = sim.scene()["expert_paths"]
    rock = sim.scene()["rock"]
    for name, sign in (("left", 1), ("right", -1)):
        at_rock = min(paths[name], key=lambda p: abs(p[0] - rock["x"]))
        assert sign * (at_rock[1] - rock["y"]) > rock["r"] + 0.3
    # no noise, no recovery: before the fork opens the demos sit exactly on the centre line
    pre = np.array([p for p in paths["left"] if p[0] < 8.0])
    assert np.abs(pre[:, 1] - bw.centre(pre[:, 0])).max() < 2e-3


def test_a_queried_demonstrator_keeps_its_fork_when_the_car_is_a_little_on_the_other_side():
    x, y = np.array([10.5]), bw.centre(np.array([10.5])) - 0.3    # a little right of centre
    assert bw.demonstrator_side(np.array([1.0]), x, y)[0] == 1.0
    x = np.array([bw.W0.rock_x])                                   # beside the rock: it can't
    assert bw.demonstrator_side(np.array([1.0]), x, bw.centre(x) - 0.6)[0] == -1.0


def test_a_chunk_label_keeps_its_fork_from_the_middle_of_the_lane_and_never_cuts_back():
    left, x = np.array([1.0]), np.array([10.5])
    assert bw.chunk_labeller(left, x, bw.centre(x) - 0.15)[0] == 1.0     # in the middle half
    assert bw.chunk_labeller(left, x, bw.centre(x) - 0.3)[0] == -1.0     # out on the right


def test_the_chunk_learners_data_says_both_forks_in_the_middle_and_one_out_on_a_side():
    rng = np.random.default_rng(0)
    S, _ = bp.demonstrations()
    cfg = bp.TrainConfig()
    obs, chunks = bp.asked_both(S, rng, cfg)
    e = obs[:, 0]
    x = np.tile(S[:, 0], 2 * cfg.jitter_copies)           # the copies keep their station
    goes_left = chunks[:, -1] > 0
    split = bw.W0.rock_x - bw.W0.fork_in[0]                        # the branches begin to part
    middle = (x > split) & (x < split + 1.0) & (np.abs(e) < 0.1)
    assert middle.sum() > 100 and 0.4 <= goes_left[middle].mean() <= 0.6
    out = (x > split) & (x < bw.W0.rock_x) & (np.abs(e) > bw.W0.undecided)
    assert out.sum() > 100 and np.all(goes_left[out] == (e[out] > 0))


@pytest.mark.parametrize("method", ["diffusion", "gmm", "cvae", "diffusion_dagger"])
def test_fresh_samples_keep_to_the_branch_the_car_is_on(sim, method):
    # a fresh draw per chunk cannot flip the car across once it is out on one branch
    policy = bp.make_policy(sim.models["methods"][method])
    S, sides = bp.demonstrations()
    on_branch = (S[:, 0] > bw.W0.rock_x - 2.0) & (S[:, 0] < bw.W0.rock_x - 0.5)
    states, side = S[on_branch], sides[on_branch]
    rng = np.random.default_rng(0)
    obs = np.repeat(bw.observe(*states.T), 20, axis=0)
    chunks = policy.sampler(obs, rng.standard_normal((len(obs), policy.latent_dim)))
    assert np.mean(np.sign(chunks[:, -1]) == np.repeat(side, 20)) >= 0.95   # a flip: 0.5


def test_evaluate_is_reproducible_and_has_every_method(sim):
    a = sim.evaluate(noise=0.05, episodes=30, seed=7)
    b = sim.command("evaluate", {"noise": 0.05, "episodes": 30, "seed": 7})
    assert a == b
    assert set(a["methods"]) == set(METHODS)
    for m in a["methods"].values():
        assert set(m) == {"success_rate", "rock_hit_rate", "lane_departure_rate",
                          "left_fraction", "right_fraction"}
        assert m["success_rate"] + m["rock_hit_rate"] + m["lane_departure_rate"] <= 1.0 + 1e-3
    json.dumps(a)


def _run(sim, params, seed):
    sim.reset(params, seed)
    frames = [sim.state()]
    while not sim.done:
        frames.append(sim.step())
    return frames


def test_frames_are_small_json_and_the_episode_ends(sim):
    frames = _run(sim, {"noise": 0.05, "method": "diffusion"}, 2)
    assert len(frames) <= bw.W0.max_steps + 1
    last = frames[-1]
    assert last["success"] or last["failure"] in ("lane_departure", "rock_hit", "timeout")
    assert max(len(json.dumps(f)) for f in frames) < 2000
    assert len(json.dumps(sim.scene())) < 20000
    assert sim.summary()["outcome"] in ("success", "lane_departure", "rock_hit", "timeout")


def _reference_episode(models, method, noise, seed, switch=None):
    """The live episode as the vectorised functions drive it (a batch of one car): every
    (x, y, θ), the outcome and the fork. ``switch=(t, method)`` hands over after step t."""
    w = bw.W0
    noise_rng, policy_rng = (np.random.default_rng(s)
                             for s in np.random.SeedSequence(seed).spawn(2))
    policy = bp.make_policy(models["methods"][method])
    policy.begin(1)
    x, y, th = bp.start_states(1)
    states, fork, outcome = [], 0.0, "timeout"
    for t in range(1, w.max_steps + 1):
        u = policy.act(x, y, th, policy_rng)
        xn, yn, thn = bw.step_cars(x, y, th, u, noise, noise_rng)
        if x[0] < w.rock_x <= xn[0]:
            fork = float(np.sign(yn[0] - bw.centre(xn[0])))
        x, y, th = xn, yn, thn
        states.append((x[0], y[0], th[0]))
        departed, hit = bw.failures(x, y)
        if hit[0] or departed[0] or x[0] >= w.length:
            outcome = "rock_hit" if hit[0] else "lane_departure" if departed[0] else "success"
            break
        if switch and t == switch[0]:
            policy = bp.make_policy(models["methods"][switch[1]])
            policy.begin(1)
    return np.array(states), outcome, fork


@pytest.mark.parametrize("method", METHODS)
def test_the_live_car_drives_as_the_vectorised_functions_do(sim, method):
    # the live step works on Python floats; it must follow the batch path to rounding
    for seed, noise in ((0, 0.05), (1, 0.08), (2, 0.15), (3, 0.0)):
        sim.reset({"noise": noise, "method": method}, seed)
        states = []
        while not sim.done:
            sim.step()
            states.append((sim.x, sim.y, sim.th))
        ref, outcome, fork = _reference_episode(sim.models, method, noise, seed)
        assert len(states) == len(ref), (seed, noise)
        assert np.allclose(np.array(states), ref, rtol=0, atol=1e-9), (seed, noise)
        assert sim.summary()["outcome"] == outcome and sim.fork == fork, (seed, noise)


@pytest.mark.parametrize("switch", [("bc", "gmm"), ("diffusion", "dagger"), ("cvae", "diffusion")])
def test_the_live_car_switches_driver_as_the_vectorised_functions_do(sim, switch):
    first, then = switch
    sim.reset({"noise": 0.08, "method": first}, 4)
    states = []
    while not sim.done:
        sim.step()
        states.append((sim.x, sim.y, sim.th))
        if sim.t == 30:
            sim.set_params({"method": then})
    ref, outcome, fork = _reference_episode(sim.models, first, 0.08, 4, switch=(30, then))
    assert len(states) == len(ref)
    assert np.allclose(np.array(states), ref, rtol=0, atol=1e-9)
    assert sim.summary()["outcome"] == outcome and sim.fork == fork


def test_the_live_plan_is_the_chunk_being_followed(sim):
    sim.reset({"noise": 0.05, "method": "diffusion"}, 1)
    for _ in range(13):
        frame = sim.step()
    plan = np.array(frame["plan"])
    assert plan.shape == (bw.CHUNK_H, 2)
    x0 = sim.policy.x0                       # planned at the last re-plan (step 9)
    assert np.allclose(plan[:, 0], x0 + bw.CHUNK_DX * np.arange(1, bw.CHUNK_H + 1), atol=1e-3)
    assert np.allclose(plan[:, 1], bw.centre(plan[:, 0]) + np.array(sim.policy.E), atol=2e-3)
    assert sim.reset({"noise": 0.05, "method": "bc"}, 1)["plan"] == []


def test_switching_method_mid_episode_keeps_the_car(sim):
    sim.reset({"noise": 0.05, "method": "bc"}, 0)
    for _ in range(10):
        sim.step()
    car = sim.state()["car"]
    sim.set_params({"method": "gmm"})
    assert sim.state()["car"] == car
    sim.step()
    assert sim.state()["method"] == "gmm"


def test_evaluate_rejects_bad_arguments(sim):
    with pytest.raises(CommandError):
        sim.command("evaluate", {"episodes": 0})
    with pytest.raises(CommandError):
        sim.command("evaluate", {"noise": -1})
