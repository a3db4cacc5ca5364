"""Adam takes the same steps on Python floats (a few parameters) as with numpy."""
import numpy as np
import pytest
import torch

from sims.learn import gail
from sims.learn.gail import Adam


@pytest.mark.parametrize("size", [3, 7, gail.SMALL, 40])
def test_adam_matches_torch_adam_at_every_size(size):
    rng = np.random.default_rng(size)
    x0 = rng.normal(size=size)
    grads = rng.normal(size=(30, size)) * np.linspace(0.01, 10, size)
    ours = x0.copy()
    opt = Adam(ours, lr=0.03)
    ref = torch.tensor(x0, requires_grad=True)
    torch_opt = torch.optim.Adam([ref], lr=0.03)
    for g in grads:
        opt.step(g)
        ref.grad = torch.tensor(g)
        torch_opt.step()
        np.testing.assert_allclose(ours, ref.detach().numpy(), rtol=1e-12, atol=1e-14)
    assert not np.allclose(ours, x0)


def test_float_steps_equal_numpy_steps(monkeypatch):
    rng = np.random.default_rng(1)
    x0, grads = rng.normal(size=3), rng.normal(size=(25, 3))
    runs = []
    for small in (gail.SMALL, 0):        # Python floats, then numpy
        monkeypatch.setattr(gail, "SMALL", small)
        x = x0.copy()
        opt = Adam(x, lr=0.05)
        for g in grads:
            opt.step(g)
        runs.append((x, opt.m.copy(), opt.v.copy()))
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a, b)
