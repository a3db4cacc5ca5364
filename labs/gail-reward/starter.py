import numpy as np


def discriminator(z, w, b):
    """Score each sample: the probability that it came from the expert.

    z: (N, d) samples, each a (state, action) pair flattened into d numbers
    w: (d,)   weights;  b: float bias
    Returns D, an array of shape (N,) with values in [0, 1] (close to 1 = "expert").
    """
    logits = z @ w + b
    # TODO: logits can be any real number; squash them into a probability.
    return logits


def reward(D):
    """The policy's reward for samples the discriminator scored D (array in [0, 1]).

    Must grow as D grows and stay finite for every D in [0, 1], including exactly 1.
    """
    # TODO: GAIL's reward is not D itself.
    return D
