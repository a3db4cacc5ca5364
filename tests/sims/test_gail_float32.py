"""The GAIL sim computes in float32 where float64 would cost more and change nothing one can
see: the discriminator's training (weights, passes and Adam) and the distances behind the
energy distance. These tests hold it to float64 references: torch autograd with
``torch.optim.Adam`` for a live session's rounds of training, and the distances computed
directly."""
import numpy as np
import pytest
import torch
from torch.nn import functional as F

from sims import gail
from sims.learn.gail import Discriminator, energy_distance, mean_distance


class Float64Reference:
    """D's architecture and training loop in float64 torch, from D's current weights."""

    def __init__(self, D: Discriminator):
        self.params = [torch.tensor(p, dtype=torch.float64, requires_grad=True)
                       for W, b in D.layers for p in (W, b)]
        self.opt = torch.optim.Adam(self.params, lr=D.opt.lr)
        self.shift = torch.tensor(D.shift[:, 0], dtype=torch.float64)
        self.scale = torch.tensor(D.scale[:, 0], dtype=torch.float64)

    def logits(self, z: np.ndarray) -> torch.Tensor:
        h = (torch.tensor(z) - self.shift) / self.scale
        for i in range(0, len(self.params), 2):
            h = h @ self.params[i] + self.params[i + 1]
            if i < len(self.params) - 2:
                h = torch.tanh(h)
        return h[:, 0]

    def train(self, z_expert: np.ndarray, z_policy: np.ndarray, steps: int) -> None:
        n = min(len(z_expert), len(z_policy))
        z = np.concatenate([z_expert[:n], z_policy[:n]])
        y = torch.cat([torch.ones(n), torch.zeros(n)]).double()
        for _ in range(steps):
            self.opt.zero_grad()
            F.binary_cross_entropy_with_logits(self.logits(z), y).backward()
            self.opt.step()

    def theta(self) -> np.ndarray:
        return np.concatenate([p.detach().numpy().ravel() for p in self.params])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_discriminator_rounds_follow_float64_torch(seed):
    """Three rounds of a live session's Train D (20 Adam steps each, the optimiser's state
    carried over) on its own expert and policy pairs; the policy moves between rounds."""
    sim = gail.GailSim(None)
    sim.reset({}, seed)
    ref = Float64Reference(sim.D)
    start = sim.D.theta.copy()
    for _ in range(3):
        z_expert = sim.z_expert[sim.rng.permutation(len(sim.z_expert))]
        z_policy = gail.pairs(sim.S, sim.A)
        sim.D.train(z_expert, z_policy, sim.cfg.d_steps)
        ref.train(z_expert, z_policy, sim.cfg.d_steps)
        np.testing.assert_allclose(sim.D.theta, ref.theta(), rtol=0, atol=2e-5)
        want = ref.logits(sim.grid_pairs).detach().numpy()
        np.testing.assert_allclose(sim.D.logits(sim.grid_pairs), want, rtol=0,
                                   atol=1e-4 * np.abs(want).max())
        sim.policy_step()
    assert np.abs(sim.D.theta - start).max() > 0.1   # the weights did move, far beyond atol


def direct_mean_distance(p: np.ndarray, q: np.ndarray, same: bool = False) -> float:
    d = np.linalg.norm(p[:, None].astype(np.float64) - q[None], axis=-1)
    return float(d.sum() / (len(p) * (len(p) - 1)) if same else d.mean())


@pytest.mark.parametrize("spread, offset", [(0.3, 0.0), (0.3, 2.0), (0.05, 0.01), (1.0, 0.5)])
def test_distances_in_float32_match_float64(spread, offset):
    """The sim's clouds live within a few units of the origin; distances from float32
    coordinates, summed in float64, agree with float64 to far below the 4 decimals shown."""
    rng = np.random.default_rng(7)
    x = rng.normal([1.0, -1.0], spread, (200, 2))
    y = rng.normal([1.0 + offset, -1.0], spread, (200, 2))
    for p, q, same in ((x, y, False), (x, x, True), (y, x[:57], False)):
        assert mean_distance(p, q, same) == pytest.approx(direct_mean_distance(p, q, same),
                                                          rel=1e-6, abs=1e-9)
    ref = (2 * direct_mean_distance(x, y) - direct_mean_distance(x, x, same=True)
           - direct_mean_distance(y, y, same=True))
    assert abs(energy_distance(x, y) - ref) < 1e-6
