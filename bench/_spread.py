"""What the simple_spread benches share (bench/envs_critic.py, bench/envs_critic_offline.py): a copy of a live MPE2
env to roll out from (common random numbers need the same state twice), and the critic's Q in numpy."""
from __future__ import annotations

import numpy as np


def clone_spread(env, kwargs: dict):
    """A new simple_spread_v4 env in ``env``'s exact state (positions, velocities, communication, step count)."""
    from mpe2 import simple_spread_v4
    e2 = simple_spread_v4.parallel_env(**kwargs)
    e2.reset(seed=0)
    for x, y in zip(env.unwrapped.world.entities, e2.unwrapped.world.entities):
        y.state.p_pos, y.state.p_vel = x.state.p_pos.copy(), x.state.p_vel.copy()
        if getattr(x.state, "c", None) is not None:
            y.state.c = x.state.c.copy()
    e2.unwrapped.steps = env.unwrapped.steps
    return e2


def critic_q(W: np.ndarray, X: np.ndarray, init) -> np.ndarray:
    """Q_i(z; W) = sum_{j,r} (mN)^-p b_r ReLU(W_{j,r} . x_j(z)) of Section IV-A, for features X (..., N, d) and W
    (N, m, d) or flat: the readout tests/reference.py specifies, in numpy (no torch in the benches' roles)."""
    W = np.asarray(W).reshape(init.W0_np.shape)
    pre = np.einsum("jmd,...jd->...jm", W, X)
    return (np.maximum(pre, 0.0) * init.sb_np).sum((-2, -1))
