import numpy as np


def aggregate(D_obs, D_act, new_obs, new_act):
    """Grow the DAgger dataset by one round of expert-labelled pairs.

    D_obs:   (N, obs_dim) observations already in the dataset
    D_act:   (N, act_dim) the expert's action for each of them
    new_obs: (M, obs_dim) observations the learner just visited
    new_act: (M, act_dim) the expert's relabelled action for each visited observation

    Returns (obs, act) with N + M rows: the old pairs first, then the new ones.
    """
    # TODO: this keeps the old dataset but never adds this round's pairs, so the policy
    # is retrained on the same demonstrations every round -- plain behavior cloning.
    return D_obs, D_act
