"""Reference solution for the dagger-aggregate lab (stays on the server)."""
import numpy as np


def aggregate(D_obs, D_act, new_obs, new_act):
    # D ← D ∪ {(o, a*)}: every old pair kept, the new expert-labelled pairs appended after them.
    obs = np.concatenate([np.asarray(D_obs, dtype=float), np.asarray(new_obs, dtype=float)], axis=0)
    act = np.concatenate([np.asarray(D_act, dtype=float), np.asarray(new_act, dtype=float)], axis=0)
    return obs, act
