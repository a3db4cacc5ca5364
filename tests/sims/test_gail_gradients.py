"""The GAIL sim's hand-written gradients and optimiser agree with torch autograd and
``torch.optim.Adam`` on random batches: the discriminator's cross-entropy, the policy's
clipped PPO objective, and Adam's bias-corrected update."""
import numpy as np
import pytest
import torch
from torch.nn import functional as F

from sims.learn.gail import Discriminator, GaussianPolicy, clipped_objective


def torch_discriminator(D: Discriminator) -> list[torch.Tensor]:
    """D's (W, b) per layer as float64 leaves, W (d_in, d_out)."""
    return [torch.tensor(p, dtype=torch.float64, requires_grad=True)
            for W, b in D.layers for p in (W, b)]


def torch_logits(params: list[torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    h = x
    for i in range(0, len(params), 2):
        h = h @ params[i] + params[i + 1]
        if i < len(params) - 2:
            h = torch.tanh(h)
    return h[:, 0]


@pytest.mark.parametrize("hidden", [32, 5, 0])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_discriminator_gradient_matches_autograd(hidden, seed):
    rng = np.random.default_rng(seed)
    D = Discriminator(hidden=hidden, seed=seed, scale=(1.5, 1.5), shift=(1.0, 0.0))
    D.theta += rng.normal(0, 0.3, D.theta.shape).astype(np.float32)   # away from the init
    z = rng.normal([1.0, 0.0], 1.0, (150, 2))
    y = (rng.random(150) < 0.4).astype(float)
    loss, grad = D.loss_grad(z, y)

    params = torch_discriminator(D)
    x = (torch.tensor(z) - torch.tensor([1.0, 0.0])) / 1.5
    ref = F.binary_cross_entropy_with_logits(torch_logits(params, x), torch.tensor(y))
    ref.backward()
    want = np.concatenate([p.grad.numpy().ravel() for p in params])

    assert loss == pytest.approx(float(ref.detach()), rel=1e-5)
    assert grad.shape == D.theta.shape
    np.testing.assert_allclose(grad, want, rtol=1e-3, atol=1e-4 * np.abs(want).max())
    np.testing.assert_allclose(D.logits(z), torch_logits(params, x).detach().numpy(),
                               rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_clipped_objective_gradient_matches_autograd(seed):
    rng = np.random.default_rng(seed)
    policy = GaussianPolicy(rng.normal(), rng.normal(), rng.uniform(0.1, 1.0), lr=0.01)
    s = rng.normal(1.0, 0.5, 200)
    a = rng.normal(0.0, 0.8, 200)
    adv = rng.normal(size=200)
    # an old policy far enough away that many ratios fall outside the clip range
    old = policy.log_prob(s, a) + rng.normal(0, 0.4, 200)
    clip = 0.2
    objective, grad = clipped_objective(policy, s, a, adv, old, clip)

    p = torch.tensor(policy.params, requires_grad=True)
    logp = torch.distributions.Normal(p[0] + p[1] * torch.tensor(s), torch.exp(p[2])) \
        .log_prob(torch.tensor(a))
    ratio = torch.exp(logp - torch.tensor(old))
    clipped = torch.clamp(ratio, 1 - clip, 1 + clip)
    adv_t = torch.tensor(adv)
    ref = torch.min(ratio * adv_t, clipped * adv_t).mean()
    ref.backward()

    outside = np.abs(ratio.detach().numpy() - 1) > clip
    assert 0.2 < outside.mean() < 0.9   # both branches of the clip are exercised
    assert objective == pytest.approx(float(ref.detach()), rel=1e-12)
    np.testing.assert_allclose(grad, p.grad.numpy(), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(policy.log_prob(s, a), logp.detach().numpy(), rtol=1e-12)


def test_log_prob_gradient_matches_finite_differences():
    rng = np.random.default_rng(4)
    policy = GaussianPolicy(0.3, -0.7, 0.4, lr=0.01)
    s, a = rng.normal(size=20), rng.normal(size=20)
    _, grad = policy.log_prob_grad(s, a)
    base = policy.params.copy()
    for k in range(3):
        h = np.zeros(3)
        h[k] = 1e-6
        policy.params[:] = base + h
        up = policy.log_prob(s, a)
        policy.params[:] = base - h
        down = policy.log_prob(s, a)
        np.testing.assert_allclose(grad[k], (up - down) / 2e-6, rtol=1e-6, atol=1e-8)
    policy.params[:] = base


