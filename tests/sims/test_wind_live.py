"""The wind sim's live episode (``LiveWorld``, the students' one-robot path, the frame) is the
vectorised world's episode exactly: same frames, same history, over many seeded episodes in
which the wind slider moves."""
import numpy as np
import pytest

from sims import wind


@pytest.fixture(scope="module")
def sim(make_sim):
    return make_sim("wind")


def reference_frames(sim, student: str, seed: int, winds: list[float]):
    """The episode as ``World`` and the array policies drive it (robot and ghost a batch of
    two; ``Student.estimate`` through the module, ``Teacher.act`` on arrays): the frame after
    reset, then after every step, the wind of step t being ``winds[t]``."""
    noise = wind.make_noise(np.random.default_rng(seed), 1, sim.cfg)
    world = wind.World({k: np.repeat(a, 2, axis=0) for k, a in noise.items()}, sim.cfg)
    policy = sim.students[student]

    def frame(w, est):
        return {"t": world.t, "x": wind.r4(world.x[0]), "ghost": wind.r4(world.x[1]),
                "wind": wind.r4(w), "estimate": wind.r4(est), "student": student}

    yield frame(winds[0], policy.estimate(world.history[:1])[0]), world.history[:1].copy()
    for w in winds:
        w_hat = policy.estimate(world.history[:1])
        u_robot = sim.teacher.act(world.history[:1, -1, :2], w_hat)
        u_ghost = sim.teacher.act(world.history[1:, -1, :2], np.array([w]))
        world.step(np.concatenate([u_robot, u_ghost]), np.full(2, w))
        yield frame(w, w_hat[0]), world.history[:1].copy()


@pytest.mark.parametrize("student", ["history", "memoryless"])
def test_live_episodes_equal_the_vectorised_world(sim, student):
    rng = np.random.default_rng(123)
    for seed in range(20):
        winds = np.full(sim.cfg.steps, rng.uniform(-1.5, 1.5))
        winds[rng.integers(1, sim.cfg.steps):] = rng.uniform(-1.5, 1.5)   # the slider moves
        winds = [float(w) for w in np.round(winds, 3)]
        expected = reference_frames(sim, student, seed, winds)
        frame, history = next(expected)
        assert sim.reset({"wind": winds[0], "student": student}, seed) == frame
        assert np.array_equal(sim.world.history, history)
        for t, w in enumerate(winds):
            sim.set_params({"wind": w})
            frame, history = next(expected)
            assert sim.step() == frame, (seed, t)
            assert np.array_equal(sim.world.history, history), (seed, t)
            assert sim.state() == frame
        assert sim.done and sim.step() == frame


@pytest.mark.parametrize("student", ["history", "memoryless", "history_bc"])
def test_one_robots_action_and_estimate_equal_the_batch_path(sim, student):
    """``Student.act`` on one history (the live path, in floats) returns what the array path
    (the module, then ``Teacher.act``) gives for that history, bit for bit."""
    s = sim.students[student]
    rng = np.random.default_rng(7)
    for _ in range(500):
        h = rng.standard_normal((1, sim.cfg.history, 3)) * rng.uniform(0.01, 3.0, 3)
        u, w_hat = s.act(h)
        ref_w = s.module(s.features(h))[:, 0] * wind.CHANNEL_SCALE[wind.U_PREV]
        ref_u = sim.teacher.act(h[:, -1, :2], ref_w)
        assert np.array_equal(w_hat, ref_w) and np.array_equal(u, ref_u)
        assert w_hat.shape == u.shape == (1,)
        assert s.estimate_one(h) == ref_w[0]


def test_a_deeper_module_takes_the_array_path_for_one_robot_too(sim):
    """A module that is not a single linear layer has no dot-product shortcut: one robot's
    estimate and action are the array path's."""
    from sims.learn.nets import mlp, to_weights
    s = wind.Student(to_weights(mlp(2, 1, hidden=8, layers=1, seed=3)), sim.teacher, 1, 2)
    h = np.random.default_rng(1).standard_normal((1, sim.cfg.history, 3))
    ref_w = s.estimate(h)
    u, w_hat = s.act(h)
    assert np.array_equal(w_hat, ref_w) and s.estimate_one(h) == ref_w[0]
    assert np.array_equal(u, sim.teacher.act(h[:, -1, :2], ref_w))
