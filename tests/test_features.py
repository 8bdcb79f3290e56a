"""The zero-sum feature map ``onehot-centered``: its definition, and the property it exists for."""
from __future__ import annotations

import numpy as np
import torch

from dnpg.model import networks as nw
from dnpg.model.features import action_features, feature_dim, features
from tests.numerics_common import random_valid_actions


def test_onehot_centered_is_the_unit_norm_product_of_node_onehots_and_a_zero_sum_action_code(problem):
    """x_j(s, a) = u(s) (x) c(s_j, a): u one-hot of every robot's node / sqrt(N); c = e_a - mean of the valid e's
    at robot j's node, unit norm (e_0 where only "stay" is valid)."""
    p = problem("path-3-2-1", "model.features=onehot-centered")
    w = p.world
    n, A = w.n_agents, w.a_max
    pairs = [(k, int(v)) for k in range(n) for v in w.reachable_nodes[k]]  # (robot, node) pairs, robot-major
    assert len(pairs) == 20  # 3-2-1: robots at b1 reach 3 nodes, at b2 4, at b3 3 (b1 b2 b3 b1 b2 b3)
    assert p.d == feature_dim("onehot-centered", w) == len(pairs) * A
    rng = np.random.default_rng(0)
    s = w.states[rng.choice(w.n_states, 40, replace=False)]
    a = random_valid_actions(w, s, rng)
    X = features("onehot-centered", w, s, a).numpy()
    np.testing.assert_allclose(np.linalg.norm(X, axis=-1), 1.0, rtol=0, atol=1e-15)
    for b in range(len(s)):
        u = np.array([1 / np.sqrt(n) if s[b, k] == v else 0.0 for k, v in pairs])
        for j in range(n):
            k = int(w.n_actions[s[b, j]])
            c = np.zeros(A)
            if k == 1:
                c[0] = 1.0
            else:
                c[:k] = -1.0 / k
                c[a[b, j]] += 1.0
                c /= np.linalg.norm(c)
            np.testing.assert_allclose(X[b, j], np.kron(u, c), rtol=0, atol=1e-15)


def test_onehot_centered_keeps_an_active_actor_neuron_at_every_state(problem):
    """Over the valid actions of a state the pre-activations theta_r . x(s, a) sum to zero, so every neuron is active
    at one of them: no parameter can make a state's logits all zero (the trap of ``onehot``, where a shared state
    part pushes every neuron below zero and the policy there is stuck at uniform with zero gradient)."""
    p = problem("path-3-2-1", "model.features=onehot-centered")
    w, init = p.world, p.init
    rng = np.random.default_rng(1)
    Xa = action_features("onehot-centered", w, w.states)  # every reachable state
    valid = torch.from_numpy(w.valid(w.states))
    multi = torch.from_numpy(w.n_actions[w.states] >= 2)  # (S, N) robots with a choice
    for trial in range(20):
        theta = init.W0[trial % w.n_agents] + 10.0 * torch.from_numpy(rng.standard_normal(init.W0.shape[1:]))
        for i in range(w.n_agents):
            pre = torch.einsum("rd,sad->sar", theta, Xa[:, i])  # (S, A, m)
            total = (pre * valid[:, i, :, None]).sum(1)  # (S, m)
            assert total[multi[:, i]].abs().max() < 1e-12
            active = ((pre > 0) & valid[:, i, :, None]).any(1)  # (S, m): active at some valid action
            assert active[multi[:, i]].all()
    # the contrast: under ``onehot`` a parameter exists with no active neuron at the start state
    q = problem("path-3-2-1", "model.features=onehot")
    Xs = action_features("onehot", q.world, q.world.start[None])[0, 0]  # robot 1 at its start: (A, d)
    theta = -torch.ones(q.scenario.model.m, q.d, dtype=torch.float64)
    assert (Xs @ theta.T <= 0).all()
    f = nw.actor_logits(theta, Xs, q.init.b[0], q.init.scale)
    assert (f == 0).all()
