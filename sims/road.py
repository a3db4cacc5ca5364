"""Chapter 0 — the slip that snowballs: a car on a winding road, driven by BC or by DAgger.

The world, in road coordinates on an integer lattice (small-angle kinematics):

* the road's centre line turns by ``delta·k[s]`` radians per step, k[s] ∈ {−1, 0, 1}
  (a sum of sinusoids, rounded), so it is a chain of gentle arcs;
* the car advances one road step per step; it steers with one of five bins a ∈ {−2 … 2}
  (its heading turns by ``delta·a``), so its heading error Ψ (in units of ``delta``) and its
  lateral offset E (in units of ``speed·delta``) stay integers:  Ψ ← Ψ + a − k[s],  E ← E + Ψ;
* the slip: with probability ε per step the executed action is replaced by a random other bin.

The expert is noise-free: it steers toward a look-ahead point on the centre line, so on a
clean drive it stays exactly on the line (E = Ψ = 0) and steers a = k[s]. Its demonstrations
therefore never show an offset or a heading error, and a regularised classifier trained on
them learns to steer by the road's curvature alone: after a slip it keeps the wrong heading
and drifts off. DAgger's rounds add the learner's own (slipped) states labelled by the expert,
so its classifier learns the way back. The env below never looks at which policy drives.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from .base import Evaluate, Param, ProgressFn, Sim, StateModel, no_progress
from .learn.bc import Classifier, classifier_fit_fn, zero_one_loss
from .learn.dagger import beta, dagger
from .learn.nets import FitConfig, NumpyMLP, to_weights

N_ACTIONS = 5                     # steering bins −2 … 2 (index = steer + 2)
ROAD_STEPS = 6000                 # the road's curvature is tabulated this far
K_AHEAD = 4                       # the learner also sees the curvature this many steps ahead


@dataclass(frozen=True)
class RoadConfig:
    """The world and the training recipe (its repr keys the model cache)."""
    delta: float = 0.05
    """heading change per steering bin per step (rad)"""
    speed: float = 1.0
    """distance driven per step (world units)"""
    half_width: int = 24
    """off road when |E| exceeds this (lattice units of speed·delta)"""
    crash_width: int = 36
    """crashed when |E| exceeds this (the road's edge plus a margin)"""
    horizon: int = 200
    """steps per episode of the live sim and of ``evaluate``"""
    lookahead: float = 0.25
    """expert: desired heading error = −λ·E (pure pursuit toward a point 1/λ steps ahead)"""
    psi_max: int = 3
    """expert: largest heading error it will use to get back (bins)"""
    demo_steps: int = 2000
    """clean expert demonstration length (the BC dataset)"""
    dagger_rounds: int = 6
    """DAgger rounds after round 0 (= BC)"""
    dagger_episodes: int = 32
    """learner episodes collected per DAgger round"""
    beta_rampdown: int = 4
    """linear β schedule: β_i = max(0, 1 − i / rampdown)"""
    train_epsilon: tuple[float, float] = (0.02, 0.25)
    """slip rate of the DAgger collection episodes, uniform per episode"""
    hidden: int = 64
    """MLP width (two tanh layers)"""
    bc_epochs: int = 60
    """epochs of the cold fit (BC, DAgger's round 0)"""
    round_epochs: int = 5
    """epochs of each warm-started DAgger refit"""
    batch_size: int = 512
    """minibatch of the DAgger refits (BC's dataset is small: 256)"""
    lr: float = 3e-3
    weight_decay: float = 1e-4
    """L2 regularisation: inputs the data never varies are driven to zero weight"""
    seed: int = 0


CFG = RoadConfig()


# ---- the road -------------------------------------------------------------------------------

def road_curvature(s: np.ndarray) -> np.ndarray:
    """k[s] ∈ {−1, 0, 1}: a sum of two sinusoids, rounded — arcs and straights."""
    kappa = 1.15 * np.sin(2 * np.pi * s / 64.0) + 0.75 * np.sin(2 * np.pi * s / 23.0 + 1.0)
    return np.clip(np.rint(kappa), -1, 1).astype(np.int64)


K = road_curvature(np.arange(ROAD_STEPS + K_AHEAD + 1))
K_LIST = K.tolist()


def centre_line(n: int, cfg: RoadConfig = CFG) -> tuple[np.ndarray, np.ndarray]:
    """World points P[s] (n, 2) and road headings θ[s] (n,) of the first n road steps."""
    theta = np.concatenate([[0.0], np.cumsum(cfg.delta * K[:n - 1])])
    steps = cfg.speed * np.stack([np.cos(theta), np.sin(theta)], axis=1)
    steps[0] = 0.0
    return np.cumsum(steps, axis=0), theta


# ---- dynamics, expert, observation (vectorised over episodes) --------------------------------
# a batch of states is an int array (N, 3) of columns [E, Ψ, s]

def advance(E: np.ndarray, Psi: np.ndarray, s: np.ndarray, action: np.ndarray):
    """One step with executed action indices (N,) → new (E, Ψ, s)."""
    Psi = Psi + (action - 2) - K[s]
    return E + Psi, Psi, s + 1


def slip(action: np.ndarray, epsilon, u: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """Replace each action by a uniformly random *other* bin where u < ε (shift ∈ 1 … 4)."""
    return np.where(u < epsilon, (action + shift) % N_ACTIONS, action)


def expert_action(E, Psi, k, cfg: RoadConfig = CFG) -> np.ndarray:
    """The noise-free expert's action index: hold the road's curvature k, and turn (by up to
    two bins) toward the heading error that points at the look-ahead target."""
    target = -np.sign(E) * np.clip(np.rint(cfg.lookahead * np.abs(E)), 1, cfg.psi_max)
    return (np.clip(k + np.clip(target - Psi, -2, 2), -2, 2) + 2).astype(np.int64)


def expert(states: np.ndarray, cfg: RoadConfig = CFG) -> np.ndarray:
    """The expert queried on a batch of states (N, 3) → action indices (N,)."""
    return expert_action(states[:, 0], states[:, 1], K[states[:, 2]], cfg)


E_SENSE, PSI_SENSE = 32, 8         # the learner's offset / heading sensors saturate here


def observe(E, Psi, k, k_ahead) -> np.ndarray:
    """The learner's observation (N, 4): offset and heading error (saturating sensors),
    the road's curvature here and ``K_AHEAD`` steps ahead."""
    return np.stack([np.clip(E, -E_SENSE, E_SENSE) / 4.0, np.clip(Psi, -PSI_SENSE, PSI_SENSE) / 2.0,
                     k, k_ahead], axis=1).astype(np.float64)


def features(states: np.ndarray) -> np.ndarray:
    """``observe`` for a batch of states (N, 3) → (N, 4)."""
    E, Psi, s = states[:, 0], states[:, 1], states[:, 2]
    return observe(E, Psi, K[s], K[s + K_AHEAD])


def observation_index(states: np.ndarray) -> np.ndarray:
    """Which of the finitely many distinct observations each state produces (N,)."""
    E, Psi, s = states[:, 0], states[:, 1], states[:, 2]
    e = np.clip(E, -E_SENSE, E_SENSE) + E_SENSE
    p = np.clip(Psi, -PSI_SENSE, PSI_SENSE) + PSI_SENSE
    return ((e * (2 * PSI_SENSE + 1) + p) * 3 + K[s] + 1) * 3 + K[s + K_AHEAD] + 1


def observation_index1(E: int, Psi: int, s: int) -> int:
    """``observation_index`` of one state in plain Python (the live step's fast path)."""
    e = min(max(E, -E_SENSE), E_SENSE) + E_SENSE
    p = min(max(Psi, -PSI_SENSE), PSI_SENSE) + PSI_SENSE
    return ((e * (2 * PSI_SENSE + 1) + p) * 3 + K_LIST[s] + 1) * 3 + K_LIST[s + K_AHEAD] + 1


def observation_grid() -> tuple[np.ndarray, ...]:
    """(E, Ψ, k, k_ahead) of every distinct observation, in ``observation_index`` order."""
    grids = np.meshgrid(np.arange(-E_SENSE, E_SENSE + 1), np.arange(-PSI_SENSE, PSI_SENSE + 1),
                        [-1, 0, 1], [-1, 0, 1], indexing="ij")
    return tuple(g.ravel() for g in grids)


#: the expert on every observation (it saturates inside the sensors' range, so this is exact)
_grid = observation_grid()
EXPERT_TABLE_ARRAY = expert_action(_grid[0], _grid[1], _grid[2])
del _grid
EXPERT_TABLE = EXPERT_TABLE_ARRAY.tolist()


class NetPolicy:
    """A trained classifier served by table: the observation is discrete and saturates, so
    the net's argmax is computed once for every possible observation and a step is a lookup
    (identical actions to running the net; a test checks it). states (N, 3) → actions (N,)."""

    def __init__(self, weights: list):
        self.net = NumpyMLP(weights)
        self.table = np.argmax(self.net(observe(*observation_grid())), axis=-1)
        self.table_list = self.table.tolist()

    def __call__(self, states: np.ndarray) -> np.ndarray:
        return self.table[observation_index(states)]


def rollout(policy, epsilon, episodes: int, horizon: int, rng: np.random.Generator,
            stop_on_crash: bool = True, s0: np.ndarray | int = 0, cfg: RoadConfig = CFG,
            keep_states: bool = False) -> dict:
    """Drive ``episodes`` cars in parallel for ``horizon`` steps; per-episode statistics.

    ``cost`` counts the steps whose executed action differs from the expert's action in the
    state the car is in (slips included): the 0–1 imitation loss along the car's own path.
    With ``stop_on_crash`` a car freezes once |E| > crash_width.
    """
    n = episodes
    E = np.zeros(n, np.int64)
    Psi = np.zeros(n, np.int64)
    s = np.broadcast_to(np.asarray(s0, np.int64), (n,)).copy()
    alive = np.ones(n, bool)
    out: dict[str, np.ndarray] = {k: np.zeros(n, np.int64) for k in ("cost", "off_road", "slips", "steps")}
    crash_step = np.full(n, -1, np.int64)
    visited = []
    for _ in range(horizon):
        states = np.stack([E, Psi, s], axis=1)             # (n, 3)
        if keep_states:
            visited.append(states[alive])
        u, shift = rng.random(n), rng.integers(1, N_ACTIONS, n)
        executed = slip(policy(states), epsilon, u, shift)
        live = alive.astype(np.int64)
        out["cost"] += zero_one_loss(executed, expert(states, cfg)) * live
        out["slips"] += (u < epsilon) * live
        out["steps"] += live
        E2, Psi2, s2 = advance(E, Psi, s, executed)
        E, Psi, s = np.where(alive, E2, E), np.where(alive, Psi2, Psi), np.where(alive, s2, s)
        out["off_road"] += (np.abs(E) > cfg.half_width) * live
        if stop_on_crash:
            crashed = alive & (np.abs(E) > cfg.crash_width)
            crash_step[crashed] = out["steps"][crashed]
            alive &= ~crashed
    out["crashed"] = crash_step >= 0
    if keep_states:
        out["states"] = np.concatenate(visited)
    return out


# ---- training (BC = DAgger's round 0) -------------------------------------------------------

_TRAINED: dict[RoadConfig, dict] = {}


def train_policies(cfg: RoadConfig = CFG, progress: ProgressFn = no_progress) -> dict:
    """Train BC and DAgger from cold; the result is cached on disk by ``sims.cache``.

    Memoised per process, so ``bounds`` (which measures these same policies) trains nothing
    extra when ``road`` was trained in the same run.
    """
    if cfg in _TRAINED:
        progress("train", 1, 1)
        return _TRAINED[cfg]
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    total = cfg.dagger_rounds + 1

    # the clean demonstration: the expert drives the road with no slips
    demo = rollout(expert, 0.0, 1, cfg.demo_steps, rng, keep_states=True)["states"]
    demos = (demo, expert(demo))

    def rollout_fn(act, rng):
        eps = rng.uniform(*cfg.train_epsilon, cfg.dagger_episodes)
        s0 = rng.integers(0, ROAD_STEPS - cfg.horizon, cfg.dagger_episodes)
        return rollout(act, eps, cfg.dagger_episodes, cfg.horizon, rng, s0=s0,
                       keep_states=True)["states"]

    fit_fn = classifier_fit_fn(
        features, 4, N_ACTIONS, hidden=cfg.hidden, init_seed=cfg.seed,
        cfg=FitConfig(epochs=cfg.bc_epochs, lr=cfg.lr, weight_decay=cfg.weight_decay,
                      seed=cfg.seed),
        warm_cfg=FitConfig(epochs=cfg.round_epochs, batch_size=cfg.batch_size, lr=cfg.lr,
                           weight_decay=cfg.weight_decay, seed=cfg.seed))
    saved: dict = {"history": []}

    def on_round(i: int, policy: Classifier, info) -> None:
        if i == 0:
            saved["bc"] = to_weights(policy.model)   # clone now: later rounds keep training it
        saved["history"].append({"round": i, "beta": info.beta, "new_pairs": info.new_pairs,
                                 "dataset_size": info.dataset_size})
        progress("train", i + 1, total)

    final, _ = dagger(rollout_fn, expert, fit_fn, cfg.dagger_rounds, demos=demos,
                      beta_fn=lambda i: beta(i, cfg.beta_rampdown), rng=rng, on_round=on_round)
    saved["dagger"] = to_weights(final.model)
    saved["train_seconds"] = round(time.perf_counter() - t0, 2)
    _TRAINED[cfg] = saved
    return saved


_policies: list[tuple[dict, dict[str, NetPolicy]]] = []   # (models, policies), newest last


def load_policies(models: dict) -> dict[str, NetPolicy]:
    """The policies of trained ``models`` (a fresh dict; the policies, read-only tables, are
    built once per models: building a table runs the net over every observation, ≈ 0.1 s —
    too much for each of a class's sockets)."""
    for held, policies in _policies:
        if held is models:
            return dict(policies)
    policies = {"bc": NetPolicy(models["bc"]), "dagger": NetPolicy(models["dagger"])}
    _policies.append((models, policies))
    del _policies[:-4]
    return dict(policies)


_geometry: dict[int, tuple[list, list, list]] = {}


def _live_geometry(n: int) -> tuple[list, list, list]:
    """The live car's road as Python floats — points, headings, normals of the first n
    steps — built once (read-only; a class opens 200 sockets at once)."""
    held = _geometry.get(n)
    if held is None:
        points, theta = centre_line(n)
        normals = np.stack([-np.sin(theta), np.cos(theta)], axis=1)
        held = _geometry[n] = (points.tolist(), theta.tolist(), normals.tolist())
    return held


def expert_state_error(policy, cfg: RoadConfig = CFG) -> float:
    """Share of the states on the expert's own clean drive where the policy's action is off
    the expert's (the error BC minimises, measured where BC was trained)."""
    rng = np.random.default_rng(0)
    states = rollout(expert, 0.0, 1, cfg.horizon, rng, keep_states=True)["states"]
    return float(zero_one_loss(policy(states), expert(states, cfg)).mean())


# ---- the sim --------------------------------------------------------------------------------

class RoadState(StateModel):
    """One frame of the live car (lengths in world units, angles in radians)."""
    step: int
    """steps driven this episode (0 … horizon)"""
    x: float
    """car position, world x"""
    y: float
    """car position, world y"""
    heading: float
    """car heading (rad, world frame)"""
    offset: float
    """signed lateral offset from the centre line (world units, + = left)"""
    on_road: bool
    """|offset| within the road's half width"""
    slipped: bool
    """the last executed steering was a slip (a random wrong bin)"""
    slips: int
    mistakes: int
    """steps whose executed steering differed from the expert's in that state"""
    off_road_steps: int
    crashed: bool
    steer: int
    """executed steering bin of the last step, −2 … 2"""
    expert_steer: int
    """the expert's steering bin in that state, −2 … 2"""
    method: str


class RoadScene(StateModel):
    """The road, sent once."""
    centre: list[list[float]]
    """centre line, (horizon + 2, 2) world points"""
    half_width: float
    """road half width (world units)"""
    crash_width: float
    """crashed beyond this lateral offset (world units)"""
    band_half_width: float
    """half width of the band the expert's demonstrations cover (world units)"""
    horizon: int


class RoadSim(Sim):
    id = "road"
    title = "The slip that snowballs"
    chapter = 0
    params = {
        "epsilon": Param("float", 0.06, min=0.0, max=0.3, label="Per-step error ε",
                         help="chance per step that the executed steering is a random wrong bin"),
        "method": Param("choice", "bc", choices=("bc", "dagger"), label="Policy"),
    }
    evaluation = Evaluate({"episodes": Param("int", 200, min=1, max=2000, label="episodes")})
    labels = {"bc": "BC", "dagger": "DAgger"}
    State, Scene = RoadState, RoadScene

    @classmethod
    def config(cls) -> RoadConfig:
        return CFG

    @classmethod
    def train(cls, progress: ProgressFn = no_progress) -> dict:
        return train_policies(CFG, progress)

    def __init__(self, models: dict):
        super().__init__(models)
        self.policies = load_policies(models)
        self.cfg = CFG
        self.points, self.theta, self.normals = _live_geometry(CFG.horizon + 2)

    def scene(self) -> dict:
        c = self.cfg
        unit = c.speed * c.delta
        return {
            "centre": [[round(x, 3), round(y, 3)] for x, y in self.points],
            "half_width": round(c.half_width * unit, 4),
            "crash_width": round(c.crash_width * unit, 4),
            # the expert's demonstrations lie on the centre line; the band is drawn ±1 slip wide
            "band_half_width": round(2 * unit, 4),
            "horizon": c.horizon,
        }

    def start(self, seed: int) -> None:
        # all of the episode's randomness up front: (slip draw u, which other bin) per step,
        # flat (u₀, pick₀, u₁, …): a list of pairs costs twice as much to build
        self._draws = np.random.default_rng(seed).random((self.cfg.horizon, 2)).ravel().tolist()
        self.E = self.Psi = self.s = 0
        self.t = self.slips = self.off_road = self.mistakes = 0
        self.crashed = self.slipped = False
        self.action = self.expert_action = 0

    def step(self) -> dict:
        """One step of ``rollout`` for a single car, in plain Python (≈ 10 µs)."""
        if self.done:
            return self.state()
        u, pick = self._draws[2 * self.t], self._draws[2 * self.t + 1]
        obs = observation_index1(self.E, self.Psi, self.s)
        chosen = self.policies[self.p["method"]].table_list[obs]
        self.slipped = u < self.p["epsilon"]
        executed = (chosen + 1 + int(pick * (N_ACTIONS - 1))) % N_ACTIONS if self.slipped else chosen
        wanted = EXPERT_TABLE[obs]
        self.slips += self.slipped
        self.mistakes += executed != wanted
        self.action, self.expert_action = executed - 2, wanted - 2
        self.Psi += self.action - K_LIST[self.s]
        self.E += self.Psi
        self.s += 1
        self.t += 1
        self.off_road += abs(self.E) > self.cfg.half_width
        self.crashed = abs(self.E) > self.cfg.crash_width
        return self.state()

    @property
    def noise(self) -> list[tuple[float, float]]:
        """The episode's draws: (slip draw u, which other bin) per step."""
        return list(zip(self._draws[::2], self._draws[1::2]))

    def state(self) -> dict:
        c = self.cfg
        e = self.E * c.speed * c.delta
        (px, py), (nx, ny) = self.points[self.s], self.normals[self.s]
        return {
            "step": self.t, "x": round(px + e * nx, 4), "y": round(py + e * ny, 4),
            "heading": round(self.theta[self.s] + self.Psi * c.delta, 4),
            "offset": round(e, 4), "on_road": abs(self.E) <= c.half_width,
            "slipped": self.slipped, "slips": self.slips, "mistakes": self.mistakes,
            "off_road_steps": self.off_road, "crashed": self.crashed,
            "steer": self.action, "expert_steer": self.expert_action,
            "method": self.p["method"],
        }

    @property
    def done(self) -> bool:
        return self.crashed or self.t >= self.cfg.horizon

    def summary(self) -> dict:
        return {"crashed": self.crashed, "steps": self.t, "off_road_steps": self.off_road,
                "slips": self.slips, "mistakes": self.mistakes, "method": self.p["method"]}

    def evaluate(self, *, progress: ProgressFn = no_progress, epsilon: float = 0.06,
                 episodes: int = 200, seed: int = 0, **_) -> dict:
        methods = {}
        for i, (name, policy) in enumerate(self.policies.items()):
            rng = np.random.default_rng([seed, i])
            r = rollout(policy, epsilon, episodes, self.cfg.horizon, rng, cfg=self.cfg)
            methods[name] = {
                "crash_rate": round(float(r["crashed"].mean()), 4),
                "mean_off_road_steps": round(float(r["off_road"].mean()), 3),
                "expert_state_error": round(expert_state_error(policy, self.cfg), 4),
                "own_state_error": round(float(r["cost"].sum() / r["steps"].sum()), 4),
                "mean_mistakes": round(float(r["cost"].mean()), 3),
                "mean_slips": round(float(r["slips"].mean()), 3),
                "mean_steps": round(float(r["steps"].mean()), 2),
            }
            progress("evaluate", i + 1, len(self.policies))
        return {"epsilon": epsilon, "episodes": episodes, "horizon": self.cfg.horizon,
                "methods": methods}
