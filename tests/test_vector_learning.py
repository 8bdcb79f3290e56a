"""Learning on vector states (any env but the path network): the ``vector-split`` feature map, the ``"auto"`` rules
for the feature map and the actor estimator, and the all-action ("expected") estimator's kernel against a plain
numpy reference."""
from __future__ import annotations

import numpy as np
import pytest

from agent import steps
from dnpg.model.features import SPLIT_BETA, action_features, feature_dim, features

D = 7


def _vector_problem(n_actions=(3, 5), masks=False, **sections):
    """A vector world without an env behind it: a spec written by hand (speaker-listener-like: 3 and 5 actions)."""
    from dnpg.model.config import scenario_from_dict
    from dnpg.model.problem import Problem
    rng = np.random.default_rng(0)
    spec = {"agents": [f"a{j}" for j in range(len(n_actions))], "n_actions": list(n_actions), "state_dim": D,
            "masks": masks, "center": rng.standard_normal(D).tolist(), "scale": (0.5 + rng.random(D)).tolist()}
    env = {"kind": "pettingzoo", "factory": "toy.mod:parallel_env", "spec": spec}
    return Problem(scenario_from_dict({"env": env, **sections}, "test"))


def _batch(p, b, rng, masked=False):
    w = p.world
    s = w.center + w.scale * rng.standard_normal((b, D)) * 2.0
    a = (rng.random((b, w.n_agents)) * w.n_actions_agent).astype(np.int64)
    valid = np.broadcast_to(w.action_range(), (b, w.n_agents, w.a_max)).copy()
    if masked:  # take some actions away, never the taken one
        drop = rng.random(valid.shape) < 0.3
        drop[np.arange(b)[:, None], np.arange(w.n_agents)[None, :], a] = False
        valid &= ~drop
    return s, a, valid


def test_auto_features_rule_for_vector_worlds_and_path_networks(problem):
    """model.features = "auto": vector-split on a vector state; a path network is unchanged (onehot-centered); a
    named map is kept. The estimator's default is baseline everywhere ("expected" is opt-in)."""
    p = _vector_problem()
    assert p.scenario.model.features == "auto" and p.feature_name == "vector-split"
    assert p.scenario.actor.estimator == "baseline"
    assert problem("path-3-2-1").feature_name == "onehot-centered"
    assert _vector_problem(model={"features": "vector-centered"}).feature_name == "vector-centered"
    assert _vector_problem(actor={"estimator": "expected"}).scenario.actor.estimator == "expected"


def test_vector_split_definition_norm_dimension_and_action_sums():
    """x_j = [sqrt(1 - beta^2) u (x) c_j(a_j), beta u], ||x_j|| = 1, d = (D + 1)(A_max + 1); over agent j's actions
    the product part sums to zero and the state part to n_j beta u."""
    p = _vector_problem()
    w = p.world
    rng = np.random.default_rng(1)
    s, a, _ = _batch(p, 30, rng)
    X = features("vector-split", w, s, a)
    d = (D + 1) * (w.a_max + 1)
    assert X.shape == (30, 2, d) and p.d == feature_dim("vector-split", w) == d
    np.testing.assert_allclose(np.linalg.norm(X, axis=-1), 1.0, rtol=0, atol=1e-15)
    Xc = features("vector-centered", w, s, a)
    u = np.concatenate([(s - w.center) / w.scale, np.ones((30, 1))], 1)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    k = (D + 1) * w.a_max
    np.testing.assert_allclose(X[..., :k], np.sqrt(1 - SPLIT_BETA ** 2) * Xc, rtol=0, atol=1e-15)
    np.testing.assert_allclose(X[..., k:], SPLIT_BETA * np.broadcast_to(u[:, None], (30, 2, D + 1)), rtol=0, atol=1e-15)
    Xa = action_features("vector-split", w, s)  # (B, N, A, d)
    for j, nj in enumerate(w.n_actions_agent.tolist()):
        tot = Xa[:, j, :nj].sum(1)
        np.testing.assert_allclose(tot[:, :k], 0.0, rtol=0, atol=1e-14)
        np.testing.assert_allclose(tot[:, k:], nj * SPLIT_BETA * u, rtol=0, atol=1e-14)


def _reference_expected(k, theta, W_out, Xa, valid, init):
    """sum_b sum_a pi(a|s_b) (Q_i(s_b, a, a_-i) - V_b) grad log pi(a|s_b) / |B|, written plainly in numpy: Q_i the
    whole critic (every block) with robot k's action set to a, grad log pi = psi - E_pi psi (eq. 25)."""
    B, N, A, d = Xa.shape
    m = theta.shape[0]
    sb, b, scale = init.sb_flat.reshape(N, m), init.b_np[k], init.scale
    x0 = Xa[:, :, 0]  # the other robots' actions: any fixed choice (their blocks cancel in Q - V)
    g = np.zeros((m, d))
    for s in range(B):
        v = valid[s, k]
        pre = Xa[s, k] @ theta.T  # (A, m)
        f = scale * (np.maximum(pre, 0.0) * b).sum(-1)
        f = np.where(v, f, -np.inf)
        pi = np.exp(f - f.max())
        pi /= pi.sum()
        Q = np.zeros(A)
        for c in range(A):
            x = x0[s].copy()
            x[k] = Xa[s, k, c]
            Q[c] = sum((np.maximum(W_out[j] @ x[j], 0.0) * sb[j]).sum() for j in range(N))
        V = (pi * Q)[v].sum()
        psi = scale * (b * (pre > 0))[:, :, None] * Xa[s, k][:, None, :]  # (A, m, d)
        mean = np.einsum("a,ard->rd", pi, psi)
        for c in np.flatnonzero(v):
            g += pi[c] * (Q[c] - V) * (psi[c] - mean)
    return g / B


@pytest.mark.parametrize("masked", [False, True])
def test_expected_estimator_kernel_matches_the_numpy_reference(masked):
    p = _vector_problem(model={"m": 6})
    init, w = p.init, p.world
    rng = np.random.default_rng(2)
    s, a, valid = _batch(p, 24, rng, masked)
    X, Xa = features(p.feature_name, w, s, a), action_features(p.feature_name, w, s)
    worst = 0.0
    for sigma in (0.0, 1.0, 6.0):
        thetas = init.W0_np + sigma * rng.standard_normal(init.W0_np.shape)
        W_out = init.W0_np + 2.0 * rng.standard_normal(init.W0_np.shape)
        for i in range(1, p.n + 1):
            g = steps.actor_gradient(i, thetas[i - 1], W_out, X, Xa, valid, a, init, "expected")
            want = _reference_expected(i - 1, thetas[i - 1], W_out, Xa, valid, init)
            worst = max(worst, np.abs(g - want).max() / np.abs(want).max())
    assert worst <= 1e-12, worst


def test_expected_estimator_is_the_baseline_estimator_averaged_over_the_agents_action():
    """expected(s) = sum_c pi_i(c|s) baseline(s, a_i = c): the same estimate without robot i's sampling noise."""
    p = _vector_problem(model={"m": 6})
    init, w = p.init, p.world
    rng = np.random.default_rng(3)
    s, a, valid = _batch(p, 10, rng)
    Xa = action_features(p.feature_name, w, s)
    thetas = init.W0_np + 3.0 * rng.standard_normal(init.W0_np.shape)
    W_out = init.W0_np + 2.0 * rng.standard_normal(init.W0_np.shape)
    from dnpg.kernels import actor as ka
    for i in range(1, p.n + 1):
        k = i - 1
        pi = ka.policy(thetas[k], Xa, valid, k, init.b_np[k], init.scale)  # (B, A)
        want = np.zeros_like(thetas[k])
        for b in range(len(s)):
            for c in range(w.n_actions_agent[k]):
                ab = a[b:b + 1].copy()
                ab[0, k] = c
                Xb = features(p.feature_name, w, s[b:b + 1], ab)
                want += pi[b, c] * steps.actor_gradient(i, thetas[k], W_out, Xb, Xa[b:b + 1], valid[b:b + 1], ab,
                                                        init, "baseline")
        got = steps.actor_gradient(i, thetas[k], W_out, features(p.feature_name, w, s, a), Xa, valid, a, init,
                                   "expected")
        np.testing.assert_allclose(got, want / len(s), rtol=1e-10, atol=1e-12 * np.abs(want).max())
