"""The numerics fingerprint of a process: a digest of what it computes on a fixed probe.

dnpg's numbers are the same on every x86-64 CPU (docs/numerics.md): the kernels of :mod:`dnpg.kernels` run in a
fixed operation order, the rest is numpy's random streams and correctly rounded element-wise arithmetic. What this
cannot cover is a host with other versions of those libraries (numpy may change how it draws a normal or a
geometric variate, numba how it compiles) or a bug that makes some CPU path differ. So every process of a run
computes this fingerprint -- each kernel, the networks' initialisation, the features, the exact evaluator and the
numpy draws and reductions the samplers use, on small fixed inputs -- and the coordinator compares the agents' and
the envserver's with its own (``coordinator.core``): a run whose processes would not compute the same bits is
stopped in its first round, with a line that says so, instead of silently differing from ``dnpg sim``.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
from xxhash import xxh3_64

from dnpg.kernels import actor as ka
from dnpg.kernels import critic as kc
from dnpg.kernels import mathlib as ml

PROBE = {"env": {"nodes": ["a", "b", "c", "d"], "edges": [["a", "b"], ["a", "c"], ["b", "d"], ["c", "d"]],
                 "destination": "d", "starts": ["a", "a", "b"]},
         "model": {"m": 5, "p": 0.55, "B": 3.0, "features": "onehot-centered"}, "train": {"seed": 7}}


@lru_cache(maxsize=1)
def fingerprint() -> str:
    """16 hex digits; equal in two processes iff (up to a collision) they compute the probe's bits alike."""
    from dnpg.model.config import scenario_from_dict
    from dnpg.model.exact import ExactEvaluator
    from dnpg.model.features import action_features, features
    from dnpg.model.problem import Problem
    from dnpg.model.rng import stream

    h = xxh3_64()
    put = lambda *arrays: [h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes()) for a in arrays]  # noqa: E731
    put([ml.exp_(x) for x in (-700.5, -3.25, 0.1, 1.5, 300.0)], [ml.log_(x) for x in (1e-300, 0.3, 7.0, 1e300)],
        [ml.power(x, -0.55) for x in (3.0, 96.0, 1e6)])
    p = Problem(scenario_from_dict(PROBE, "probe"))
    init, w = p.init, p.world
    put(init.W0_flat, init.sb_flat)
    rng = stream(0, "probe")  # numpy's own draws, as the samplers make them
    put(rng.random(16), rng.standard_normal(16), rng.geometric(0.1, 16), rng.integers(0, 7, 16))
    s = w.states
    a = np.minimum((rng.random(s.shape) * w.n_actions[s]).astype(np.int64), w.n_actions[s] - 1)
    X, Xa, valid = features(p.feature_name, w, s, a), action_features(p.feature_name, w, s), w.valid(s)
    put(X, Xa)
    n, size = p.n, init.W0_flat.size
    thetas = init.W0_np + 0.7 * rng.standard_normal(init.W0_np.shape)
    Ws = [init.W0_flat + 0.3 * rng.standard_normal(size) for _ in range(5)]
    coef, pre, pre2 = np.empty(n * init.W0_np.shape[1]), np.empty(n * init.W0_np.shape[1]), np.empty(n * init.W0_np.shape[1])
    for k, eta in ((1, 0.5), (2, 0.5), (3, 0.5), (5, 0.5), (3, 400.0)):  # every row length path; a projection
        out, acc = np.empty(size), np.zeros(size)
        weights = np.full(k, 1.0 / k)
        nbrs = Ws[1:k] + [Ws[0]] * (4 - k) if k <= 4 else Ws[1:4]
        rest = np.stack(Ws[4:k]) if k > 4 else np.zeros((1, 1))
        put(kc.critic_step(out, acc, Ws[0], nbrs[0], nbrs[1], nbrs[2], rest, weights, k // 2, X[0], X[1], pre, pre2,
                           init.W0_flat, init.sb_flat, coef, -0.4, eta, 0.9, 0.9, init.radius, eta, 0.0, 1.0)[:2],
            out, acc)
    put(kc.ball_distance(Ws[2], init.W0_flat, n))
    table = ka.local_policies(thetas, Xa, valid, init.b_np, init.scale)
    put(table, np.cumsum(table, axis=-1))
    for k in range(n):
        for baseline in (False, True):
            put(ka.actor_gradient(thetas[k], Ws[1].reshape(init.W0_np.shape), X, Xa, valid, a, k, init.sb_flat,
                                  init.b_np[k], init.scale, baseline))
        gH = ka.entropy_gradient(thetas[k], Xa, valid, k, init.b_np[k], init.scale)
        put(gH, ka.actor_step(thetas[k], init.W0_np[k], gH, gH, 0.01, 50.0, init.radius))
    J, grad, _ = ExactEvaluator(w, p.feature_name, init).J_and_grad(thetas)
    put(J, grad)
    ret = rng.standard_normal(64)  # the Monte Carlo evaluator's statistics
    put(ret.mean(), ret.std(ddof=1), np.sqrt((grad * grad).sum()))
    return h.hexdigest()
