"""The imitation bench's world: a winding lane that forks around a rock, a kinematic car,
the two demonstrators (one always takes the left fork, one the right) and the position servo.

Everything is vectorised over a batch of cars: positions are arrays of shape (n,).
Lane frame: ``e = y − c(x)`` is the lateral offset from the centre line (left is +),
``ψ = θ − atan c′(x)`` the heading relative to it; the fork's branches run at ``e = ±d(x)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class World:
    """Geometry and dynamics of the bench (lengths in lane units, angles in radians)."""
    length: float = 18.0
    """the lane runs from x = 0 to x = length"""
    half_width: float = 0.5
    """half-width W of the lane (and of each branch)"""
    rock_x: float = 12.4
    """the rock sits on the centre line here"""
    rock_r: float = 0.45
    """rock radius: a car whose centre comes closer has hit it"""
    fork_d: float = 1.0
    """the branches' offset D from the centre line beside the rock"""
    fork_in: tuple[float, float] = (3.6, 0.6)
    """the branches split from rock_x − 3.6 and are fully apart by rock_x − 0.6"""
    fork_out: tuple[float, float] = (0.6, 3.0)
    """... and merge again between rock_x + 0.6 and rock_x + 3.0"""
    speed: float = 0.1
    """distance travelled per step"""
    omega_max: float = 0.15
    """heading change per step at full steering (u = ±1)"""
    skid: float = 0.6
    """a step's sideways skid is noise × skid × N(0, 1) lane units"""
    servo_gain: float = 1.5
    """the servo's feedback: heading correction (rad) per unit of lateral error"""
    undecided: float = 0.25
    """the middle half of the lane, |e| < this (half of W), where the chunk learners' labels
    still come from either demonstrator (``chunk_labeller``)"""
    max_steps: int = 260
    """an episode that has not reached the end by then counts as a failure"""


W0 = World()


# ---- geometry ------------------------------------------------------------------------------

def _smoothstep(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


def _winding(x):
    return 0.6 * np.sin(2 * np.pi * x / 8.0) + 0.2 * np.sin(2 * np.pi * x / 5.0 + 1.0)


def _envelope(x, w: World | None = None):
    """1 on the winding stretches, 0 on the straight stretch around the fork."""
    w = w or W0
    a, b = w.rock_x - w.fork_in[0] - 2.0, w.rock_x - w.fork_in[0] - 0.3
    c, e = w.rock_x + w.fork_out[1] + 0.3, w.rock_x + w.fork_out[1] + 2.0
    return 1 - _smoothstep((x - a) / (b - a)) + _smoothstep((x - c) / (e - c))


def _centre_exact(x):
    return _envelope(x) * _winding(x) + (1 - _envelope(x)) * _winding(W0.rock_x)


def _fork_exact(x, w: World):
    a, b = w.rock_x - w.fork_in[0], w.rock_x - w.fork_in[1]
    c, e = w.rock_x + w.fork_out[0], w.rock_x + w.fork_out[1]
    rise = _smoothstep((x - a) / (b - a))
    fall = 1 - _smoothstep((x - c) / (e - c))
    return w.fork_d * np.where(x < c, rise, fall)


# The geometry is tabulated once on a fine grid, columns [c, c′, c″, d, d′], and read by linear
# interpolation: a handful of numpy operations for any number of stations, which keeps a live
# step far below 0.1 ms.
_X0, _DX = -2.0, 0.005
_GRID = np.arange(_X0, 24.0, _DX)
_TABLE = np.stack([_centre_exact(_GRID),
                   np.gradient(_centre_exact(_GRID), _DX),
                   np.gradient(np.gradient(_centre_exact(_GRID), _DX), _DX),
                   _fork_exact(_GRID, W0),
                   np.gradient(_fork_exact(_GRID, W0), _DX)], axis=-1)      # (G, 5)
_STEP = np.diff(_TABLE, axis=0, append=_TABLE[-1:])                      # row i+1 − row i


def lookup(xq):
    """The table's columns [c, c′, c″, d, d′] at xq (any shape) → xq.shape + (5,)."""
    j = np.minimum(np.maximum(np.asarray(xq) * (1 / _DX) - _X0 / _DX, 0.0), len(_GRID) - 1.0)
    i = j.astype(np.intp)
    return _TABLE[i] + _STEP[i] * (j - i)[..., None]


def _clip1(u):
    """clip to [−1, 1] (two ufuncs: cheaper than np.clip on tiny arrays)."""
    return np.minimum(np.maximum(u, -1.0), 1.0)


def centre(x):
    """c(x): the lane's centre line — winding, straight where it forks around the rock."""
    return lookup(x)[..., 0]


def centre_slope(x):
    return lookup(x)[..., 1]


def curvature(x):
    """c″(x), the centre line's bending (what the steering must follow)."""
    return lookup(x)[..., 2]


def fork(x, w: World = W0):
    """d(x) ≥ 0: how far each branch runs from the centre line (0 outside the fork)."""
    return lookup(x)[..., 3]


def lane_frame(x, y, theta):
    """(e, ψ): lateral offset and relative heading."""
    return y - centre(x), theta - np.arctan(centre_slope(x))


#: the stations (ahead of the car) at which a policy reads the road
_OBS_AHEAD = np.array([0.0, -W0.speed / 2, 0.6, 0.8, 1.6])


_OBS_STATION = np.array([0, 2, 0, 3, 4])      # c″(x), c″(x+0.6), d(x), d(x+0.8), d(x+1.6)
_OBS_COLUMN = np.array([2, 2, 3, 3, 3])
_OBS_SCALE = np.array([0.5, 0.5, 1.0, 1.0, 1.0])


def observe(x, y, theta, w: World = W0):
    """What every learned policy sees (n, 7): the car relative to the lane's centre line and
    the road ahead, as a driver perceives them. The heading is judged against the centre
    line's direction at the rear axle (half a step behind the car).

    [e, 4ψ, c″(x)/2, c″(x+0.6)/2, d(x), d(x+0.8), d(x+1.6)] — d says how far the fork has
    opened here and ahead (the same for both branches: nothing in it says which to take).
    """
    g = lookup(np.asarray(x, dtype=np.float64)[:, None] + _OBS_AHEAD)     # (n, 5 stations, 5)
    out = np.empty((len(g), 7))
    out[:, 0] = y - g[:, 0, 0]
    out[:, 1] = 4 * (theta - np.arctan(g[:, 1, 1]))
    out[:, 2:] = g[:, _OBS_STATION, _OBS_COLUMN] * _OBS_SCALE
    return out


OBS_DIM = 7


# ---- dynamics ------------------------------------------------------------------------------

def step_cars(x, y, theta, u, noise, rng, w: World = W0):
    """One step: steer by u ∈ [−1, 1], drive ``speed`` ahead, then skid sideways by
    noise · skid · ξ (ξ ~ N(0, 1), one draw per car). Returns the new (x, y, θ)."""
    theta = theta + w.omega_max * _clip1(u)
    skid = noise * w.skid * rng.standard_normal(np.shape(x))
    return x + w.speed * np.cos(theta), y + w.speed * np.sin(theta) + skid, theta


ROCK_Y = float(_centre_exact(np.array(W0.rock_x)))


def failures(x, y, w: World = W0):
    """(lane_departure, rock_hit) booleans for cars at (x, y)."""
    g = lookup(x)
    departed = np.abs(y - g[..., 0]) > w.half_width + g[..., 3]
    hit = (x - w.rock_x) ** 2 + (y - ROCK_Y) ** 2 < w.rock_r ** 2
    return departed & ~hit, hit


# ---- the position servo and the demonstrators ------------------------------------------------

def servo(x, y, theta, path, w: World = W0):
    """The car's position control: steer to follow ``path(x′ (n, k)) → y′ (n, k)``.

    Feed-forward: head along the chord to the path point one step ahead, so a car on the path
    stays on it exactly; feedback: turn back towards the path by ``servo_gain`` rad per unit of
    lateral error (at most 0.6 rad off the chord).
    """
    x = np.asarray(x, dtype=np.float64)
    p0, p1 = path(np.stack([x, x + w.speed], axis=-1)).T               # (n,) each
    dx = w.speed / np.sqrt(1 + ((p1 - p0) / w.speed) ** 2)
    chord = np.arctan2(path((x + dx)[:, None])[:, 0] - p0, dx)
    heading = chord - 0.6 * _clip1(w.servo_gain / 0.6 * (y - p0))
    return _clip1((heading - theta) / w.omega_max)


def demonstrator_side(side, x, y, w: World = W0):
    """The fork a demonstrator steers for: its own (side = ±1) until the car reaches the rock;
    from the rock's leading edge on, the side the car is on (it cannot cross the rock there)."""
    committed = x >= w.rock_x - w.rock_r
    return np.where(committed, np.where(y >= centre(x), 1.0, -1.0), side)


def chunk_labeller(side, x, y, w: World = W0):
    """Whose chunk labels a state for the chunk learners, when demonstrator ``side`` is asked:
    that demonstrator while the car is in the middle half of the lane (|e| < ``undecided``),
    where either fork is an easy reach; the one whose fork is on the car's side once the car
    is farther out. A policy that draws a fresh chunk every few steps is so never shown a chunk
    that cuts back across the lane from a car already out on one side."""
    e = y - centre(x)
    return np.where(np.abs(e) >= w.undecided, np.where(e >= 0, 1.0, -1.0), side)


def expert_steer(side, x, y, theta, w: World = W0):
    """The demonstrator's steering: the servo aimed at its branch (noise-free, queryable)."""
    s = demonstrator_side(side, x, y, w)[:, None]

    def path(xq):
        g = lookup(xq)
        return g[..., 0] + s * g[..., 3]

    return servo(x, y, theta, path, w)


#: a position chunk: the lane-frame offsets e at x0 + Δ, x0 + 2Δ, …, x0 + HΔ
CHUNK_H = 8
CHUNK_DX = 0.2
#: chunks are normalised into [−1, 1] for the generative models by this scale
CHUNK_SCALE = 1.6


def expert_chunk(side, x, y, theta, w: World = W0):
    """The positions the demonstrator would drive through from here (n, H), normalised.

    Rolls the noise-free demonstrator forward and reads its lane-frame offset at the chunk's
    x-stations: the "action chunk" of position control (Diffusion Policy, ACT).
    """
    x, y, theta = (np.array(a, dtype=np.float64) for a in (x, y, theta))
    x0 = x.copy()
    stations = x0[:, None] + CHUNK_DX * np.arange(1, CHUNK_H + 1)[None, :]   # (n, H)
    xs, ys = [x], [y]
    n_steps = int(np.ceil(CHUNK_H * CHUNK_DX / (w.speed * 0.8))) + 2
    rng = np.random.default_rng(0)
    for _ in range(n_steps):
        u = expert_steer(side, x, y, theta, w)
        x, y, theta = step_cars(x, y, theta, u, 0.0, rng, w)
        xs.append(x)
        ys.append(y)
    X, Y = np.stack(xs, 1), np.stack(ys, 1)                    # (n, steps + 1), x increasing
    E = Y - centre(X)
    rows = np.arange(len(x0))[:, None]
    k = np.clip((X[:, None, :] < stations[:, :, None]).sum(-1), 1, X.shape[1] - 1)  # (n, H)
    xa, xb, ea, eb = X[rows, k - 1], X[rows, k], E[rows, k - 1], E[rows, k]
    out = ea + (eb - ea) * (stations - xa) / np.maximum(xb - xa, 1e-9)
    return out / CHUNK_SCALE


def chunk_path(plan, plan_x0):
    """The world-frame path ``x′ → y′`` a plan (n, H) made at x = plan_x0 asks the servo to follow
    (piecewise linear between stations, flat beyond its ends)."""
    E = plan * CHUNK_SCALE                                       # (n, H) lane-frame offsets
    rows = np.arange(len(plan))[:, None]

    def path(xq):                                                # xq (n, k)
        j = np.minimum(np.maximum((xq - plan_x0[:, None]) / CHUNK_DX - 1.0, 0.0), CHUNK_H - 1.0)
        lo = np.minimum(j.astype(np.intp), CHUNK_H - 2)          # station below, (n, k)
        frac = j - lo
        return centre(xq) + E[rows, lo] * (1 - frac) + E[rows, lo + 1] * frac

    return path
