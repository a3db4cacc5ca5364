"""Chapter 2 — why DAgger beats the quadratic: the ε·H² and ε·H bounds, measured on the road.

The theory curves are the two bounds with the same per-step error ε: behaviour cloning's
cost grows like ε·H² (Ross & Bagnell 2010), DAgger's like ε·H (Ross, Gordon & Bagnell 2011).
The measured points drive the chapter-0 ``road`` world with its own trained BC and DAgger
policies (nothing is re-implemented here) and count the imitation cost of each episode: the
steps at which the executed action differs from the expert's action in the state the car is
in (slips included). Episodes run the full horizon (no crash ends them), so a lost car keeps
paying: after its first slip BC errs at nearly every later step (≈ ε·H²/2 in all), while
DAgger steers back and pays O(1) per slip (≈ ε·H).

Streaming: the points are measured by the ``measure`` command (and ``evaluate``), one horizon
at a time, each reported through ``progress(..., data={partial points})`` as soon as it is
done; the live run sweeps the horizon cursor and drives a small fleet of cars so the running
cost of both policies grows on screen next to the theory.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from . import road
from .base import (EVAL_SEED, Command, Evaluate, Param, ProgressFn, Sim, StateModel,
                   no_progress)
from .params import args_model
from .learn.bc import zero_one_loss


@dataclass(frozen=True)
class BoundsConfig:
    """What ``bounds`` adds to the road's models (nothing trained) and how it measures."""
    points: int = 6
    """horizons measured, spaced geometrically from ``min_horizon`` to ``max_horizon``"""
    min_horizon: int = 10
    """the shortest measured horizon"""
    live_cars: int = 64
    """cars per policy in the live run's fleet"""


CFG = BoundsConfig()


def horizons(max_horizon: int, points: int = CFG.points, min_horizon: int = CFG.min_horizon) -> list[int]:
    """Geometrically spaced whole horizons from ``min_horizon`` to ``max_horizon``."""
    lo = min(min_horizon, max_horizon)
    hs = np.rint(lo * (max_horizon / lo) ** (np.arange(points) / (points - 1)))
    return [int(h) for h in np.unique(hs)]


def imitation_cost(policy, epsilon: float, horizon: int, episodes: int,
                   rng: np.random.Generator) -> tuple[float, float]:
    """Mean and standard error of the per-episode 0–1 imitation cost over full-length drives."""
    cost = road.rollout(policy, epsilon, episodes, horizon, rng, stop_on_crash=False)["cost"]
    return float(cost.mean()), float(cost.std(ddof=1) / np.sqrt(episodes)) if episodes > 1 else 0.0


def loglog_slope(hs, costs, ses=None) -> float | None:
    """Slope of log cost against log H by least squares, weighted by 1/σ(log cost) ≈ cost/se
    when standard errors are given (the short horizons see few slips, so they are noisier).
    Points with zero cost are skipped."""
    h, c = np.asarray(hs, float), np.asarray(costs, float)
    keep = c > 0
    if keep.sum() < 2:
        return None
    w = None
    if ses is not None:
        se = np.maximum(np.asarray(ses, float)[keep], 1e-9)
        w = c[keep] / se
    return float(np.polyfit(np.log(h[keep]), np.log(c[keep]), 1, w=w)[0])


def fleet_step(policies: dict, E: np.ndarray, Psi: np.ndarray, h: int, epsilon: float,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One step of the live fleet, vectorised as ``road.rollout`` steps: the first half of the
    cars driven by BC, the rest by DAgger, all at road step ``h``. Returns the new E and Ψ
    and each car's 0–1 imitation cost of the step. (``BoundsSim.step`` is this step with
    table lookups per curvature.)"""
    n2 = len(E)
    s = np.full(n2, h, np.int64)
    obs = road.observation_index(np.stack([E, Psi, s], axis=1))
    chosen = np.where(np.arange(n2) < n2 // 2, policies["bc"].table[obs],
                      policies["dagger"].table[obs])
    u, pick = rng.random((2, n2))                       # a slip's draw, and which other bin
    shift = 1 + (pick * (road.N_ACTIONS - 1)).astype(np.int64)
    executed = road.slip(chosen, epsilon, u, shift)
    cost = zero_one_loss(executed, road.EXPERT_TABLE_ARRAY[obs])
    E, Psi, _ = road.advance(E, Psi, s, executed)
    return E, Psi, cost


class BoundsState(StateModel):
    """The live sweep: the fleet's mean imitation cost so far against the two bounds."""
    h: int
    """horizon reached (steps driven)"""
    epsilon: float
    max_horizon: int
    bc_bound: float
    """min(ε·h², h) (mistakes per episode; no episode of h steps costs more than h)"""
    dagger_bound: float
    """ε·h (mistakes per episode)"""
    bc_cost: float
    """mean mistakes per BC car so far"""
    dagger_cost: float
    """mean mistakes per DAgger car so far"""


class BoundsScene(StateModel):
    min_horizon: int
    points: int
    """horizons measured per sweep"""
    live_cars: int
    """cars per policy in the live fleet"""
    horizon_limit: int
    """the largest max_horizon a student may pick"""


#: (bc policy, dagger policy, (k, k ahead) → the live step's tables), shared by every live
#: fleet of the same policies: a class's 200 fleets build them once, not each its own
_Tables = tuple[Any, Any, dict[tuple[int, int], tuple[np.ndarray, ...]]]
_shared_tables: list[_Tables] = []


def _tables_of(bc: Any, dagger: Any) -> _Tables:
    for held in _shared_tables:
        if held[0] is bc and held[1] is dagger:
            return held
    held = (bc, dagger, {})
    _shared_tables.append(held)
    del _shared_tables[:-4]
    return held


#: the live step's cell of a car held as (E + E_SENSE, Ψ + PSI_SENSE): ``take(mode="clip")``
#: of these saturates each sensor, the row's and the column's part of the clipped cell
_ROWS = np.arange(2 * road.E_SENSE + 1, dtype=np.int64) * (2 * road.PSI_SENSE + 1)
_COLS = np.arange(2 * road.PSI_SENSE + 1, dtype=np.int64)
_CELLS = len(_ROWS) * len(_COLS)
#: each car's policy block in the step's tables: BC's cars first, then DAgger's
_BLOCK = np.repeat(np.array([0, _CELLS], np.int64), CFG.live_cars)
#: (2n cars, 2 halves): the halves' sums of a per-car count in one product
_HALVES = np.repeat(np.eye(2, dtype=np.int64), CFG.live_cars, axis=0)


EVALUATION = Evaluate({"episodes": Param("int", 1000, min=1, max=2000,
                                         label="episodes per horizon")},
                      what="{episodes} episodes per horizon")


class BoundsSim(Sim):
    id = "bounds"
    title = "BC's quadratic vs. DAgger's linear cost"
    chapter = 2
    params = {
        "epsilon": Param("float", 0.002, min=0.001, max=0.2, label="Per-step error ε",
                         help="small, so ε·H ≪ 1 across the chart; try the lecture's 0.05"),
        "max_horizon": Param("int", 200, min=20, max=400, label="Max horizon H"),
    }
    evaluation = EVALUATION
    commands = {"measure": Command(
        "Measure", help="measure both policies' cost at each horizon, the points streaming in",
        args=args_model("MeasureArgs", {**EVALUATION.args, "seed": EVAL_SEED}),
        with_params=True)}
    labels = {"bc": "BC", "dagger": "DAgger"}
    #: the models are road's: its config and source are part of this cache key too
    sources = ("sims.road",)
    State, Scene = BoundsState, BoundsScene

    @classmethod
    def config(cls):
        return (CFG, road.CFG)

    @classmethod
    def train(cls, progress: ProgressFn = no_progress) -> dict:
        return road.train_policies(road.CFG, progress)

    def __init__(self, models: dict):
        super().__init__(models)
        self.policies = road.load_policies(models)
        self._tables: _Tables | None = None     # the step's lookup tables (``_tables_of``)

    # ---- the live run: sweep H, drive a fleet of cars, accumulate their cost ----------------
    def scene(self) -> dict:
        return {"min_horizon": CFG.min_horizon, "points": CFG.points,
                "live_cars": CFG.live_cars, "horizon_limit": self.params["max_horizon"].max}

    def start(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        n = CFG.live_cars
        # one fleet of 2n cars: the first n driven by BC, the rest by DAgger, each held as
        # (E + E_SENSE, Ψ + PSI_SENSE) (``E`` and ``Psi`` give the road's)
        self._e = np.full(2 * n, road.E_SENSE, np.int64)
        self._psi = np.full(2 * n, road.PSI_SENSE, np.int64)
        self.cost = np.zeros(2 * n, np.int64)
        self.h = 0
        self._totals = [0, 0]        # the two halves' cost sums, kept as the cars pay

    @property
    def E(self) -> np.ndarray:
        """Each car's lateral offset E (2n,)."""
        return self._e - road.E_SENSE

    @property
    def Psi(self) -> np.ndarray:
        """Each car's heading error Ψ (2n,)."""
        return self._psi - road.PSI_SENSE

    def step(self) -> dict:
        """One step of the fleet: ``fleet_step`` with the cars' cells and the policies'
        actions looked up in tables per road curvature (≈ 14 numpy calls where no car slips,
        as at the default ε nearly every step; the same draws and the same integers, which a
        test checks against ``fleet_step``)."""
        if self.done:
            return self.state()
        h = self.h
        k0 = road.K_LIST[h]
        chosen, wanted, paid, turn = self._lookup(k0, road.K_LIST[h + road.K_AHEAD])
        cell = _ROWS.take(self._e, mode="clip")
        cell += _COLS.take(self._psi, mode="clip")
        cell += _BLOCK
        draws = self.rng.random((2, len(cell)))     # a slip's draw, and which other bin
        u, eps = draws[0], self.p["epsilon"]
        if u[u.argmin()] < eps:      # some car slips (cheaper to ask than count_nonzero)
            shift = 1 + (draws[1] * (road.N_ACTIONS - 1)).astype(np.int64)
            executed = chosen.take(cell)
            executed = np.where(u < eps, (executed + shift) % road.N_ACTIONS, executed)
            mistakes = (executed != wanted.take(cell)).astype(np.int64)
            executed -= 2 + k0
        else:                        # no slip: each cell's mistake and turn from the tables
            mistakes = paid.take(cell)
            executed = turn.take(cell)
        self.cost += mistakes
        bc, dagger = mistakes.dot(_HALVES).tolist()
        self._totals[0] += bc
        self._totals[1] += dagger
        self._psi += executed
        self._e += self._psi
        self._e -= road.PSI_SENSE
        self.h += 1
        return self.state()

    def _lookup(self, k0: int, k1: int) -> tuple[np.ndarray, ...]:
        """For the curvatures (k, k ahead) of this step, by clipped cell and policy block
        (``_BLOCK``): the policy's action, the expert's, whether they differ (the mistake of a
        step without a slip) and the change of Ψ the policy's action makes."""
        bc, dagger = self.policies["bc"], self.policies["dagger"]
        tables = self._tables
        if tables is None or tables[0] is not bc or tables[1] is not dagger:
            tables = self._tables = _tables_of(bc, dagger)
        held = tables[2].get((k0, k1))
        if held is None:
            col = (k0 + 1) * 3 + k1 + 1     # observation_index = cell · 9 + col
            expert = road.EXPERT_TABLE_ARRAY.reshape(-1, 9)[:, col]
            chosen = np.concatenate([self.policies[name].table.reshape(-1, 9)[:, col]
                                     for name in ("bc", "dagger")]).astype(np.int64)
            wanted = np.concatenate([expert, expert]).astype(np.int64)
            held = tables[2][(k0, k1)] = (chosen, wanted, (chosen != wanted).astype(np.int64),
                                          chosen - (2 + k0))
        return held

    def state(self) -> dict:
        eps, h = self.p["epsilon"], self.h
        n = len(self.cost) // 2
        return {"h": h, "epsilon": eps, "max_horizon": self.p["max_horizon"],
                "bc_bound": round(min(eps * h * h, h), 4), "dagger_bound": round(eps * h, 4),
                "bc_cost": round(self._totals[0] / n, 4),
                "dagger_cost": round(self._totals[1] / n, 4)}

    @property
    def done(self) -> bool:
        return self.h >= self.p["max_horizon"]

    def summary(self) -> dict:
        st = self.state()
        return {k: st[k] for k in ("h", "bc_cost", "dagger_cost", "bc_bound", "dagger_bound")}

    # ---- measurement ------------------------------------------------------------------------
    def cmd_measure(self, args: dict, progress: ProgressFn = no_progress) -> dict:
        """``evaluate`` at the sliders' values (unless named), streamed as ``measure``."""
        return self.evaluate(**args, progress=progress, task="measure")

    def evaluate(self, *, progress: ProgressFn = no_progress, epsilon: float = 0.002,
                 max_horizon: int = 200, episodes: int = 1000, seed: int = 0,
                 task: str = "evaluate", **_) -> dict:
        hs = horizons(max_horizon)
        out: dict[str, Any] = {"epsilon": epsilon, "max_horizon": max_horizon, "episodes": episodes,
               "horizons": [], "bc_cost": [], "dagger_cost": [], "bc_se": [], "dagger_se": []}
        for j, h in enumerate(hs):
            for i, (name, policy) in enumerate(self.policies.items()):
                mean, se = imitation_cost(policy, epsilon, h, episodes,
                                          np.random.default_rng([seed, i, j]))
                out[f"{name}_cost"].append(round(mean, 4))
                out[f"{name}_se"].append(round(se, 4))
            out["horizons"].append(h)
            progress(task, j + 1, len(hs), data={"epsilon": epsilon, "max_horizon": max_horizon,
                                                  "horizons": list(out["horizons"]),
                                                  "bc_cost": list(out["bc_cost"]),
                                                  "dagger_cost": list(out["dagger_cost"])})
        for name in self.policies:
            slope = loglog_slope(out["horizons"], out[f"{name}_cost"], out[f"{name}_se"])
            out[f"{name}_slope"] = None if slope is None else round(slope, 3)
        return out
