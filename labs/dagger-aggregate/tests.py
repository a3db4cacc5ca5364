"""Hidden tests for dagger-aggregate (trusted; they stay on the server).

The structural tests hand ``aggregate`` small datasets and compare what comes back with the
reference's answer. The integration tests run a real DAgger loop here in the parent on a small
lane-keeping task; the student's ``aggregate`` is called once per round and its return value
*is* the dataset the next policy is trained on.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from server.labs.harness import (Context, Suite, Verdict, Wrong, as_array, describe, fmt,
                                  prefetch)

TITLE = "DAgger's aggregation step"
CHAPTER = 2
FUNCTIONS = ["aggregate"]

suite = Suite()


# ---- the lane-keeping task ------------------------------------------------------------------
# obs = (y lateral offset, θ heading error, κ road curvature); act = (steering u,).
# The car follows a winding road; a learner slips by per-step execution noise on its steering.

DT = 0.1
SLIP = 0.5            # std of the learner's execution noise on steering (per step)
H_ROUND = 50          # steps per DAgger roll-out (and in the expert demonstration)
H_EVAL = 100          # steps per held-out evaluation roll-out
N_EVAL = 8            # held-out roads
ROUNDS = 5            # DAgger rounds after behavior cloning
RIDGE = 1e-3
Y_EDGE = 3.0          # the road's edge: a car that gets there stays on the verge
TH_MAX = 1.2          # heading error at which the car is sideways (rad)
U_MAX = 3.0           # steering limit


def road(rng: np.random.Generator, steps: int) -> np.ndarray:
    """Curvature along a road: a sum of two random sinusoids, (steps,)."""
    t = np.arange(steps) * DT
    kappa = np.zeros(steps)
    for _ in range(2):
        kappa += rng.uniform(0.2, 0.6) * np.sin(rng.uniform(0.3, 1.2) * t + rng.uniform(0, 2 * np.pi))
    return kappa


def expert(obs: np.ndarray) -> np.ndarray:
    """Noise-free expert: follow the curvature, steer back with a saturating correction."""
    y, th, kappa = obs[..., 0], obs[..., 1], obs[..., 2]
    return (kappa - 1.5 * np.tanh((y + 1.5 * th) / 0.8))[..., None]


def _terms(y, th, kappa) -> tuple:
    """The policy's features: a cubic polynomial in (y, θ) plus the curvature (8 terms)."""
    return (1.0, y, th, kappa, y ** 3, th ** 3, y * y * th, y * th * th)


def features(obs: np.ndarray) -> np.ndarray:
    """The features of every observation, (..., 8)."""
    return np.stack(np.broadcast_arrays(*_terms(obs[..., 0], obs[..., 1], obs[..., 2])), -1)


def fit(obs: np.ndarray, act: np.ndarray) -> np.ndarray:
    """Ridge least squares on the features: the policy's weights (8, 1)."""
    X = features(np.clip(np.nan_to_num(obs), -1e3, 1e3))
    W = np.linalg.lstsq(X.T @ X + RIDGE * np.eye(X.shape[1]), X.T @ np.nan_to_num(act), rcond=None)[0]
    return np.nan_to_num(W)


def rollout(W: np.ndarray | None, roads: np.ndarray, slips: np.ndarray,
            experts: np.ndarray | None = None) -> np.ndarray:
    """Drive each road (R, H) with policy W (None = the expert; (8, 1) for every road, or (R, 8)
    one per road, the rows where ``experts`` is True driven by the expert); visited observations
    (R, H, 3)."""
    R, H = roads.shape
    if W is not None:
        W = np.broadcast_to(W[:, 0] if W.ndim == 2 and W.shape[1] == 1 else W, (R, 8))
    y, th = np.zeros(R), np.zeros(R)
    visited = np.zeros((R, H, 3))
    visited[:, :, 2] = roads
    for t in range(H):
        visited[:, t, 0], visited[:, t, 1] = y, th
        o = visited[:, t]
        if W is None:
            u = expert(o)[:, 0]
        else:   # features(o) @ W, road by road
            u = sum(w * f for w, f in zip(W.T, _terms(y, th, roads[:, t])))
            if experts is not None:
                u = np.where(experts, expert(o)[:, 0], u)
            u = np.where(np.isnan(u), 0.0, u)          # as nan_to_num: NaN steers straight
        u = np.minimum(np.maximum(u, -U_MAX), U_MAX) + slips[:, t]
        th = np.minimum(np.maximum(th + DT * (u - roads[:, t]), -TH_MAX), TH_MAX)
        y = np.minimum(np.maximum(y + DT * np.sin(th), -Y_EDGE), Y_EDGE)
    return visited


def drifts(policies: list[np.ndarray | None], held_out: tuple[np.ndarray, np.ndarray]) -> list[float]:
    """Mean |lateral offset| over the held-out roads of each policy (None = the expert), all
    driven in one batch: policy i on every held-out road."""
    roads, slips = held_out
    P, R = len(policies), len(roads)
    W = np.stack([np.zeros(8) if p is None else p[:, 0] for p in policies])
    experts = np.repeat([p is None for p in policies], R)
    visited = rollout(np.repeat(W, R, axis=0), np.tile(roads, (P, 1)), np.tile(slips, (P, 1)),
                      experts)
    return [float(d) for d in np.mean(np.abs(visited[..., 0]), axis=1).reshape(P, R).mean(axis=1)]


def drift(W: np.ndarray | None, held_out: tuple[np.ndarray, np.ndarray]) -> float:
    """Mean |lateral offset| over the held-out roads."""
    return drifts([W], held_out)[0]


def _world(rng: np.random.Generator):
    demo_road = road(rng, H_ROUND)[None]
    held_out = (np.stack([road(rng, H_EVAL) for _ in range(N_EVAL)]),
                rng.normal(0.0, SLIP, (N_EVAL, H_EVAL)))
    demo_obs = rollout(None, demo_road, np.zeros((1, H_ROUND))).reshape(-1, 3)
    return demo_obs, expert(demo_obs), held_out


def check_dataset(value, n_expected: int | None, obs_dim: int, act_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """The (obs, act) pair aggregate returned, or Wrong explaining why it is not one."""
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise Wrong(f"aggregate returned {describe(value)}; it should return a pair "
                    f"(obs, act) — two arrays, e.g. `return obs, act`.")
    obs = as_array(value[0], "aggregate (the obs array)")
    act = as_array(value[1], "aggregate (the act array)")
    if obs.ndim != 2 or obs.shape[1] != obs_dim:
        raise Wrong(f"the obs array you returned has shape {obs.shape}; it should be "
                    f"(pairs, {obs_dim}) — one row per observation. Stack along axis 0.")
    if act.ndim != 2 or act.shape[1] != act_dim:
        raise Wrong(f"the act array you returned has shape {act.shape}; it should be "
                    f"(pairs, {act_dim}), like D_act. Stack along axis 0 and keep it 2-D.")
    if obs.shape[0] != act.shape[0]:
        raise Wrong(f"you returned {obs.shape[0]} observations but {act.shape[0]} actions; "
                    f"every observation needs exactly one label.")
    return obs, act


def run_dagger(call, ctx: Context) -> dict:
    """The whole DAgger loop with the student's aggregate (cached: two tests share it)."""
    if "dagger" in ctx.cache:
        if "raised" in ctx.cache["dagger"]:
            raise ctx.cache["dagger"]["raised"]
        return ctx.cache["dagger"]
    D_obs, D_act, held_out = _world(ctx.rng("world"))
    rng = ctx.rng("rounds")
    W = fit(D_obs, D_act)
    run: dict[str, Any] = {"bc_drift": 0.0, "expert_drift": 0.0, "drift": [], "policies": [W],
           "sizes": [len(D_obs)], "expected_sizes": [len(D_obs)], "error": None}
    ctx.cache["dagger"] = run
    try:
        _dagger_rounds(call, run, D_obs, D_act, W, held_out, rng)
    except Exception as e:  # the student's function failed: every later test says so too
        run["raised"] = e
        raise
    finally:
        # the held-out drifts feed nothing back into the loop: every round's policy, and the
        # expert, are driven over the held-out roads together once the rounds are over
        *run["drift"], run["expert_drift"] = drifts(run["policies"] + [None], held_out)
        run["bc_drift"] = run["drift"][0]
        ctx.outcome = {
            "kind": "dagger",
            "iterations": list(range(len(run["drift"]))),
            "drift": [round(d, 4) for d in run["drift"]],
            "bc_drift": round(run["bc_drift"], 4),
            "expert_drift": round(run["expert_drift"], 4),
            "dataset_sizes": run["sizes"],
            "expected_sizes": run["expected_sizes"],
        }
    return run


def _dagger_rounds(call, run, D_obs, D_act, W, held_out, rng) -> None:
    expected = len(D_obs)
    for _ in range(ROUNDS):
        slips = rng.normal(0.0, SLIP, (1, H_ROUND))
        new_obs = rollout(W, road(rng, H_ROUND)[None], slips).reshape(-1, 3)
        new_act = expert(new_obs)                      # the expert relabels what the learner saw
        expected += len(new_obs)
        try:
            obs, act = check_dataset(call("aggregate", D_obs, D_act, new_obs, new_act),
                                     None, 3, 1)
        except Wrong as e:
            run["error"] = e.message
            break
        if len(obs) != expected and "mismatch" not in run:
            rows = _rows(obs, act)
            run["mismatch"] = {
                "old_kept": _found(rows, _rows(D_obs, D_act)[[0, -1]]) == 2,
                "new_added": _found(rows, _rows(new_obs, new_act)[[0, -1]]) == 2}
        D_obs, D_act = obs, act
        if len(D_obs) == 0:
            run["error"] = "aggregate returned an empty dataset, so there was nothing to train on."
            break
        W = fit(D_obs, D_act)
        run["sizes"].append(len(D_obs))
        run["expected_sizes"].append(expected)
        run["policies"].append(W)


# ---- structural tests -------------------------------------------------------------------

def _small_case(rng: np.random.Generator, n_old: int, n_new: int, obs_dim: int = 2,
                act_dim: int = 1):
    return (rng.normal(size=(n_old, obs_dim)), rng.normal(size=(n_old, act_dim)),
            rng.normal(size=(n_new, obs_dim)), rng.normal(size=(n_new, act_dim)))


def _rows(obs: np.ndarray, act: np.ndarray) -> np.ndarray:
    return np.concatenate([obs, act], axis=1)


def _found(rows: np.ndarray, wanted: np.ndarray) -> int:
    """How many of the wanted (obs, act) rows appear among rows."""
    if len(rows) == 0:
        return 0
    return sum(bool(np.any(np.all(np.isclose(rows, w, atol=1e-9), axis=1))) for w in wanted)


def _exact_case(ctx: Context):
    """3-D observations and 2-D actions with many significant digits, non-integer."""
    return ctx.inputs("exact", lambda rng: tuple(
        c * 1e3 + 1 / 3 for c in _small_case(rng, 3, 2, obs_dim=3, act_dim=2)))


def _aggregate_small(call, ctx: Context):
    if "small" not in ctx.cache:
        case = _small_case(ctx.rng("small"), 4, 3)
        if not ctx.cache.get("announced"):   # once: the exact-values test's call travels with it
            ctx.cache["announced"] = True
            prefetch(call, ("aggregate", *case), ("aggregate", *_exact_case(ctx)))
        out = call("aggregate", *case)
        ctx.cache["small"] = (case, out)
    return ctx.cache["small"]


@suite.test("returns (obs, act) with one row per pair", 1)
def returns_pair(call, ctx: Context) -> Verdict:
    case, out = _aggregate_small(call, ctx)
    obs, act = check_dataset(out, None, 2, 1)
    return Verdict(1, f"You returned obs {obs.shape} and act {act.shape}: two stacked arrays "
                      f"with one label per observation.")


@suite.test("keeps every old pair", 2)
def keeps_old(call, ctx: Context) -> Verdict:
    (D_obs, D_act, new_obs, new_act), out = _aggregate_small(call, ctx)
    obs, act = check_dataset(out, None, 2, 1)
    kept = _found(_rows(obs, act), _rows(D_obs, D_act))
    n_old, n_new = len(D_obs), len(new_obs)
    if kept == n_old:
        return Verdict(2, f"All {n_old} pairs that were already in D are still there.")
    if len(obs) == n_new and _found(_rows(obs, act), _rows(new_obs, new_act)) == n_new:
        raise Wrong(f"Starting from {n_old} old pairs and {n_new} new ones, your dataset has "
                    f"{len(obs)} pairs; it should have {n_old + n_new}. You replaced D with this "
                    f"round's data and dropped the old pairs. DAgger only ever grows D: the "
                    f"states from earlier rounds (and the expert's demonstrations) still matter.")
    raise Wrong(f"Only {kept} of the {n_old} old (observation, label) pairs survive in what you "
                f"returned. Keep D_obs and D_act as they are, row for row, and add to them.")


@suite.test("adds every new expert-labelled pair", 2)
def adds_new(call, ctx: Context) -> Verdict:
    (D_obs, D_act, new_obs, new_act), out = _aggregate_small(call, ctx)
    obs, act = check_dataset(out, None, 2, 1)
    added = _found(_rows(obs, act), _rows(new_obs, new_act))
    n_new = len(new_obs)
    if added == n_new:
        return Verdict(2, f"All {n_new} relabelled pairs from this round made it into D.")
    if added == 0 and len(obs) == len(D_obs):
        raise Wrong(f"Your dataset still has {len(obs)} pairs after a round that brought "
                    f"{n_new} new ones; it should have {len(D_obs) + n_new}. Without the new "
                    f"pairs the policy is retrained on the same demonstrations every round, "
                    f"which is plain behavior cloning.")
    obs_ok = _found(obs, new_obs) == n_new
    if obs_ok:
        raise Wrong("The new observations are in your dataset but not with their own expert "
                    "labels: each row of new_obs must sit next to the matching row of new_act.")
    raise Wrong(f"Only {added} of the {n_new} new (observation, expert label) pairs appear in "
                f"what you returned. Add new_obs to the observations and new_act to the labels.")


@suite.test("old pairs first, then the new ones, in order", 1)
def in_order(call, ctx: Context) -> Verdict:
    case, out = _aggregate_small(call, ctx)
    obs, act = check_dataset(out, None, 2, 1)
    want_obs, want_act = ctx.ref.aggregate(*case)
    if obs.shape == want_obs.shape and np.allclose(obs, want_obs, atol=1e-9) \
            and np.allclose(act, want_act, atol=1e-9):
        return Verdict(1, "Exactly D followed by the new pairs, in their original order.")
    D_obs, _, new_obs, _ = case
    if len(obs) != len(want_obs):
        raise Wrong(f"You returned {len(obs)} pairs; the grown dataset has "
                    f"{len(D_obs)} + {len(new_obs)} = {len(want_obs)}.")
    if np.allclose(obs[:len(new_obs)], new_obs, atol=1e-9):
        raise Wrong("Every pair is there, but the new ones come first. Append them after the "
                    "old ones, so row i of D keeps meaning the same pair from round to round.")
    raise Wrong("Every pair is there but their order changed (sorting or de-duplicating?). "
                "Concatenate: old rows first, new rows after, each in its given order.")


@suite.test("values come back unchanged", 1)
def exact_values(call, ctx: Context) -> Verdict:
    case = _exact_case(ctx)
    obs, act = check_dataset(call("aggregate", *case), None, 3, 2)
    want_obs, want_act = ctx.ref.aggregate(*case)
    if obs.shape[1:] == want_obs.shape[1:] and act.shape[1:] == want_act.shape[1:] \
            and obs.shape != want_obs.shape:
        raise Wrong(f"You returned {len(obs)} rows instead of {len(want_obs)} (see the checks "
                    f"above), so the values could not be compared.")
    if obs.shape != want_obs.shape or act.shape != want_act.shape:
        raise Wrong(f"With 3-D observations and 2-D actions you returned obs {obs.shape} and act "
                    f"{act.shape}; expected {want_obs.shape} and {want_act.shape}. Don't hard-code "
                    f"the sizes: stack along the first axis whatever the dimensions are.")
    got_rows, want_rows = _rows(obs, act), _rows(want_obs, want_act)
    # compare as sets of rows: the order has its own test
    got_rows = got_rows[np.lexsort(got_rows.T[::-1])]
    want_rows = want_rows[np.lexsort(want_rows.T[::-1])]
    err = float(np.max(np.abs(got_rows - want_rows)))
    if err <= 1e-9 * 1e3:
        return Verdict(1, "The numbers come back exactly (no rounding, no integer cast), and "
                          "other observation and action sizes work too.")
    raise Wrong(f"The values changed on the way through (largest difference {fmt(err)}): "
                f"a cast to int or float32, or rounding? Keep the arrays' float64 values.")


# ---- integration: a real DAgger loop driven by the student's aggregate -----------------------

@suite.test("the dataset grows by each round's pairs", 1)
def grows(call, ctx: Context) -> Verdict:
    run = run_dagger(call, ctx)
    if run["error"]:
        raise Wrong(f"The DAgger loop stopped in round {len(run['sizes'])}: {run['error']}")
    for r, (got, want) in enumerate(zip(run["sizes"], run["expected_sizes"])):
        if got != want:
            seen = run.get("mismatch", {})
            hint = (" — the old pairs were dropped and only this round's were kept"
                    if not seen.get("old_kept") and seen.get("new_added")
                    else " — this round's relabelled pairs were never added"
                    if seen.get("old_kept") and not seen.get("new_added") else "")
            raise Wrong(f"Your dataset has {got} pairs after round {r}; it should have "
                        f"{want}{hint}. Every round adds {H_ROUND} pairs and removes none.")
    return Verdict(1, f"Over {ROUNDS} rounds D grew from {run['sizes'][0]} to "
                      f"{run['sizes'][-1]} pairs, exactly as every roll-out was added.")


@suite.test("held-out drift falls well below BC's", 2)
def drift_falls(call, ctx: Context) -> Verdict:
    run = run_dagger(call, ctx)
    if run["error"]:
        raise Wrong(f"The DAgger loop stopped in round {len(run['sizes'])}: {run['error']}")
    bc, final = run["bc_drift"], run["drift"][-1]
    ratio = final / bc
    msg = (f"Behavior cloning drifts {fmt(bc, 3)} from the centre line on average; after "
           f"{ROUNDS} DAgger rounds with your aggregation the drift is {fmt(final, 3)} "
           f"({ratio:.0%} of BC's).")
    if ratio <= 0.3:
        return Verdict(2, msg + " The relabelled recovery states taught the policy to steer "
                                "back.")
    if ratio <= 0.6:
        return Verdict(1, msg + " Better, but it should fall to under 30% of BC's.")
    raise Wrong(msg + " It should fall far below BC's: are the learner's relabelled states "
                      "reaching the training set?")
