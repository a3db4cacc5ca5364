"""The labs' hidden tests compute their integration checks in batches (every DAgger policy's
held-out drift in one roll-out, GAIL's episodes without per-step compaction): the batched
computations equal the plain step-by-step definitions they replace."""
from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="module")
def dagger(labs):
    return labs.get("dagger-aggregate")._hidden


@pytest.fixture(scope="module")
def gail(labs):
    return labs.get("gail-reward")._hidden


def _drive_one(t, W, road, slips) -> np.ndarray:
    """One road driven step by step with policy W (None = the expert): the visited y's."""
    y = th = 0.0
    ys = []
    for kappa, slip in zip(road, slips):
        o = np.array([[y, th, kappa]])
        ys.append(y)
        u = t.expert(o)[0, 0] if W is None else (t.features(o) @ W)[0, 0]
        u = float(np.clip(np.nan_to_num(u), -t.U_MAX, t.U_MAX)) + slip
        th = float(np.clip(th + t.DT * (u - kappa), -t.TH_MAX, t.TH_MAX))
        y = float(np.clip(y + t.DT * np.sin(th), -t.Y_EDGE, t.Y_EDGE))
    return np.array(ys)


def test_dagger_batched_drifts_equal_each_policy_driven_alone(dagger):
    rng = np.random.default_rng(11)
    held_out = (np.stack([dagger.road(rng, dagger.H_EVAL) for _ in range(3)]),
                rng.normal(0.0, dagger.SLIP, (3, dagger.H_EVAL)))
    obs = rng.normal(size=(120, 3))
    policies = [dagger.fit(obs, dagger.expert(obs)), None,
                dagger.fit(obs, rng.normal(size=(120, 1))), np.full((8, 1), 1e308)]
    with np.errstate(over="ignore", invalid="ignore"):     # the last policy overflows on purpose
        batched = dagger.drifts(policies, held_out)
        alone = [np.mean([np.abs(_drive_one(dagger, W, r, s)) for r, s in zip(*held_out)])
                 for W in policies]
    assert batched == pytest.approx(alone, rel=1e-9, abs=1e-12)
    assert batched[1] < batched[2]          # the expert drifts less than a policy fitted to noise


def _episodes_one_by_one(t, rng, n, k, c, noise):
    """The same draws as gail's episodes (all n episodes step together), gathered per episode."""
    x = rng.uniform(-0.2, 0.2, n)
    alive = np.ones(n, bool)
    per = [[] for _ in range(n)]
    for _ in range(t.HORIZON):
        a = k * x + c + rng.normal(0.0, noise, n)
        for i in np.flatnonzero(alive):
            per[i].append((x[i], a[i]))
        x = x + a
        alive &= np.abs(x) <= 1.0
        if not alive.any():
            break
    flat = [pair for ep in per for pair in ep]
    return (np.array([p[0] for p in flat]), np.array([p[1] for p in flat]),
            np.array([len(ep) for ep in per]))


@pytest.mark.parametrize("k,c", [(0.0, 0.3), (-0.5, 0.0), (0.4, -0.1)])
def test_gail_episodes_are_gathered_episode_by_episode(gail, k, c):
    for seed in range(5):
        got = gail.episodes(np.random.default_rng(seed), 12, k, c, 0.1)
        want = _episodes_one_by_one(gail, np.random.default_rng(seed), 12, k, c, 0.1)
        for g, w in zip(got, want):
            assert g.shape == w.shape and np.array_equal(g, w)
