"""Hidden tests for gail-reward (trusted; they stay on the server).

The value tests compare the student's discriminator and reward with the reference on inputs
drawn afresh for every submission, shaped to expose the usual slips (no sigmoid, a flipped
sign, log D, no clipping). The last test plays GAIL's adversarial game here in the parent, in
a task where the reward's *shape* matters: episodes end when the agent steps off a platform,
and the policy-gradient step uses the raw rewards (no normalisation). The parent trains a
logistic discriminator on expert vs policy (state, action) features, scores them with the
student's ``discriminator``, turns the policy's scores into rewards with the student's
``reward``, and takes a REINFORCE step on a Gaussian policy. No task reward exists anywhere.

Why the shape matters here (Kostrikov et al. 2019, "Discriminator-Actor-Critic"): an episode
that ends collects no more reward. With −log(1 − D) ≥ 0 every step survived adds to the
return, so the policy learns to stay and to look like the expert. With log D < 0 every step
costs, so the quickest way to a higher return is to end the episode: the policy learns to
walk off the platform, whatever the discriminator says.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from server.grader import StudentCodeError
from server.labs.harness import (Context, Suite, Verdict, Wrong, as_array, describe, fmt,
                                  prefetch)

TITLE = "GAIL's discriminator and reward"
CHAPTER = 6
FUNCTIONS = ["discriminator", "reward"]

suite = Suite()

TOL = 1e-6


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def _close(got: np.ndarray, want: np.ndarray, tol: float = TOL) -> bool:
    return got.shape == want.shape and bool(np.all(np.isfinite(got))) and \
        bool(np.allclose(got, want, rtol=tol, atol=tol))


def _scores(call, z, w, b) -> np.ndarray:
    return as_array(call("discriminator", z, w, b), "discriminator")


# ---- the discriminator ---------------------------------------------------------------------

def _d_case(ctx: Context):
    """This submission's (z, w, b): six samples, weights and a bias that make every slip visible."""
    def make(rng):
        z = rng.normal(size=(6, 2))
        w = rng.uniform(0.6, 1.6, 2) * np.array([1.0, -1.0])
        return z, w, float(rng.uniform(0.2, 0.8))
    return ctx.inputs("discriminator", make)


def _extreme_case(ctx: Context):
    """Logits of ±big (beyond e^x's range) and ±mid, drawn for this submission: (z, w, b)."""
    big, mid = ctx.inputs("extreme", lambda rng: (float(rng.uniform(700, 900)),
                                                  float(rng.uniform(38, 45))))
    return np.array([[big, 0.0], [-big, 0.0], [mid, 0.0], [-mid, 0.0]]), np.array([1.0, 0.0]), 0.0


#: the scores at which the reward must be finite
D_ENDS = np.array([0.0, 1.0])


def _announce(call, ctx: Context) -> None:
    """Once per submission: the value tests' calls, whose inputs are all drawn before any
    answer comes back, announced in the order the tests make them."""
    if ctx.cache.get("announced"):
        return
    ctx.cache["announced"] = True
    d_case = _d_case(ctx)
    prefetch(call, ("discriminator", *d_case), ("discriminator", *d_case),
             ("discriminator", *_extreme_case(ctx)), ("reward", _d_mid(ctx)),
             ("reward", D_ENDS), ("reward", _d_monotone(ctx)))


@suite.test("discriminator: one score per sample, shape (N,)", 1)
def d_shape(call, ctx: Context) -> Verdict:
    _announce(call, ctx)
    Z, W, B = _d_case(ctx)
    got = _scores(call, Z, W, B)
    n = len(Z)
    if got.shape == (n,):
        return Verdict(1, f"{n} samples in, {n} scores out, as a flat vector.")
    if got.shape in ((n, 1), (1, n)):
        raise Wrong(f"Your scores have shape {got.shape}; flatten them to ({n},) — one number "
                    f"per sample. `z @ w` with w of shape (d,) already gives that.")
    raise Wrong(f"For {n} samples with {Z.shape[1]} features you returned "
                f"{describe(got)}; it should be shape ({n},), one score per sample.")


@suite.test("discriminator: the logistic of z·w + b", 2)
def d_values(call, ctx: Context) -> Verdict:
    _announce(call, ctx)
    Z, W, B = _d_case(ctx)
    got = _scores(call, Z, W, B).reshape(-1)
    want = ctx.ref.discriminator(Z, W, B)
    if _close(got, want):
        return Verdict(2, "Your scores match sigmoid(z·w + b): near 1 where the weights say "
                          "\"expert\", near 0 where they say \"policy\".")
    logits = Z @ W + B
    if got.shape != want.shape:
        raise Wrong(f"Expected {want.shape[0]} scores, got {got.size}.")
    if _close(got, logits):
        raise Wrong("You returned the raw logits z·w + b. They range over all real numbers; "
                    "pass them through the sigmoid 1 / (1 + e^(−x)) to get a probability.")
    if _close(got, 1 - want):
        raise Wrong("Your scores are 1 minus the expected ones: the sign is flipped, so expert-"
                    "like samples get scores near 0. GAIL's convention is expert = 1: use "
                    "sigmoid(+(z·w + b)).")
    if _close(got, _sigmoid(Z @ W)):
        raise Wrong("Your scores ignore the bias b: use sigmoid(z·w + b).")
    if _close(got, np.tanh(logits)):
        raise Wrong("That is tanh, which ranges over (−1, 1). A probability needs the sigmoid.")
    raise Wrong(f"Your scores differ from sigmoid(z·w + b) by up to "
                f"{fmt(float(np.max(np.abs(got - want))), 2)}.")


@suite.test("discriminator: still a probability for very confident inputs", 1)
def d_extreme(call, ctx: Context) -> Verdict:
    _announce(call, ctx)
    z, w, b = _extreme_case(ctx)
    got = _scores(call, z, w, b).reshape(-1)
    want = ctx.ref.discriminator(z, w, b)
    if _close(got, want):
        return Verdict(1, "Even at logits of ±800 your scores stay in [0, 1] with no NaN.")
    if not np.all(np.isfinite(got)):
        raise Wrong("At very large logits your scores became NaN or infinite. e^x overflows "
                    "for big x: write the sigmoid as 1 / (1 + e^(−x)) (which tends to 1 "
                    "gracefully), or branch on the sign of x.")
    raise Wrong(f"At logits of ±800 and ±40 your scores are off by up to "
                f"{fmt(float(np.max(np.abs(got - want))))}; they should be ≈ 1 and ≈ 0.")


# ---- the reward ----------------------------------------------------------------------------

def _d_mid(ctx: Context) -> np.ndarray:
    """Five scores spread over (0.05, 0.97), drawn for this submission."""
    return ctx.inputs("scores", lambda rng: np.sort(np.r_[rng.uniform(0.05, 0.2),
                                                         rng.uniform(0.25, 0.75, 3),
                                                         rng.uniform(0.85, 0.97)]))


def _rewards(call, D) -> np.ndarray:
    got = as_array(call("reward", D), "reward")
    if got.shape != D.shape:
        raise Wrong(f"For {D.size} scores reward returned {describe(got)}; it should return "
                    f"one reward per score, shape {D.shape}.")
    return got


@suite.test("reward: equals −log(1 − D)", 2)
def r_values(call, ctx: Context) -> Verdict:
    _announce(call, ctx)
    D_MID = _d_mid(ctx)
    got = _rewards(call, D_MID)
    want = ctx.ref.reward(D_MID)
    if _close(got, want):
        return Verdict(2, "Your rewards match −log(1 − D): near 0 for scores near 0, growing "
                          "without bound as D approaches 1.")
    with np.errstate(divide="ignore"):
        guesses = [
            (np.log(D_MID), "log D. That grows with D too, but it is negative everywhere: in a "
                            "task whose episodes can end, every step costs, so the policy learns "
                            "to end them early (see the adversarial rounds). GAIL's reward is "
                            "−log(1 − D), which is always ≥ 0"),
            (-np.log(D_MID), "−log D, which *falls* as D rises: the policy would be paid for "
                             "looking unlike the expert. Use −log(1 − D)"),
            (np.log(1 - D_MID), "log(1 − D): the sign is missing, so the reward falls as D "
                                "rises. Negate it"),
            (D_MID, "D itself. It rises with D, but GAIL's reward is −log(1 − D)"),
            (1 - D_MID, "1 − D, which falls as D rises. Use −log(1 − D)"),
        ]
    for value, why in guesses:
        if _close(got, value):
            raise Wrong(f"Your reward is {why}.")
    i = int(np.argmax(np.abs(got - want)))
    raise Wrong(f"At D = {fmt(D_MID[i], 2)} your reward is off by {fmt(abs(got[i] - want[i]), 2)} "
                f"from −log(1 − D).")


@suite.test("reward: finite at D = 0 and at D = 1", 2)
def r_finite(call, ctx: Context) -> Verdict:
    _announce(call, ctx)
    D = D_ENDS.copy()
    with np.errstate(all="ignore"):
        got = _rewards(call, D)
    r0, r1 = float(got[0]), float(got[1])
    if r0 == -np.inf and abs(r1) < 1e-3:
        raise Wrong("Your reward is −∞ at D = 0 and 0 at D = 1: that is log D, which punishes "
                    "every sample D rejects outright without bound. GAIL's −log(1 − D) is 0 at "
                    "D = 0 and needs clipping only at D = 1.")
    problems = []
    if not np.isfinite(r1):
        problems.append(f"at D = 1 your reward is {fmt(r1)}: −log(1 − 1) = −log 0 is infinite, "
                        f"and a single infinite reward makes the policy-gradient step "
                        f"inf/NaN. Clip D to at most 1 − ε (say ε = 1e-6) before the log")
    elif r1 < -np.log(1e-3):
        problems.append(f"at D = 1 your reward is only {fmt(r1)}; clip D closer to 1 "
                        f"(1 − 1e-6, say) so a sample D is sure of still earns the most")
    if not np.isfinite(r0):
        problems.append(f"at D = 0 your reward is {fmt(r0)}; −log(1 − 0) is 0, so something "
                        f"else is being logged (log D is −∞ there)")
    elif abs(r0) > 1e-4:
        problems.append(f"at D = 0 your reward is {fmt(r0)}; −log(1 − 0) = 0")
    if not problems:
        return Verdict(2, f"0 at D = 0, and a large but finite {fmt(r1, 3)} at D = 1 thanks to "
                          f"the clipping.")
    score = 1.0 if len(problems) == 1 else 0.0
    raise Wrong("; ".join(p[0].upper() + p[1:] for p in problems) + ".", score=score)


def _d_monotone(ctx: Context) -> np.ndarray:
    """Twelve sorted scores in [0, 0.99], drawn for this submission."""
    return ctx.inputs("monotone", lambda rng: np.sort(rng.uniform(0.0, 0.99, 12)))


@suite.test("reward: grows as D grows", 1)
def r_monotone(call, ctx: Context) -> Verdict:
    _announce(call, ctx)
    D = _d_monotone(ctx)
    with np.errstate(all="ignore"):
        got = _rewards(call, D)
    if np.all(np.isfinite(got)) and np.all(np.diff(got) > 0):
        return Verdict(1, "The more expert-like D finds a sample, the more it pays: fooling D "
                          "is what the policy gets rewarded for.")
    if not np.all(np.isfinite(got)):
        bad = D[~np.isfinite(got)]
        raise Wrong(f"Your reward is not finite at D = {fmt(bad[0])}; it must be a real number "
                    f"for every score in [0, 1].")
    if np.all(np.diff(got) < 0):
        raise Wrong("Your reward falls as D rises, so the policy would learn to look *less* like "
                    "the expert.")
    raise Wrong("Your reward does not rise steadily with D on [0, 0.99].")


# ---- integration: the adversarial game with the student's functions -------------------------
# A platform: the state x starts near 0, an action a moves it (x' = x + a), and the episode
# ends as soon as |x| > 1 (the agent stepped off) or after HORIZON steps. The expert steers
# back to the middle (a = −x/2, a little noise) and so always lasts the whole episode; the
# policy is a Gaussian a ~ N(k·x + c, σ²) that starts by drifting off in about three steps.

HORIZON = 20
EPISODES = 12          # policy episodes per round (the expert's demonstrations: 64)
EXPERT_GAIN, EXPERT_NOISE = -0.5, 0.05
POLICY_NOISE = 0.1
START = (0.0, 0.3)     # the policy's (k, c): drifts right, off the platform
ROUNDS = 25
D_STEPS, D_RIDGE, D_MAX_STEP = 6, 1e-2, 5.0
D_CONVERGED = 1e-12      # a Newton step this short ends the discriminator's training early
PG_LR, PG_MAX_STEP = 0.04, 0.15
#: the policy must end within this fraction of its starting distance to the expert's (k, c)
CLOSE_FRACTION = 0.5
#: ... and last this share of the horizon, averaged over the last five rounds
SURVIVE_FRACTION = 0.9


EXPERT_SCORED = 32     # expert pairs scored each round (for the accuracy curve)


def features(x: np.ndarray, a: np.ndarray) -> np.ndarray:
    """What the discriminator sees of a (state, action) pair: z = (x, a, x², x·a, a²), to six
    decimals (plenty, and short to send)."""
    return np.round(np.stack([x, a, x * x, x * a, a * a], axis=1), 6)


def episodes(rng: np.random.Generator, n: int, k: float, c: float, noise: float):
    """n episodes at once; returns the visited (x, a) pairs, flat, episode by episode in time
    order, and each episode's length."""
    x = rng.uniform(-0.2, 0.2, n)
    alive = np.ones(n, bool)
    xs, as_, seen = np.empty((HORIZON, n)), np.empty((HORIZON, n)), np.zeros((HORIZON, n), bool)
    steps = HORIZON
    for t in range(HORIZON):
        a = k * x + c + rng.normal(0.0, noise, n)
        xs[t], as_[t], seen[t] = x, a, alive
        x = x + a
        alive &= np.abs(x) <= 1.0
        if not alive.any():
            steps = t + 1
            break
    seen = seen[:steps].T                   # (episode, step): row-major is episode by episode
    return xs[:steps].T[seen], as_[:steps].T[seen], seen.sum(axis=1)


def _train_d(theta, ze, zp):
    """Logistic regression, expert = 1 and policy = 0 (the parent's D): a few damped Newton
    steps from the previous round's weights (fewer once they converge), with a small ridge so
    it stays finite."""
    X = np.hstack([np.vstack([ze, zp]), np.ones((len(ze) + len(zp), 1))])
    y = np.r_[np.ones(len(ze)), np.zeros(len(zp))]
    ridge = D_RIDGE * np.diag([1.0] * (X.shape[1] - 1) + [0.0])
    for _ in range(D_STEPS):
        p = _sigmoid(X @ theta)
        grad = X.T @ (p - y) / len(X) + ridge @ theta
        hess = (X * (p * (1 - p))[:, None]).T @ X / len(X) + ridge + 1e-9 * np.eye(len(theta))
        step = np.linalg.solve(hess, grad)
        norm = float(np.linalg.norm(step))
        theta = theta - (step * D_MAX_STEP / norm if norm > D_MAX_STEP else step)
        if norm < D_CONVERGED:   # Newton has converged: a further step changes nothing
            break
    return theta


def _returns(rewards: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Reward-to-go of every step, episode by episode (raw: no discount, no normalisation)."""
    out = np.empty_like(rewards)
    i = 0
    for n in lengths:
        out[i:i + n] = np.cumsum(rewards[i:i + n][::-1])[::-1]
        i += n
    return out


def play(call, ctx: Context) -> dict:
    """The whole game (cached: the result feeds the plot and the verdict)."""
    if "game" in ctx.cache:
        return ctx.cache["game"]
    rng = ctx.rng("game")
    xe, ae, _ = episodes(rng, 64, EXPERT_GAIN, 0.0, EXPERT_NOISE)
    expert_z = features(xe, ae)
    k, c = START
    theta = np.zeros(expert_z.shape[1] + 1)
    hist = {"accuracy": [], "reward": [], "steps": [],
            "distance": [float(np.hypot(k - EXPERT_GAIN, c))]}
    game: dict[str, Any] = {"hist": hist, "problem": None, "start": hist["distance"][0]}
    ctx.cache["game"] = game
    for _r in range(ROUNDS):
        xp, ap, lengths = episodes(rng, EPISODES, k, c, POLICY_NOISE)
        zp = features(xp, ap)
        ze = expert_z[rng.choice(len(expert_z), len(zp))]
        theta = _train_d(theta, ze, zp)
        w, b = theta[:-1], float(theta[-1])
        shown = ze[:EXPERT_SCORED]
        scores = _scores(call, np.vstack([shown, zp]), w, b).reshape(-1)
        if scores.shape != (len(shown) + len(zp),) or not np.all(np.isfinite(scores)):
            game["problem"] = "your discriminator's scores were not one finite number per sample"
            break
        De, Dp = scores[:len(shown)], scores[len(shown):]
        with np.errstate(all="ignore"):
            rewards = as_array(call("reward", Dp), "reward").reshape(-1)
        if rewards.shape != (len(zp),) or not np.all(np.isfinite(rewards)):
            bad = "" if rewards.shape != (len(zp),) else (
                f" (at D = {fmt(float(Dp[~np.isfinite(rewards)][0]), 3)})")
            game["problem"] = (f"your reward was not one finite number per policy sample{bad}; "
                               f"a single inf or NaN makes the policy-gradient step NaN")
            break
        # REINFORCE with the raw reward-to-go and a mean baseline; the step's length is capped
        G = _returns(rewards, lengths)
        adv = G - G.mean()
        score = (ap - (k * xp + c)) / POLICY_NOISE ** 2
        grad = np.array([(score * xp * adv).mean(), (score * adv).mean()])
        step = PG_LR * grad
        norm = float(np.linalg.norm(step))
        if norm > PG_MAX_STEP:
            step *= PG_MAX_STEP / norm
        k, c = k + float(step[0]), c + float(step[1])
        hist["accuracy"].append(float(0.5 * (De > 0.5).mean() + 0.5 * (Dp < 0.5).mean()))
        hist["reward"].append(float(rewards.mean()))
        hist["steps"].append(float(lengths.mean()))
        hist["distance"].append(float(np.hypot(k - EXPERT_GAIN, c)))
    ctx.outcome = {"kind": "gail", "rounds": list(range(1, len(hist["reward"]) + 1)),
                   "horizon": HORIZON,
                   **{key: [round(v, 4) for v in vals] for key, vals in hist.items()},
                   "curve": reward_curve(call, ctx)}
    return game


#: where the result panel draws the student's reward beside GAIL's: all of [0, 1], denser
#: towards D = 1 (where an unclipped −log(1 − D) runs off to infinity) and D = 1 itself
CURVE_D = np.r_[np.linspace(0.0, 0.98, 50), 0.995, 0.9999, 1.0]


def reward_curve(call, ctx: Context) -> dict | None:
    """The student's ``reward`` over ``CURVE_D`` beside the reference's, for the plot: finite
    values as numbers, the rest as ``None`` with a mark saying what they were (+∞, −∞, NaN).
    None when the reward cannot be drawn (wrong shape, or the student's code failed)."""
    try:
        with np.errstate(all="ignore"):
            got = as_array(call("reward", CURVE_D.copy()), "reward").reshape(-1).astype(float)
    except (Wrong, StudentCodeError, TypeError, ValueError):
        return None
    if got.shape != CURVE_D.shape:
        return None
    marks = [{"D": round(float(d), 4), "value": "NaN" if np.isnan(v) else ("+∞" if v > 0 else "−∞")}
             for d, v in zip(CURVE_D, got) if not np.isfinite(v)]
    return {"D": [round(float(d), 4) for d in CURVE_D],
            "yours": [round(float(v), 4) if np.isfinite(v) else None for v in got],
            "reference": [round(float(v), 4) for v in ctx.ref.reward(CURVE_D)],
            "marks": marks}


@suite.test("adversarial rounds: your reward teaches the policy to stay and imitate", 1)
def adversarial(call, ctx: Context) -> Verdict:
    game = play(call, ctx)
    hist, start = game["hist"], game["start"]
    if game["problem"]:
        raise Wrong(f"The game stopped in round {len(hist['reward']) + 1}: {game['problem']}.")
    late = float(np.mean(hist["distance"][-5:]))
    steps = float(np.mean(hist["steps"][-5:]))
    reward = float(np.mean(hist["reward"][-5:]))
    story = (f"Over {ROUNDS} rounds the policy's distance to the expert's behaviour went from "
             f"{fmt(start, 2)} to {fmt(late, 2)}, its episodes lasted {fmt(steps, 2)} of "
             f"{HORIZON} steps and its mean reward per step was {fmt(reward, 2)} (last five "
             f"rounds).")
    survived = steps >= SURVIVE_FRACTION * HORIZON
    accuracy = float(np.mean(hist["accuracy"]))
    if accuracy < 0.35:
        raise Wrong(story + f" Your discriminator's accuracy averaged {fmt(accuracy, 2)}, far below "
                            f"a coin flip: it scores the expert's pairs near 0 and the policy's "
                            f"near 1, so the reward pays the policy for looking *unlike* the "
                            f"expert. GAIL's convention is expert = 1.")
    if late <= CLOSE_FRACTION * start and survived:
        return Verdict(1, story + " Every step survived earned a positive reward, so staying on "
                                  "the platform paid, and fooling the discriminator taught the "
                                  "policy the expert's steering.")
    if not survived and reward < 0:
        raise Wrong(story + " Every step cost the policy reward (your rewards are negative), so "
                            "the quickest way to a better return was to end the episode: it "
                            "learned to step off the platform. That is the termination bias of "
                            "a reward like log D, which is below 0 for every D < 1. GAIL's "
                            "−log(1 − D) is never negative, so surviving is never punished.")
    if not survived:
        raise Wrong(story + " The policy still ends its episodes early: the reward should pay "
                            "more, the more expert-like a step looks, and never be negative.")
    raise Wrong(story + " The policy stays on the platform but does not steer like the expert: "
                        "check that the reward rises with D and that D calls the expert 1.")
