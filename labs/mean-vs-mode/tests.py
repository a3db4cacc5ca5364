"""Hidden tests for mean-vs-mode (trusted; they stay on the server).

Demonstrated steering actions at the rock are drawn here in the parent (two swerves, left and
right); the student's three functions are called on them and compared with the reference's
answers. The last test measures the averaging trap with the student's own functions and
produces the data for the result plot. Eleven calls in all, announced ahead where their
inputs are known (see ``_announce``), so they reach the child in three messages.
"""
from __future__ import annotations

import numpy as np

from server.labs.harness import Context, Suite, Verdict, Wrong, as_float, close, fmt, prefetch

TITLE = "The mean of two good swerves"
CHAPTER = 3
FUNCTIONS = ["mean_action", "miss_distance", "nearest_mode"]

suite = Suite()

SWERVE = 0.6          # the two demonstrated swerves, in steering units (left = −, right = +)
SPREAD = 0.05         # each demonstrator's own variation
ROCK = 0.25           # steering within ±ROCK of straight ahead hits the rock
MODES = np.array([-SWERVE, SWERVE])


def demos(n_left: int, n_right: int, rng: np.random.Generator) -> np.ndarray:
    a = np.concatenate([rng.normal(-SWERVE, SPREAD, n_left), rng.normal(SWERVE, SPREAD, n_right)])
    return rng.permutation(a)


def balanced(ctx: Context) -> np.ndarray:
    """This submission's demos, as many left as right swerves (drawn afresh per submission)."""
    return ctx.inputs("balanced", lambda rng: demos(20, 20, rng))


def lopsided(ctx: Context) -> np.ndarray:
    """This submission's demos, three right swerves for every left one."""
    return ctx.inputs("lopsided", lambda rng: demos(10, 30, rng))


def _mean_misconception(got: float, actions: np.ndarray) -> str | None:
    """Name the statistic the student computed instead of the mean, if we recognise it."""
    candidates = [
        ("the median", np.median(actions),
         "A median is what an absolute-error loss would learn; it jumps to the middle demo "
         "(inside the bigger group when one side is more common). Squared error is minimised "
         "by the average instead"),
        ("the midpoint of the smallest and largest demo", (actions.min() + actions.max()) / 2,
         "That only looks at two demos. Squared error weighs every demo"),
        ("the first demo", actions[0],
         "That ignores every other demonstration"),
        ("the sum of the demos", actions.sum(), "Divide by how many there are"),
        ("the mean of their absolute values", np.abs(actions).mean(),
         "Keep the signs: left swerves are negative"),
    ]
    for name, value, why in candidates:
        if close(got, float(value), 1e-6):
            return f"your value {fmt(got)} is {name}. {why}."
    return None


def _student_mean(call, ctx: Context, actions: np.ndarray) -> float:
    key = ("mean", id(actions))          # the trap test reuses the balanced set's answer
    if key not in ctx.cache:
        ctx.cache[key] = call("mean_action", actions)
    return as_float(ctx.cache[key], "mean_action")


def _check_mean(call, ctx: Context, actions: np.ndarray, what: str, points: float) -> Verdict:
    got = _student_mean(call, ctx, actions)
    want = ctx.ref.mean_action(actions)
    if close(got, want):
        return Verdict(points, f"On {what} you return {fmt(got)}, the average of the demos — "
                               f"exactly what a regressor trained with squared error outputs.")
    why = _mean_misconception(got, actions)
    raise Wrong(f"On {what} a squared-error regressor outputs {fmt(want)}, but "
                + (why if why else f"you returned {fmt(got)}. Return the average of the demos."))


def _announce(call, ctx: Context) -> None:
    """Once per submission: the calls of the first four tests, whose inputs are all drawn
    before any answer comes back, announced in the order the tests make them."""
    if ctx.cache.get("announced"):
        return
    ctx.cache["announced"] = True
    bal = balanced(ctx)
    prefetch(call, ("mean_action", bal), ("mean_action", lopsided(ctx)),
             *[("miss_distance", action, bal) for _, action in miss_cases(ctx)],
             *[("nearest_mode", action, modes) for _, action, modes in nearest_cases(ctx)])


@suite.test("mean_action: two equally common swerves", 2)
def mean_balanced(call, ctx: Context) -> Verdict:
    _announce(call, ctx)
    return _check_mean(call, ctx, balanced(ctx), "a set with as many left as right swerves", 2)


@suite.test("mean_action: one swerve three times as common", 2)
def mean_lopsided(call, ctx: Context) -> Verdict:
    _announce(call, ctx)
    return _check_mean(call, ctx, lopsided(ctx), "a set with three right swerves for every left one",
                       2)


def _miss_misconception(got: float, action: float, actions: np.ndarray) -> str:
    d = actions - action
    if got < 0:
        return "a distance cannot be negative — take the absolute value of the difference."
    guesses = [
        (abs(action - actions.mean()), "the distance to the average demo, not to the nearest one"),
        (np.abs(d).mean(), "the average distance to all demos; the question is how close the "
                           "nearest one is"),
        (np.abs(d).max(), "the distance to the farthest demo; take the minimum"),
        (abs(d[0]), "the distance to the first demo only; look at all of them"),
        (float(np.min(d ** 2)), "the squared distance; take the absolute difference"),
    ]
    for value, why in guesses:
        if close(got, float(value)):
            return f"that is {why}."
    return "look for the smallest |demo − action| over all demos."


def miss_cases(ctx: Context) -> list[tuple[str, float]]:
    """(description, action): a demonstrated action, one near straight ahead, one wider than
    anyone swerved -- drawn for this submission."""
    demos_ = balanced(ctx)

    def make(rng):
        return [("an action that someone demonstrated", float(demos_[rng.integers(len(demos_))])),
                ("an action near straight ahead", float(np.round(rng.uniform(-0.1, 0.1), 3))),
                ("a swerve wider than anyone's", float(np.round(rng.uniform(1.2, 1.8), 3)))]
    return ctx.inputs("miss", make)


@suite.test("miss_distance: distance to the nearest demo", 2)
def miss(call, ctx: Context) -> Verdict:
    _announce(call, ctx)
    right, notes = 0, []
    BALANCED = balanced(ctx)
    MISS_CASES = miss_cases(ctx)
    for what, action in MISS_CASES:
        got = as_float(call("miss_distance", action, BALANCED), "miss_distance")
        want = ctx.ref.miss_distance(action, BALANCED)
        if close(got, want):
            right += 1
        else:
            notes.append(f"for {what} you returned {fmt(got)} instead of {fmt(want)}: "
                         + _miss_misconception(got, action, BALANCED))
    if not notes:
        return Verdict(2, "Right in all three cases: 0 on a demonstrated action, and the gap to "
                          "the closest demo elsewhere.")
    return Verdict(2 * right / len(MISS_CASES),
                   f"{right} of {len(MISS_CASES)} cases right. " + " ".join(
                       n[0].upper() + n[1:] for n in notes))


def nearest_cases(ctx: Context) -> list[tuple[str, float, np.ndarray]]:
    """(description, action, modes), drawn for this submission."""
    def make(rng):
        three = np.round(np.sort(np.r_[rng.uniform(-1.0, -0.7), rng.uniform(0.1, 0.3),
                                       rng.uniform(0.8, 1.0)]), 3)
        # an action closer to the middle mode than to the right one
        between = float(np.round(three[1] + rng.uniform(0.15, 0.4) * (three[2] - three[1]), 3))
        return [("an action just left of straight ahead",
                 float(np.round(rng.uniform(-0.09, -0.02), 3)), MODES),
                ("an action a little short of the right swerve",
                 float(np.round(rng.uniform(0.35, 0.5), 3)), MODES),
                ("three modes", between, three)]
    return ctx.inputs("nearest", make)


def _mode_misconception(got: float, action: float, modes: np.ndarray) -> str:
    d = np.abs(modes - action)
    if any(close(got, float(i)) for i in range(len(modes))) and not np.any(np.isclose(modes, got)):
        return "that looks like an index; return the mode's value, modes[i]."
    if close(got, float(modes[np.argmax(d)])):
        return "that is the farthest mode; the policy commits to the closest one."
    if close(got, float(np.min(d))):
        return "that is the distance to the closest mode; return the mode itself."
    if close(got, action):
        return "that is the action you were given; snap it to the closest mode."
    if close(got, float(modes[0])):
        return "that is always the first mode; pick the one closest to the action."
    return "return the entry of `modes` with the smallest |mode − action|."


@suite.test("nearest_mode: commit to the closest mode", 2)
def nearest(call, ctx: Context) -> Verdict:
    _announce(call, ctx)
    right, notes = 0, []
    NEAREST_CASES = nearest_cases(ctx)
    for what, action, modes in NEAREST_CASES:
        got = as_float(call("nearest_mode", action, modes), "nearest_mode")
        want = ctx.ref.nearest_mode(action, modes)
        if close(got, want):
            right += 1
        else:
            notes.append(f"for {what} you returned {fmt(got)} instead of {fmt(want)}: "
                         + _mode_misconception(got, action, modes))
    if not notes:
        return Verdict(2, "Right in all three cases, including a set of three modes.")
    return Verdict(2 * right / len(NEAREST_CASES),
                   f"{right} of {len(NEAREST_CASES)} cases right. " + " ".join(
                       n[0].upper() + n[1:] for n in notes))


@suite.test("the averaging trap, measured with your functions", 2)
def trap(call, ctx: Context) -> Verdict:
    BALANCED = balanced(ctx)
    mean = _student_mean(call, ctx, BALANCED)
    sample = float(BALANCED[0] + 0.03)          # one draw a multimodal policy might make
    prefetch(call, ("miss_distance", mean, BALANCED), ("nearest_mode", sample, MODES))
    mean_miss = as_float(call("miss_distance", mean, BALANCED), "miss_distance")
    mode = as_float(call("nearest_mode", sample, MODES), "nearest_mode")
    mode_miss = as_float(call("miss_distance", mode, BALANCED), "miss_distance")
    ctx.outcome = {
        "kind": "mean_vs_mode",
        "demos": [round(float(a), 4) for a in BALANCED],
        "modes": MODES.tolist(), "rock": ROCK,
        "mean": mean, "mean_miss": mean_miss, "mode": mode, "mode_miss": mode_miss,
    }
    r = ctx.ref
    want_mean_miss = r.miss_distance(r.mean_action(BALANCED), BALANCED)
    want_mode = r.nearest_mode(sample, MODES)
    want_mode_miss = r.miss_distance(want_mode, BALANCED)
    ok_mean = close(mean_miss, want_mean_miss, 1e-6)
    ok_mode = close(mode_miss, want_mode_miss, 1e-6)
    story = (f"With your functions the regressor's action {fmt(mean, 3)} is {fmt(mean_miss, 3)} "
             f"away from the nearest demo (expected {fmt(want_mean_miss, 3)}), while committing "
             f"to the mode {fmt(mode, 3)} leaves it {fmt(mode_miss, 3)} away (expected "
             f"{fmt(want_mode_miss, 3)}).")
    if ok_mean and ok_mode:
        in_rock = abs(mean) <= ROCK
        return Verdict(2, story + (" The average lands " + ("on the rock: " if in_rock else "")
                                   + "between the two swerves, where nobody drove; picking a mode "
                                     "stays on a demonstrated path."))
    return Verdict(1 if (ok_mean or ok_mode) else 0,
                   story + " Fix the functions flagged above and this comparison follows.")
