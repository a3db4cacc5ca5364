"""The generic BC/DAgger pieces: β schedule, the mixing collector, aggregation, the loop."""
import numpy as np

from sims.learn import dagger as D
from sims.learn.bc import bc, zero_one_loss


def test_beta_schedule_starts_with_the_expert_and_ramps_down():
    assert D.beta(0) == 1.0
    assert D.beta(5, 10) == 0.5
    assert D.beta(12, 10) == 0.0
    assert D.beta_exponential(3, 0.5) == 0.125


def test_mixture_executes_the_learner_with_probability_one_minus_beta():
    learner = lambda s: np.zeros(len(s), np.int64)
    expert = lambda s: np.ones(len(s), np.int64)
    act = D.mixture(learner, expert, 0.3, np.random.default_rng(0))
    assert abs(act(np.zeros((20000, 1))).mean() - 0.3) < 0.02
    assert (D.mixture(learner, expert, 0.0, np.random.default_rng(0))(np.zeros((5, 1))) == 0).all()


def test_collector_always_stores_the_experts_label():
    expert = lambda s: (s[:, 0] > 0).astype(np.int64)
    learner = lambda s: np.full(len(s), 7)

    def rollout_fn(act, rng):
        states = rng.normal(size=(100, 1))
        act(states)
        return states

    states, labels = D.collect(rollout_fn, learner, expert, np.random.default_rng(0))
    assert (labels == expert(states)).all()


def test_aggregate_keeps_every_round():
    a = (np.zeros((3, 2)), np.zeros(3))
    b = (np.ones((2, 2)), np.ones(2))
    assert D.aggregate(None, a) is a
    data = D.aggregate(a, b)
    assert data[0].shape == (5, 2) and data[1].tolist() == [0, 0, 0, 1, 1]


def test_dagger_adds_the_learners_states_labelled_by_the_expert():
    """A chain world: the expert always says "go to 0"; a memorising learner only knows the
    states it was shown. DAgger's rounds reach the states the demos never visited."""
    expert = lambda s: -np.sign(s[:, 0]).astype(np.int64)

    def fit_fn(states, labels, warm):
        table = dict(zip(states[:, 0].tolist(), labels.tolist()))
        return lambda s: np.array([table.get(x, 1) for x in s[:, 0].tolist()], np.int64)

    def rollout_fn(act, rng):
        x = rng.integers(-3, 4, 16)          # the learner starts off the demonstrated state
        visited = []
        for _ in range(6):
            visited.append(x.copy())
            x = x + act(x[:, None])
        return np.concatenate(visited)[:, None]

    demos = (np.zeros((4, 1), np.int64), np.zeros(4, np.int64))
    rounds = []
    policy, history = D.dagger(rollout_fn, expert, fit_fn, 3, demos=demos,
                               beta_fn=lambda i: 0.0, rng=np.random.default_rng(0),
                               on_round=lambda i, p, info: rounds.append(info.dataset_size))
    assert [h.round for h in history] == [0, 1, 2, 3]
    assert rounds == sorted(rounds) and rounds[0] == 4
    probe = np.arange(-3, 4)[:, None]
    assert (policy(probe) == expert(probe)).all()
    assert zero_one_loss(bc(*demos, fit_fn)(probe), expert(probe)).sum() > 0
