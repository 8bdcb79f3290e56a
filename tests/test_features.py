"""The zero-sum feature map ``onehot-centered``: its definition, and the property it exists for."""
from __future__ import annotations

import numpy as np
import torch

from tests import reference as ref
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
    X = features("onehot-centered", w, s, a)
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
    Xa = torch.from_numpy(action_features("onehot-centered", w, w.states))  # every reachable state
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
    Xs = torch.from_numpy(action_features("onehot", q.world, q.world.start[None])[0, 0])  # robot 1 at its start: (A, d)
    theta = -torch.ones(q.scenario.model.m, q.d, dtype=torch.float64)
    assert (Xs @ theta.T <= 0).all()
    f = ref.actor_logits(theta, Xs, q.init.b[0], q.init.scale)
    assert (f == 0).all()


def _layered_321(n: int, m: int = 16, features: str | None = None):
    """The 3-2-1 network with n robots (starts b1 b2 b3 repeated: bench/consensus.py and bench/scale.py's world),
    only [env] (and model.m) as a user would write it."""
    from dnpg.model.config import scenario_from_dict
    from dnpg.model.problem import Problem
    env = {"nodes": ["b1", "b2", "b3", "c1", "c2", "d"],
           "edges": [["b1", "c1"], ["b2", "c1"], ["b2", "c2"], ["b3", "c2"], ["c1", "d"], ["c2", "d"]],
           "destination": "d", "starts": [["b1", "b2", "b3"][k % 3] for k in range(n)]}
    model = {"m": m} | ({"features": features} if features else {})
    return Problem(scenario_from_dict({"env": env, "model": model}, "test"))


def test_auto_features_rule_from_the_worlds_size(problem):
    """model.features = "auto" (the default): onehot-centered while W_i = N x m x d_centered floats fits in 1 MiB
    (2^17 floats), else onehot. The shipped networks get onehot-centered; the 48-robot world of bench/scale.py gets
    onehot (48 x 16 x 480 = 368,640 centered floats would not fit); the bound is inclusive and m counts."""
    from dnpg.model.features import AUTO_MAX_W_FLOATS
    assert AUTO_MAX_W_FLOATS == 2 ** 17
    for name in ("path-1-1", "path-3-2-1", "path-4-3-1"):
        p = problem(name)
        assert p.scenario.model.features == "auto" and p.feature_name == "onehot-centered", name
    for n, want in ((6, "onehot-centered"), (12, "onehot-centered"), (24, "onehot-centered"), (48, "onehot")):
        p = _layered_321(n)
        assert p.feature_name == want, n
        assert p.d == feature_dim(want, p.world)
    d_c = feature_dim("onehot-centered", _layered_321(6).world)  # 60
    m_max = AUTO_MAX_W_FLOATS // (6 * d_c)  # 364: 6 x 364 x 60 = 131,040 floats
    assert _layered_321(6, m_max).feature_name == "onehot-centered"
    assert _layered_321(6, m_max + 1).feature_name == "onehot"
    assert _layered_321(48, features="onehot-centered").feature_name == "onehot-centered"  # a named map is kept


def test_unknown_feature_map_is_one_line_exit_2(tmp_path):
    from tests.e2e import dnpg
    p = dnpg("sim", "scenarios/path-1-1.toml", "--out", str(tmp_path / "x"), "--set", "model.features=fancy",
             check=False, timeout=60)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1 and "fancy" in lines[0] and "auto" in lines[0]
