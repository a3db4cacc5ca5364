"""The discriminator starts from ``nets.mlp``'s weights, drawn without building the modules."""
import numpy as np
import pytest

from sims.learn.gail import Discriminator
from sims.learn.nets import mlp, to_weights


@pytest.mark.parametrize("hidden", [32, 5, 0])
@pytest.mark.parametrize("seed", [0, 1, 2016, 2**31 - 1])
def test_initial_weights_are_mlps(hidden, seed):
    want = to_weights(mlp(2, 1, hidden=hidden, layers=2 if hidden else 0, seed=seed))
    D = Discriminator(hidden, seed=seed)
    assert len(D.layers) == len(want) // 2
    for (W, b), w0, b0 in zip(D.layers, want[0::2], want[1::2]):
        np.testing.assert_array_equal(W, w0.numpy().T)
        np.testing.assert_array_equal(b, b0.numpy())


def test_seeds_give_different_weights():
    a, b = Discriminator(32, seed=0), Discriminator(32, seed=1)
    assert not np.array_equal(a.theta, b.theta)
