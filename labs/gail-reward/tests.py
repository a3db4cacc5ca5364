"""Hidden tests for gail-reward (trusted; they stay on the server).

The value tests compare the student's discriminator and reward with the reference on inputs
chosen to expose the usual slips (no sigmoid, a flipped sign, log D, no clipping). The last
test plays GAIL's adversarial game here in the parent: the parent trains a logistic
discriminator on expert vs policy samples, scores the samples with the student's
``discriminator``, turns the scores into rewards with the student's ``reward`` and takes a
policy-gradient step on a Gaussian policy. No expert reward exists anywhere in the loop.
"""
from __future__ import annotations

import numpy as np

from server.labs.harness import Context, Suite, Verdict, Wrong, as_array, describe, fmt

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

_rng = np.random.default_rng(8)
Z = _rng.normal(size=(6, 2))
W = np.array([1.3, -0.7])
B = 0.4


@suite.test("discriminator: one score per sample, shape (N,)", 1)
def d_shape(call, ctx: Context) -> Verdict:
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
                f"{fmt(float(np.max(np.abs(got - want))))}.")


@suite.test("discriminator: still a probability for very confident inputs", 1)
def d_extreme(call, ctx: Context) -> Verdict:
    z = np.array([[800.0, 0.0], [-800.0, 0.0], [40.0, 0.0], [-40.0, 0.0]])
    w, b = np.array([1.0, 0.0]), 0.0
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

D_MID = np.array([0.1, 0.3, 0.5, 0.8, 0.95])


def _rewards(call, D) -> np.ndarray:
    got = as_array(call("reward", D), "reward")
    if got.shape != D.shape:
        raise Wrong(f"For {D.size} scores reward returned {describe(got)}; it should return "
                    f"one reward per score, shape {D.shape}.")
    return got


@suite.test("reward: equals −log(1 − D)", 2)
def r_values(call, ctx: Context) -> Verdict:
    got = _rewards(call, D_MID)
    want = ctx.ref.reward(D_MID)
    if _close(got, want):
        return Verdict(2, "Your rewards match −log(1 − D): about 0.11 at D = 0.1 and 3.0 at "
                          "D = 0.95.")
    with np.errstate(divide="ignore"):
        guesses = [
            (np.log(D_MID), "log D. That grows with D too, but it is negative everywhere and "
                            "heads to −∞ as D → 0, so samples D rejects outright are punished "
                            "without bound. GAIL's reward is −log(1 − D), which is always ≥ 0"),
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
    raise Wrong(f"At D = {fmt(D_MID[i])} your reward is {fmt(got[i])}; −log(1 − D) is "
                f"{fmt(want[i])}.")


@suite.test("reward: finite at D = 0 and at D = 1", 2)
def r_finite(call, ctx: Context) -> Verdict:
    D = np.array([0.0, 1.0])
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


@suite.test("reward: grows as D grows", 1)
def r_monotone(call, ctx: Context) -> Verdict:
    D = np.linspace(0.0, 0.99, 12)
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
    raise Wrong("Your reward does not rise steadily with D on [0, 0.99] (or is not finite "
                "there).")


# ---- integration: the adversarial game with the student's functions -------------------------

MU_EXPERT = np.array([2.0, 1.0])
MU_START = np.array([-1.5, -1.0])
SIGMA = 0.5           # both the expert's and the policy's spread
BATCH = 64
ROUNDS = 30
D_STEPS, D_RIDGE = 4, 0.05
PG_LR = 0.8


def _train_d(w, b, ze, zp):
    """Logistic regression, expert = 1 and policy = 0 (the parent's D): a few Newton steps
    from the previous round's weights, with a small ridge so separable batches stay finite."""
    X = np.hstack([np.vstack([ze, zp]), np.ones((len(ze) + len(zp), 1))])
    y = np.r_[np.ones(len(ze)), np.zeros(len(zp))]
    theta = np.r_[w, b]
    ridge = D_RIDGE * np.diag([1.0] * (X.shape[1] - 1) + [0.0])
    for _ in range(D_STEPS):
        p = _sigmoid(X @ theta)
        grad = X.T @ (p - y) / len(X) + ridge @ theta
        hess = (X * (p * (1 - p))[:, None]).T @ X / len(X) + ridge + 1e-9 * np.eye(len(theta))
        theta = theta - np.linalg.solve(hess, grad)
    return theta[:-1], float(theta[-1])


@suite.test("adversarial rounds: your reward pulls the policy onto the expert", 1)
def adversarial(call, ctx: Context) -> Verdict:
    rng = np.random.default_rng(5)
    mu, w, b = MU_START.copy(), np.zeros(2), 0.0
    hist = {"accuracy": [], "reward": [], "distance": [float(np.linalg.norm(mu - MU_EXPERT))]}
    ctx.outcome = {"kind": "gail", "rounds": [], **hist}
    problem = None
    for r in range(ROUNDS):
        ze = rng.normal(MU_EXPERT, SIGMA, (BATCH, 2))
        zp = rng.normal(mu, SIGMA, (BATCH, 2))
        w, b = _train_d(w, b, ze, zp)
        scores = _scores(call, np.vstack([ze, zp]), w, b).reshape(-1)
        if scores.shape != (2 * BATCH,) or not np.all(np.isfinite(scores)):
            problem = "your discriminator's scores were not one finite number per sample"
            break
        De, Dp = scores[:BATCH], scores[BATCH:]
        rewards = as_array(call("reward", Dp), "reward").reshape(-1)
        if rewards.shape != (BATCH,) or not np.all(np.isfinite(rewards)):
            problem = "your reward was not one finite number per policy sample"
            break
        # REINFORCE with a baseline on the mean of a Gaussian policy (σ fixed), normalised
        adv = (rewards - rewards.mean()) / (rewards.std() + 1e-8)
        mu = mu + PG_LR * (adv[:, None] * (zp - mu)).mean(0)
        hist["accuracy"].append(float(0.5 * (De > 0.5).mean() + 0.5 * (Dp < 0.5).mean()))
        hist["reward"].append(float(rewards.mean()))
        hist["distance"].append(float(np.linalg.norm(mu - MU_EXPERT)))
        ctx.outcome = {"kind": "gail", "rounds": list(range(1, r + 2)),
                       **{k: [round(v, 4) for v in vals] for k, vals in hist.items()}}
    start, dist = hist["distance"][0], hist["distance"]
    if problem:
        raise Wrong(f"The game stopped in round {len(hist['reward']) + 1}: {problem}.")
    late = float(np.mean(dist[-5:]))
    story = (f"Over {ROUNDS} rounds the policy's distance to the expert went from "
             f"{fmt(start, 3)} to {fmt(late, 3)} (average of the last five rounds), and its "
             f"mean reward from {fmt(hist['reward'][0], 3)} to "
             f"{fmt(float(np.mean(hist['reward'][-5:])), 3)}.")
    if late <= 0.25 * start:
        return Verdict(1, story + " Fooling the discriminator was all the policy was paid for, "
                                  "and it was enough to imitate.")
    raise Wrong(story + " The policy should close most of the gap; with a reward that falls as D "
                        "rises (or a discriminator that calls the expert 0) it runs away instead.")
