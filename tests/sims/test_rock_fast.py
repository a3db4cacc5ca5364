"""rock's live step is cut to the bone for 200 sessions at 30 fps: the policies' fast paths
and the live drive must give, to the bit, what their plain definitions give (kept here as
the reference: numpy's clip of the network, ``NumpyMDN.sample``, and the live drive as it
was written first, float by float)."""
from __future__ import annotations

import numpy as np
import pytest

import sims.rock as rock
from sims.learn.gmm import NumpyMDN


def reference_policy(sim, name: str):
    """The policy as first defined: ``np.clip`` of the net, or of ``NumpyMDN.sample``."""
    if name == "mean":
        net = sim.policies["mean"].net
        return lambda obs, rng: np.clip(net(obs), -1, 1)
    mdn = NumpyMDN(sim.models["multimodal"])
    return lambda obs, rng: np.clip(mdn.sample(obs, rng), -1.0, 1.0)


def reference_frames(policy, name: str, n: int, seed: int, cfg: rock.RockConfig = rock.CFG):
    """The live run as first written (per car, per step, in floats): its frame after reset
    and after every step."""
    rng = np.random.default_rng(seed)
    k = 0
    ys = (cfg.start_spread * rng.standard_normal(n)).tolist()
    crashed, stopped_at = [False] * n, [-1] * n
    plan = [[0.0] * cfg.horizon for _ in range(n)]

    def frame():
        i = k % cfg.execute
        path = [[] for _ in ys]
        if i != 0 and k < cfg.steps:
            path = []
            for y, row in zip(ys, plan):
                total, out = 0.0, []
                for u in row[i:cfg.execute]:
                    total += u
                    out.append(round((y + cfg.u_max * total) * 1e3) / 1e3)
                path.append(out)
        return {"step": k, "y": [round(y * 1e4) / 1e4 for y in ys], "crashed": list(crashed),
                "at": [s if s >= 0 else k for s in stopped_at], "plan": path,
                "replanned": k % cfg.execute == 0, "policy": name}

    yield frame()
    while k < cfg.steps:
        i = k % cfg.execute
        if i == 0:
            plan = policy(rock.observe(np.full(n, k), np.array(ys), cfg), rng).tolist()
        z = rng.standard_normal(n).tolist()
        k += 1
        near = abs(k - cfg.rock_step) <= cfg.rock_half_length
        for j in range(n):
            if crashed[j]:
                continue
            u = min(max(plan[j][i], -1.0), 1.0)
            y = min(max(ys[j] + cfg.u_max * u + cfg.noise * z[j], -1.0), 1.0)
            ys[j] = y
            if near and abs(y) < cfg.rock_half_width + cfg.car_half_width:
                crashed[j], stopped_at[j] = True, k
        yield frame()


@pytest.fixture(scope="module")
def sim(make_sim):
    return make_sim("rock")


@pytest.mark.parametrize("name", rock.POLICIES)
def test_the_fast_policies_give_the_reference_chunks(sim, name):
    fast, ref = sim.policies[name], reference_policy(sim, name)
    draw = np.random.default_rng(11)
    for trial in range(60):
        n = int(draw.integers(1, 400)) if trial % 3 == 0 else int(draw.integers(1, 13))
        obs = np.stack([draw.uniform(-1.2, 1.2, n), draw.normal(0.0, 1.5, n)], axis=1)
        a = fast(obs, np.random.default_rng(trial))
        b = ref(obs, np.random.default_rng(trial))
        assert a.shape == b.shape == (n, rock.CFG.horizon)
        assert np.array_equal(a, b), f"trial {trial}"


def test_the_mixture_really_mixes(sim):
    """Where the demos branch, the fast sampler picks both swerves (the check above would
    also pass for a sampler that copied a wrong pick into both)."""
    obs = np.tile([[0.0, 0.0]], (400, 1))                  # step 24 on the centre line
    chunks = sim.policies["multimodal"](obs, np.random.default_rng(0))
    mean_turn = chunks[:, :8].mean(axis=1)
    assert (mean_turn < -0.3).mean() > 0.3 and (mean_turn > 0.3).mean() > 0.3


@pytest.mark.parametrize("name", rock.POLICIES)
def test_the_live_run_gives_the_reference_frames(sim, name):
    """Many seeded runs, every car count: each frame equals the first definition's."""
    policy = reference_policy(sim, name)
    for seed in range(40):
        cars = 1 + seed % 12
        frames = [sim.reset({"policy": name, "cars": cars}, seed)]
        while not sim.done:
            frames.append(sim.step())
        assert frames == list(reference_frames(policy, name, cars, seed)), f"seed {seed}"


def test_evaluate_drives_the_reference_policies(sim):
    """``evaluate``'s vectorised drives with the fast policies are the reference's."""
    for i, name in enumerate(rock.POLICIES):
        drives = [rock.Drive(p, 300, np.random.default_rng([5, i]))
                  for p in (sim.policies[name], reference_policy(sim, name))]
        for d in drives:
            while not d.done:
                d.step()
        fast, ref = drives
        assert np.array_equal(fast.y, ref.y) and np.array_equal(fast.commands, ref.commands)
        assert np.array_equal(fast.crashed, ref.crashed)
