"""Reference solution for the mean-vs-mode lab (stays on the server)."""
import numpy as np


def mean_action(actions):
    # The constant that minimises the mean squared error to every demo: their average.
    return float(np.mean(np.asarray(actions, dtype=float)))


def miss_distance(action, actions):
    # How far `action` is from the closest thing anyone demonstrated.
    return float(np.min(np.abs(np.asarray(actions, dtype=float) - float(action))))


def nearest_mode(action, modes):
    # The mode a multimodal policy would commit to from here: the closest one.
    modes = np.asarray(modes, dtype=float)
    return float(modes[np.argmin(np.abs(modes - float(action)))])
