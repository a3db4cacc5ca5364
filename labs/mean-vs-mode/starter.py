import numpy as np


def mean_action(actions):
    """The single action a mean-squared-error regressor learns from these demos.

    actions: (N,) array of demonstrated steering actions at the same state.
    Returns a float.
    """
    # TODO: a regressor fitted by MSE converges to one particular statistic of the demos.
    return float(actions[0])


def miss_distance(action, actions):
    """How far `action` (a float) is from the nearest demonstrated action. Returns a float >= 0."""
    # TODO: this measures the distance to the *first* demo only.
    return abs(action - float(actions[0]))


def nearest_mode(action, modes):
    """The mode (an entry of the (K,) array `modes`) closest to `action`. Returns a float."""
    # TODO: always commits to the first mode, wherever the action is.
    return float(modes[0])
