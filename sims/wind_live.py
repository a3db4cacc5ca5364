"""The wind sim's live episode in Python floats (``LiveWorld``): what a session steps 30 times a
second, kept apart from the world model the students are trained in (``sims.wind.World``),
which it follows exactly."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .wind import WindConfig


class LiveWorld:
    """``World`` for the live episode's few robots, in Python floats: the same draws, the same
    arithmetic in the same order, so it follows ``World`` exactly (the contract suite checks
    it) at a fraction of the cost — a live step must fit 200 sessions at 30 fps on one core.
    Every robot meets the same gusts and sensor noise (``noise``: one episode's draws, one
    row). Positions and velocities are floats and ``obs`` holds each robot's latest senses;
    only the first robot (the student's) keeps a history, in a ring buffer written twice so
    that the last K entries are always one contiguous numpy view (``history``, what the
    student reads). The calm pre-roll is the same for every robot (same noise, the same
    wind-free expert), so it is stepped once, for one robot, and copied.
    """

    def __init__(self, noise: dict[str, np.ndarray], cfg: WindConfig, gain: tuple[float, float],
                 robots: int = 2):
        self.cfg = cfg
        self.gusts = noise["gust"][0].tolist()
        self.sensor = noise["sensor"][0].ravel().tolist()   # step k: x noise 2k, v noise 2k+1
        K, g, e = cfg.history, self.gusts, self.sensor
        sx, sv, dt, u_max = cfg.sensor_x, cfg.sensor_v, cfg.dt, cfg.u_max
        k0, k1 = gain                   # the expert's LQR gain (``wind.lqr_gain_floats``)
        x = v = 0.0
        xo, vo = x + sx * e[0], v + sv * e[1]
        rows: list[float] = []
        for k in range(K):              # World's pre-roll: the wind-free expert in calm air
            u = min(max(-0.0 - k0 * xo - k1 * vo, -u_max), u_max)
            v = v + dt * (u + 0.0 + g[k])
            x = x + dt * v
            xo, vo = x + sx * e[2 * k + 2], v + sv * e[2 * k + 3]
            rows += (xo, vo, u)
        self.k = K
        self.x, self.v = [x] * robots, [v] * robots
        self.obs = [[xo, vo] for _ in range(robots)]
        self._flat = np.array(rows + rows)  # one index per number: (xo, vo, u) per slot
        self._ring = self._flat.reshape(1, 2 * K, 3)
        self._head = 0                  # the window is _ring[:, head:head + K]

    @property
    def t(self) -> int:
        return self.k - self.cfg.history

    @property
    def history(self) -> np.ndarray:
        """(1, K, 3) the first robot's last K (sensed x, sensed v, action), oldest first."""
        return self._ring[:, self._head:self._head + self.cfg.history]

    def step(self, u: list[float], wind: list[float]) -> None:
        cfg, k = self.cfg, self.k
        dt, u_max, sx, sv = cfg.dt, cfg.u_max, cfg.sensor_x, cfg.sensor_v
        g = self.gusts[k]
        ex, ev = self.sensor[2 * k + 2], self.sensor[2 * k + 3]
        self.k = k + 1
        xs, vs, obs = self.x, self.v, []
        for j in range(len(u)):
            a = min(max(u[j], -u_max), u_max)
            if j == 0:
                u0 = a
            v = vs[j] + dt * (a + wind[j] + g)
            x = xs[j] + dt * v
            xs[j], vs[j] = x, v
            obs.append([x + sx * ex, v + sv * ev])
        self.obs = obs
        flat, h, K = self._flat, self._head, cfg.history
        xo, vo = obs[0]
        for i in (3 * h, 3 * (h + K)):  # the oldest slot and its mirror become the newest
            flat[i], flat[i + 1], flat[i + 2] = xo, vo, u0
        self._head = (h + 1) % K
