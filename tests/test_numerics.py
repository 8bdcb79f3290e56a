"""Numerical properties of the algorithm core: networks, exact evaluator, projections (ALGORITHM.md 1-3).

Every check is against an independent computation: torch autograd, finite differences, a dense
linear solve, plain value iteration, Monte Carlo, or the defining formula of the paper.
(The agent's steps and the samplers: test_numerics_steps.py.)
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dnpg.model import networks as nw
from tests import reference as ref
from dnpg.model.features import action_features, features
from dnpg.model.rng import stream
from dnpg.model.exact import ExactEvaluator, JointSolver, optimal_J, uniform_J
from dnpg.envs.path import PathEnv
from envserver.sampler import PolicySampler, monte_carlo_J
from tests.numerics_common import M8, ev11, ev321, moving_thetas, perturbed_thetas, randn, random_valid_actions  # noqa: F401 (fixtures)


# ------------------------------------------------------------------ definitions of Section IV-A

def test_features_are_unit_norm_onehots(problem):
    """phi_j(s, a_j): one-hot of every robot's node plus one-hot of a_j, unit L2 norm, as in ALGORITHM.md 2."""
    p = problem("path-3-2-1", M8, "model.features=onehot")
    w = p.world
    rng = np.random.default_rng(0)
    s = w.states[rng.choice(w.n_states, 20, replace=False)]
    a = random_valid_actions(w, s, rng)
    X = features(p.feature_name, w, s, a)
    assert X.shape == (20, w.n_agents, p.d) and X.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(X, axis=-1), 1.0, rtol=0, atol=1e-15)
    c = 1 / math.sqrt(w.n_agents + 1)
    for b in range(20):
        for j in range(w.n_agents):
            want = np.zeros(p.d)
            want[np.arange(w.n_agents) * w.n_nodes + s[b]] = c
            want[w.n_agents * w.n_nodes + a[b, j]] = c
            assert np.array_equal(X[b, j], want)
    Xa = action_features(p.feature_name, w, s)
    for k in range(w.a_max):
        assert np.array_equal(Xa[:, :, k], features(p.feature_name, w, s, np.full_like(s, k)))


def test_critic_and_actor_match_their_defining_sums(problem):
    """Q_i = (mN)^-p sum_r b_r ReLU(W_r^T x_block(r)), f_i = (mN)^-p sum_r b_(i-1)m+r ReLU(theta_r^T x_i), pi = masked softmax."""
    p = problem("path-3-2-1", M8)
    w, init = p.world, p.init
    n, m = w.n_agents, p.scenario.model.m
    assert init.scale == pytest.approx((m * n) ** -p.scenario.model.p, rel=1e-15)
    rng = np.random.default_rng(1)
    s = w.states[rng.choice(w.n_states, 6, replace=False)]
    a = random_valid_actions(w, s, rng)
    X = torch.from_numpy(features(p.feature_name, w, s, a))
    W = init.W0 + 0.5 * randn(rng, *init.W0.shape)
    Q = ref.critic_q(W, X, init)
    for b in range(len(s)):
        want = sum(init.scale * float(init.b[j, r]) * max(float(W[j, r] @ X[b, j]), 0.0)
                   for j in range(n) for r in range(m))
        assert float(Q[b]) == pytest.approx(want, rel=1e-12, abs=1e-15)
        assert float(ref.critic_q(W, X[b], init)) == pytest.approx(want, rel=1e-12, abs=1e-15)
    Xa = torch.from_numpy(action_features(p.feature_name, w, s))
    valid = torch.from_numpy(w.valid(s))
    for i in range(n):
        th = init.W0[i] + randn(rng, m, p.d)
        f = ref.actor_logits(th, Xa[:, i], init.b[i], init.scale)
        want = init.scale * (init.b[i] * (Xa[:, i] @ th.T).clamp_min(0)).sum(-1)
        torch.testing.assert_close(f, want, rtol=1e-12, atol=1e-15)
        pi = ref.policy(th, Xa[:, i], valid[:, i], init.b[i], init.scale)
        e = torch.where(valid[:, i], f.exp(), 0.0)
        torch.testing.assert_close(pi, e / e.sum(-1, keepdim=True), rtol=1e-12, atol=1e-15)
        assert (pi[~valid[:, i]] == 0).all()


def test_psi_and_grad_log_pi_equal_autograd(problem):
    """psi_i(s,a) = d f_i(s,a)/d theta and grad_log_pi = d log pi_i(a|s)/d theta (autograd), at a theta with no zero pre-activation."""
    p = problem("path-3-2-1", M8)
    w, init = p.world, p.init
    rng = np.random.default_rng(3)
    s = np.vstack([w.start[None], w.states[rng.choice(w.n_states, 15, replace=False)]])
    Xa = torch.from_numpy(action_features(p.feature_name, w, s))
    valid = torch.from_numpy(w.valid(s))
    a = torch.from_numpy(random_valid_actions(w, s, rng))
    for i in range(w.n_agents):
        theta = init.W0[i] + 2.0 * randn(rng, *init.W0[i].shape)
        X, v, b_i = Xa[:, i], valid[:, i], init.b[i]
        pre = torch.einsum("rd,bad->bar", theta, X)
        assert (pre != 0).all() and (pre > 0).any() and (pre < 0).any()  # both ReLU branches, no kink
        jac = torch.func.jacrev(lambda t: ref.actor_logits(t, X, b_i, init.scale))(theta)  # (B, A, m, d)
        torch.testing.assert_close(ref.psi(theta, X, b_i, init.scale), jac, rtol=1e-12, atol=1e-15)
        rows = torch.arange(len(s))
        jl = torch.func.jacrev(
            lambda t: ref.masked_log_softmax(ref.actor_logits(t, X, b_i, init.scale), v)[rows, a[:, i]])(theta)
        glp = ref.grad_log_pi(theta, X, v, a[:, i], b_i, init.scale)
        assert float(glp.abs().max()) > 1e-3  # not trivially zero
        torch.testing.assert_close(glp, jl, rtol=1e-10, atol=1e-14)


def test_critic_grad_equals_autograd(problem):
    """critic_grad(W, x) returns (Q_i(z; W), grad_W Q_i(z; W)) equal to critic_q and its autograd gradient."""
    p = problem("path-3-2-1", M8)
    w, init = p.world, p.init
    rng = np.random.default_rng(4)
    for _ in range(3):
        s = w.states[rng.integers(w.n_states)][None]
        x = torch.from_numpy(features(p.feature_name, w, s, random_valid_actions(w, s, rng))[0])
        W = init.W0 + 0.7 * randn(rng, *init.W0.shape)
        pre = ref.critic_preact(W, x)
        assert (pre != 0).all() and (pre > 0).any() and (pre < 0).any()
        q, g = ref.critic_grad(W, x, init)
        auto = torch.func.grad(lambda V: ref.critic_q(V, x, init))(W)
        assert float(q) == pytest.approx(float(ref.critic_q(W, x, init)), rel=1e-13, abs=1e-16)
        assert g.shape == W.shape
        torch.testing.assert_close(g, auto, rtol=1e-12, atol=1e-15)


# ------------------------------------------------------------------ exact evaluator

@pytest.mark.parametrize("name", ["path-1-1", "path-3-2-1"])
def test_exact_grad_J_matches_central_finite_differences(problem, name):
    """ExactEvaluator.J_and_grad's gradient equals central finite differences of J (rel. err < 1e-5) on a non-uniform policy."""
    p = problem(name, M8)
    ev = ExactEvaluator(p.world, p.feature_name, p.init)
    th = perturbed_thetas(p, 5)
    v = ev.valid.transpose(1, 0, 2).astype(np.float64)
    assert float(np.abs(ev.local_policies(th) - v / v.sum(-1, keepdims=True)).max()) > 0.1  # non-uniform
    J, g, _ = ev.J_and_grad(th)
    assert J == pytest.approx(ev.J(th), rel=1e-14)
    pre = np.einsum("nrd,snad->nsar", th, ev.Xa)  # (N, S, A, m) every pre-activation
    h = 1e-5
    flat = g.reshape(-1)
    cand = np.flatnonzero(np.abs(flat) > 0.1 * np.abs(flat).max())
    rng = np.random.default_rng(6)
    checked = 0
    for k in rng.permutation(cand):
        i, r, _ = np.unravel_index(k, th.shape)
        if float(np.abs(pre[i, :, :, r]).min()) <= 2 * h:  # a ReLU kink inside [-h, h]: skip this coordinate
            continue
        e = np.zeros_like(th)
        e.reshape(-1)[k] = h
        fd = (ev.J(th + e) - ev.J(th - e)) / (2 * h)
        assert abs(fd - float(flat[k])) <= 1e-5 * abs(float(flat[k])), (k, fd, float(flat[k]))
        checked += 1
        if checked == 3:
            break
    assert checked == 3


def test_exact_J_agrees_with_monte_carlo(ev321, moving_thetas):
    """ExactEvaluator.J equals the Monte Carlo return of the same policy: |J_exact - J_mc| < 4 half-widths (4000 episodes)."""
    p, ev = ev321
    J = ev.J(moving_thetas)
    pol = PolicySampler(p.world, p.feature_name, p.init, moving_thetas)
    mc = monte_carlo_J(PathEnv(p.world), pol, stream(0, "test", "mc"), episodes=4000)
    assert 0 < mc.half_width < 0.005 and mc.episodes == 4000
    assert abs(J - mc.J) < 4 * mc.half_width, (J, mc)
    assert abs(uniform_J(p.world) - mc.J) > 4 * mc.half_width  # the check can tell policies apart


REFERENCE = {"path-3-2-1": (1296, -0.170345203159, -0.1185), "path-1-1": (64, -0.110364787237, -0.092222222222)}


@pytest.mark.parametrize("name", sorted(REFERENCE))
def test_uniform_and_optimal_J_reference_values(problem, name):
    """uniform_J and optimal_J reproduce ALGORITHM.md's independent reference values to 1e-9."""
    w = problem(name).world
    S, Ju, Js = REFERENCE[name]
    assert w.n_states == S
    assert uniform_J(w) == pytest.approx(Ju, abs=1e-9)
    assert optimal_J(w) == pytest.approx(Js, abs=1e-9)


def plain_value_iteration(world, tol: float = 1e-15) -> np.ndarray:
    """V <- max_a (1-g) rbar + g V[next] over the valid joint actions, until the sup change is < tol."""
    t, g = world.tables, world.gamma
    s_idx, a_idx = np.nonzero(t.valid)  # row-major: sorted by state, every state has >= 1 valid action
    starts = np.flatnonzero(np.r_[True, np.diff(s_idx) != 0])
    assert len(starts) == world.n_states
    rbar, nxt = t.rbar[s_idx, a_idx], t.next[s_idx, a_idx]
    V = np.zeros(world.n_states)
    for _ in range(10_000):
        V2 = np.maximum.reduceat((1 - g) * rbar + g * V[nxt], starts)
        done = np.abs(V2 - V).max() < tol
        V = V2
        if done:
            return V
    raise AssertionError("value iteration did not converge")


@pytest.mark.parametrize("name", ["path-1-1", "path-3-2-1"])
def test_optimal_values_equal_plain_value_iteration(problem, name):
    """JointSolver.optimal_values (levels) equals plain iterative value iteration over world.tables at every state (1e-9)."""
    w = problem(name).world
    V = plain_value_iteration(w)
    V_levels = JointSolver(w).optimal_values().numpy()
    np.testing.assert_allclose(V_levels, V, rtol=0, atol=1e-9)
    assert optimal_J(w) == pytest.approx(V[w.start_index], abs=1e-9)


@pytest.mark.parametrize("name", ["path-1-1", "path-3-2-1"])
def test_policy_evaluation_equals_dense_linear_solve(problem, dense, name):
    """JointSolver.values of a random product policy equals the dense solve (I - g P_pi) V = (1-g) r_pi at every state (1e-10)."""
    p = problem(name, M8)
    w = p.world
    rng = np.random.default_rng(7)
    valid = w.valid(w.states).transpose(1, 0, 2)  # (N, S, A)
    raw = np.where(valid, rng.random(valid.shape) ** 3 + 1e-3, 0.0)
    pi = raw / raw.sum(-1, keepdims=True)
    solver = JointSolver(w)
    V = solver.values(solver.product_prob(torch.from_numpy(pi))).numpy()
    V_dense, _ = dense(w, pi)
    np.testing.assert_allclose(V, V_dense, rtol=0, atol=1e-10)
    # and the neural policy through ExactEvaluator.J
    ev = ExactEvaluator(w, p.feature_name, p.init)
    th = perturbed_thetas(p, 8)
    Vn, _ = dense(w, ev.local_policies(th))
    assert ev.J(th) == pytest.approx(Vn[w.start_index], abs=1e-10)


# ------------------------------------------------------------------ projections

def _random_in_ball(rng, center: torch.Tensor, radius: float) -> torch.Tensor:
    d = randn(rng, *center.shape)
    return center + d / d.norm() * radius * rng.random() ** (1 / center.numel())


def _check_radial_projection(w: torch.Tensor, c: torch.Tensor, out: torch.Tensor, R: float) -> None:
    """out is Proj_{ball(c, R)}(w): inside -> bitwise w; outside -> on the sphere, on the segment [c, w]."""
    dw = float((w - c).norm())
    if dw <= R:
        assert torch.equal(out, w), "a point inside the ball moved"
        return
    assert float((out - c).norm()) == pytest.approx(R, rel=1e-12)
    t = R / dw  # out - c = t (w - c), 0 < t < 1
    torch.testing.assert_close(out - c, t * (w - c), rtol=1e-12, atol=1e-14)


def test_project_blocks_is_the_blockwise_euclidean_projection():
    """project_blocks: every block within B/sqrt(N) of W0; inside blocks bitwise unchanged; outside ones radially onto the sphere; nearest feasible point."""
    rng = np.random.default_rng(9)
    n, m, d = 6, 4, 5
    init = nw.shared_init(n, m, d, 0.55, 3.0, rng)
    R = init.radius
    # W drawn independently of W0 (so W0 + (W - W0) is not W in floating point), blocks 1 and 3 far outside
    W = 1.3 * init.W0 + 0.1 * randn(rng, n, m, d) + 0.123456789
    W[1] += 5.0
    W[3] -= 2.0
    norms = (W - init.W0).flatten(1).norm(dim=1)
    assert (norms[[1, 3]] > R).all() and (norms[[0, 2, 4, 5]] <= R).all()
    Wc = W.clone()
    out = ref.project_blocks(W, init)
    assert torch.equal(W, Wc), "the input was modified"
    assert ((out - init.W0).flatten(1).norm(dim=1) <= R + 1e-12).all()
    for j in range(n):
        _check_radial_projection(W[j], init.W0[j], out[j], R)
    best = float((W - out).norm())
    for k in range(200):  # random feasible points, half of them close to the projection
        if k % 2:
            P = torch.stack([_random_in_ball(rng, init.W0[j], R) for j in range(n)])
        else:
            P = ref.project_blocks(out + 1e-3 * randn(rng, n, m, d), init)
        assert float((W - P).norm()) >= best - 1e-12
    # everything inside: returned unchanged
    inside = init.W0 + 0.1 * R * randn(rng, n, m, d) / math.sqrt(m * d)
    assert torch.equal(ref.project_blocks(inside, init), inside)


def test_project_ball_is_the_euclidean_projection():
    """project_ball: result within radius of theta0; inside unchanged (bitwise); outside radially onto the sphere; nearest feasible point."""
    rng = np.random.default_rng(10)
    theta0 = randn(rng, 8, 7) / math.sqrt(7)
    R = 2.5
    for scale in (0.3, 0.99, 1.5, 40.0):
        th = theta0 + 0.123456789 + randn(rng, 8, 7)
        th = theta0 + (th - theta0) * (scale * R / float((th - theta0).norm()))
        out = ref.project_ball(th, theta0, R)
        assert float((out - theta0).norm()) <= R + 1e-12
        _check_radial_projection(th, theta0, out, R)
        best = float((th - out).norm())
        for k in range(200):
            P = _random_in_ball(rng, theta0, R) if k % 2 else ref.project_ball(out + 1e-3 * randn(rng, 8, 7), theta0, R)
            assert float((th - P).norm()) >= best - 1e-12
    th = theta0 + 0.1 + randn(rng, 8, 7) * 0.01
    assert torch.equal(ref.project_ball(th, theta0, R), th)


