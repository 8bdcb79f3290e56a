"""Numerical properties of the algorithm core: networks, steps, exact evaluator, samplers (ALGORITHM.md 1-3).

Every check is against an independent computation: torch autograd, finite differences, a dense
linear solve, plain value iteration, Monte Carlo, or the defining formula of the paper.
"""
from __future__ import annotations

import inspect
import math

import numpy as np
import pytest
import torch

from agent import steps
from dnpg import networks as nw
from dnpg.features import action_features, features
from dnpg.rng import stream
from envserver.evaluator import ExactEvaluator, JointSolver, monte_carlo_J, optimal_J, uniform_J
from envserver.sampler import PolicySampler, actor_batch, restart_chain, visitation_states

M8 = "model.m=8"


# ------------------------------------------------------------------ helpers

def randn(rng: np.random.Generator, *shape: int) -> torch.Tensor:
    return torch.from_numpy(rng.standard_normal(shape))


def random_valid_actions(world, states: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """a uniform valid local action for every robot of every state (B, N)."""
    return (rng.random(states.shape) * world.n_actions[states]).astype(np.int64)


def perturbed_thetas(p, seed: int, sigma: float = 3.0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return p.init.W0 + sigma * randn(rng, *p.init.W0.shape)


@pytest.fixture(scope="module")
def ev321(problem):
    p = problem("path-3-2-1", M8)
    return p, ExactEvaluator(p.world, p.feature_name, p.init)


@pytest.fixture(scope="module")
def ev11(problem):
    p = problem("path-1-1", M8)
    return p, ExactEvaluator(p.world, p.feature_name, p.init)


@pytest.fixture(scope="module")
def moving_thetas(ev321):
    """A clearly non-uniform 3-2-1 policy (J well above the uniform value): noise plus a push along grad J."""
    p, ev = ev321
    th = perturbed_thetas(p, 2)
    _, g, _ = ev.J_and_grad(th)
    th = th + 50.0 * g / g.abs().max()
    assert ev.J(th) > uniform_J(p.world) + 0.02
    return th


# ------------------------------------------------------------------ definitions of Section IV-A

def test_features_are_unit_norm_onehots(problem):
    """phi_j(s, a_j): one-hot of every robot's node plus one-hot of a_j, unit L2 norm, as in ALGORITHM.md 2."""
    p = problem("path-3-2-1", M8)
    w = p.world
    rng = np.random.default_rng(0)
    s = w.states[rng.choice(w.n_states, 20, replace=False)]
    a = random_valid_actions(w, s, rng)
    X = features(p.feature_name, w, s, a).numpy()
    assert X.shape == (20, w.n_agents, p.d) and X.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(X, axis=-1), 1.0, rtol=0, atol=1e-15)
    c = 1 / math.sqrt(w.n_agents + 1)
    for b in range(20):
        for j in range(w.n_agents):
            want = np.zeros(p.d)
            want[np.arange(w.n_agents) * w.n_nodes + s[b]] = c
            want[w.n_agents * w.n_nodes + a[b, j]] = c
            assert np.array_equal(X[b, j], want)
    Xa = action_features(p.feature_name, w, s).numpy()
    for k in range(w.a_max):
        assert np.array_equal(Xa[:, :, k], features(p.feature_name, w, s, np.full_like(s, k)).numpy())


def test_critic_and_actor_match_their_defining_sums(problem):
    """Q_i = (mN)^-p sum_r b_r ReLU(W_r^T x_block(r)), f_i = (mN)^-p sum_r b_(i-1)m+r ReLU(theta_r^T x_i), pi = masked softmax."""
    p = problem("path-3-2-1", M8)
    w, init = p.world, p.init
    n, m = w.n_agents, p.scenario.model.m
    assert init.scale == pytest.approx((m * n) ** -p.scenario.model.p, rel=1e-15)
    rng = np.random.default_rng(1)
    s = w.states[rng.choice(w.n_states, 6, replace=False)]
    a = random_valid_actions(w, s, rng)
    X = features(p.feature_name, w, s, a)
    W = init.W0 + 0.5 * randn(rng, *init.W0.shape)
    Q = nw.critic_q(W, X, init)
    for b in range(len(s)):
        want = sum(init.scale * float(init.b[j, r]) * max(float(W[j, r] @ X[b, j]), 0.0)
                   for j in range(n) for r in range(m))
        assert float(Q[b]) == pytest.approx(want, rel=1e-12, abs=1e-15)
        assert float(nw.critic_q(W, X[b], init)) == pytest.approx(want, rel=1e-12, abs=1e-15)
    Xa = action_features(p.feature_name, w, s)
    valid = torch.from_numpy(w.valid(s))
    for i in range(n):
        th = init.W0[i] + randn(rng, m, p.d)
        f = nw.actor_logits(th, Xa[:, i], init.b[i], init.scale)
        want = init.scale * (init.b[i] * (Xa[:, i] @ th.T).clamp_min(0)).sum(-1)
        torch.testing.assert_close(f, want, rtol=1e-12, atol=1e-15)
        pi = nw.policy(th, Xa[:, i], valid[:, i], init.b[i], init.scale)
        e = torch.where(valid[:, i], f.exp(), 0.0)
        torch.testing.assert_close(pi, e / e.sum(-1, keepdim=True), rtol=1e-12, atol=1e-15)
        assert (pi[~valid[:, i]] == 0).all()


def test_psi_and_grad_log_pi_equal_autograd(problem):
    """psi_i(s,a) = d f_i(s,a)/d theta and grad_log_pi = d log pi_i(a|s)/d theta (autograd), at a theta with no zero pre-activation."""
    p = problem("path-3-2-1", M8)
    w, init = p.world, p.init
    rng = np.random.default_rng(3)
    s = np.vstack([w.start[None], w.states[rng.choice(w.n_states, 15, replace=False)]])
    Xa = action_features(p.feature_name, w, s)
    valid = torch.from_numpy(w.valid(s))
    a = torch.from_numpy(random_valid_actions(w, s, rng))
    for i in range(w.n_agents):
        theta = init.W0[i] + 2.0 * randn(rng, *init.W0[i].shape)
        X, v, b_i = Xa[:, i], valid[:, i], init.b[i]
        pre = torch.einsum("rd,bad->bar", theta, X)
        assert (pre != 0).all() and (pre > 0).any() and (pre < 0).any()  # both ReLU branches, no kink
        jac = torch.func.jacrev(lambda t: nw.actor_logits(t, X, b_i, init.scale))(theta)  # (B, A, m, d)
        torch.testing.assert_close(nw.psi(theta, X, b_i, init.scale), jac, rtol=1e-12, atol=1e-15)
        rows = torch.arange(len(s))
        jl = torch.func.jacrev(
            lambda t: nw.masked_log_softmax(nw.actor_logits(t, X, b_i, init.scale), v)[rows, a[:, i]])(theta)
        glp = nw.grad_log_pi(theta, X, v, a[:, i], b_i, init.scale)
        assert float(glp.abs().max()) > 1e-3  # not trivially zero
        torch.testing.assert_close(glp, jl, rtol=1e-10, atol=1e-14)


def test_critic_grad_equals_autograd(problem):
    """critic_grad(W, x) returns (Q_i(z; W), grad_W Q_i(z; W)) equal to critic_q and its autograd gradient."""
    p = problem("path-3-2-1", M8)
    w, init = p.world, p.init
    rng = np.random.default_rng(4)
    for _ in range(3):
        s = w.states[rng.integers(w.n_states)][None]
        x = features(p.feature_name, w, s, random_valid_actions(w, s, rng))[0]
        W = init.W0 + 0.7 * randn(rng, *init.W0.shape)
        pre = nw.critic_preact(W, x)
        assert (pre != 0).all() and (pre > 0).any() and (pre < 0).any()
        q, g = nw.critic_grad(W, x, init)
        auto = torch.func.grad(lambda V: nw.critic_q(V, x, init))(W)
        assert float(q) == pytest.approx(float(nw.critic_q(W, x, init)), rel=1e-13, abs=1e-16)
        assert g.shape == W.shape
        torch.testing.assert_close(g, auto, rtol=1e-12, atol=1e-15)


# ------------------------------------------------------------------ exact evaluator

@pytest.mark.parametrize("name", ["path-1-1", "path-3-2-1"])
def test_exact_grad_J_matches_central_finite_differences(problem, name):
    """ExactEvaluator.J_and_grad's gradient equals central finite differences of J (rel. err < 1e-5) on a non-uniform policy."""
    p = problem(name, M8)
    ev = ExactEvaluator(p.world, p.feature_name, p.init)
    th = perturbed_thetas(p, 5)
    v = ev.valid.permute(1, 0, 2).to(torch.float64)
    assert float((ev.local_policies(th) - v / v.sum(-1, keepdim=True)).abs().max()) > 0.1  # non-uniform
    J, g, _ = ev.J_and_grad(th)
    assert J == pytest.approx(ev.J(th), rel=1e-14)
    pre = torch.einsum("nrd,snad->nsar", th, ev.Xa)  # (N, S, A, m) every pre-activation
    h = 1e-5
    flat = g.reshape(-1)
    cand = torch.nonzero(flat.abs() > 0.1 * flat.abs().max()).reshape(-1).numpy()
    rng = np.random.default_rng(6)
    checked = 0
    for k in rng.permutation(cand):
        i, r, _ = np.unravel_index(k, th.shape)
        if float(pre[i, :, :, r].abs().min()) <= 2 * h:  # a ReLU kink inside [-h, h]: skip this coordinate
            continue
        e = torch.zeros_like(th)
        e.view(-1)[k] = h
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
    mc = monte_carlo_J(p.world, p.feature_name, p.init, moving_thetas, stream(0, "test", "mc"), episodes=4000)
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
    Vn, _ = dense(w, ev.local_policies(th).numpy())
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
    out = nw.project_blocks(W, init)
    assert torch.equal(W, Wc), "the input was modified"
    assert ((out - init.W0).flatten(1).norm(dim=1) <= R + 1e-12).all()
    for j in range(n):
        _check_radial_projection(W[j], init.W0[j], out[j], R)
    best = float((W - out).norm())
    for k in range(200):  # random feasible points, half of them close to the projection
        if k % 2:
            P = torch.stack([_random_in_ball(rng, init.W0[j], R) for j in range(n)])
        else:
            P = nw.project_blocks(out + 1e-3 * randn(rng, n, m, d), init)
        assert float((W - P).norm()) >= best - 1e-12
    # everything inside: returned unchanged
    inside = init.W0 + 0.1 * R * randn(rng, n, m, d) / math.sqrt(m * d)
    assert torch.equal(nw.project_blocks(inside, init), inside)


def test_project_ball_is_the_euclidean_projection():
    """project_ball: result within radius of theta0; inside unchanged (bitwise); outside radially onto the sphere; nearest feasible point."""
    rng = np.random.default_rng(10)
    theta0 = randn(rng, 8, 7) / math.sqrt(7)
    R = 2.5
    for scale in (0.3, 0.99, 1.5, 40.0):
        th = theta0 + 0.123456789 + randn(rng, 8, 7)
        th = theta0 + (th - theta0) * (scale * R / float((th - theta0).norm()))
        out = nw.project_ball(th, theta0, R)
        assert float((out - theta0).norm()) <= R + 1e-12
        _check_radial_projection(th, theta0, out, R)
        best = float((th - out).norm())
        for k in range(200):
            P = _random_in_ball(rng, theta0, R) if k % 2 else nw.project_ball(out + 1e-3 * randn(rng, 8, 7), theta0, R)
            assert float((th - P).norm()) >= best - 1e-12
    th = theta0 + 0.1 + randn(rng, 8, 7) * 0.01
    assert torch.equal(nw.project_ball(th, theta0, R), th)


# ------------------------------------------------------------------ agent steps

def _td(W, x, x2, r, gamma, init):
    """(g, delta) of steps.td_semigradient with g as the full (N, m, d) gradient, for either calling convention:
    (W, x, x2, ...) -> (g, delta), or stacked xx (N, d, 2) -> (coef (N, m), delta) with g = coef (outer) x."""
    if "xx" in inspect.signature(steps.td_semigradient).parameters:
        coef, delta = steps.td_semigradient(W, torch.stack([x, x2], -1).contiguous(), r, gamma, init)
        return coef.unsqueeze(-1) * x.unsqueeze(1), delta
    return steps.td_semigradient(W, x, x2, r, gamma, init)


def _critic_step(row, Ws, own, x, x2, r, eta, gamma, init):
    if "xx" in inspect.signature(steps.critic_step).parameters:
        return steps.critic_step(row, Ws, own, torch.stack([x, x2], -1).contiguous(), r, eta, gamma, init)
    return steps.critic_step(row, Ws, own, x, x2, r, eta, gamma, init)


def test_td_semigradient_is_delta_times_grad_Q(problem):
    """td_semigradient: delta = Q(z) - (1-g) r - g Q(z') with the agent's own reward, and g = delta * grad_W Q(z)."""
    p = problem("path-3-2-1", M8)
    w, init = p.world, p.init
    rng = np.random.default_rng(11)
    s = w.states[rng.choice(w.n_states, 2)]
    X = features(p.feature_name, w, s, random_valid_actions(w, s, rng))
    W = init.W0 + 0.5 * randn(rng, *init.W0.shape)
    Wc = W.clone()
    r, gam = -0.6666, 0.9
    g, delta = _td(W, X[0], X[1], r, gam, init)
    want = float(nw.critic_q(W, X[0], init)) - (1 - gam) * r - gam * float(nw.critic_q(W, X[1], init))
    assert delta == pytest.approx(want, rel=1e-12, abs=1e-15) and abs(delta) > 1e-3
    auto = torch.func.grad(lambda V: nw.critic_q(V, X[0], init))(W)
    torch.testing.assert_close(g, delta * auto, rtol=1e-12, atol=1e-16)
    assert torch.equal(W, Wc)
    # critic_step = Proj(sum_j a_ij W_j - eta g_i)
    Ws = {1: W, 2: W + 0.01, 3: W - 0.02}
    row = [(1, 0.5), (2, 0.25), (3, 0.25)]
    new, d2 = _critic_step(row, Ws, 1, X[0], X[1], r, 2.0, gam, init)
    assert d2 == delta
    torch.testing.assert_close(new, nw.project_blocks(0.5 * W + 0.25 * Ws[2] + 0.25 * Ws[3] - 2.0 * g, init),
                               rtol=1e-12, atol=1e-14)


def test_consensus_mix_preserves_consensus_and_is_linear():
    """consensus_mix: identical W_j with weights summing to 1 return W (1e-15); the mix is linear in the W_j; inputs are not modified."""
    rng = np.random.default_rng(12)
    W = randn(rng, 6, 4, 5) / math.sqrt(5)
    rows = [[(1, 1 / 3), (2, 1 / 3), (6, 1 / 3)], [(2, 0.5), (3, 0.5)], [(4, 1.0)],
            [(1, 0.25), (2, 0.125), (3, 0.125), (4, 0.25), (5, 0.125), (6, 0.125)]]
    for row in rows:
        Ws = {j: W.clone() for j, _ in row}
        assert float((steps.consensus_mix(row, Ws) - W).abs().max()) <= 1e-15
        for j in Ws:
            assert torch.equal(Ws[j], W)
    row = rows[3]
    A = {j: randn(rng, 6, 4, 5) for j, _ in row}
    B = {j: randn(rng, 6, 4, 5) for j, _ in row}
    a, b = 0.7, -1.9
    lhs = steps.consensus_mix(row, {j: a * A[j] + b * B[j] for j in A})
    torch.testing.assert_close(lhs, a * steps.consensus_mix(row, A) + b * steps.consensus_mix(row, B),
                               rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(steps.consensus_mix(row, A), sum(w_ * A[j] for j, w_ in row), rtol=1e-14, atol=1e-15)


@pytest.fixture(scope="module")
def actor_setup(ev321, moving_thetas):
    p, ev = ev321
    w = p.world
    table = ev.local_policies(moving_thetas).detach()
    pol = PolicySampler(w, p.feature_name, p.init, moving_thetas, table)
    rng_s = stream(0, "test", "actor")
    s, a = actor_batch(w, pol, 20, rng_s)
    s0 = np.repeat(w.start[None], 4, 0)  # z_b at zeta too: every robot there has >= 2 actions
    s, a = np.vstack([s0, s]), np.vstack([pol.act(s0, rng_s), a])
    rng = np.random.default_rng(13)
    W_out = p.init.W0 + 0.5 * randn(rng, *p.init.W0.shape)
    X = features(p.feature_name, w, s, a)
    Xa = action_features(p.feature_name, w, s)
    valid = torch.from_numpy(w.valid(s))
    return p, s, a, W_out, X, Xa, valid


def test_actor_gradient_paper_and_baseline_estimators(actor_setup, moving_thetas):
    """actor_gradient: paper = (1/B) sum Q_i(z_b) grad log pi_i(a_i,b|s_b); paper - baseline = (1/B) sum b_i(s_b, a_-i,b) grad log pi_i, b_i = E_{a'~pi_i} Q_i(s, a', a_-i)."""
    p, s, a, W_out, X, Xa, valid = actor_setup
    w, init = p.world, p.init
    at = torch.from_numpy(a)
    B = len(s)
    for i in range(1, w.n_agents + 1):
        k = i - 1
        th = moving_thetas[k]
        glp = torch.stack([torch.func.grad(lambda t: nw.masked_log_softmax(
            nw.actor_logits(t, Xa[b, k], init.b[k], init.scale), valid[b, k])[a[b, k]])(th) for b in range(B)])
        q = torch.stack([nw.critic_q(W_out, X[b], init) for b in range(B)])
        paper = steps.actor_gradient(i, th, W_out, X, Xa, valid, at, init, "paper")
        torch.testing.assert_close(paper, torch.einsum("b,brd->rd", q, glp) / B, rtol=1e-10, atol=1e-16)
        base = steps.actor_gradient(i, th, W_out, X, Xa, valid, at, init, "baseline")
        bval = torch.zeros(B, dtype=torch.float64)
        for b in range(B):
            pi = nw.policy(th, Xa[b, k], valid[b, k], init.b[k], init.scale)
            for ap in range(int(w.n_actions[s[b, k]])):
                acts = a[b].copy()
                acts[k] = ap
                bval[b] += pi[ap] * nw.critic_q(W_out, features(p.feature_name, w, s[b][None], acts[None])[0], init)
        torch.testing.assert_close(paper - base, torch.einsum("b,brd->rd", bval, glp) / B, rtol=1e-9, atol=1e-15)
        assert float((paper - base).abs().max()) > 1e-8  # the baseline does something


def test_score_has_zero_mean_so_the_baseline_is_unbiased(actor_setup, moving_thetas):
    """sum_a pi_i(a|s) grad log pi_i(a|s) = 0, hence E_{a_i~pi_i}[baseline estimate] = E_{a_i~pi_i}[paper estimate] exactly."""
    p, s, a, W_out, X, Xa, valid = actor_setup
    w, init = p.world, p.init
    for i in range(1, w.n_agents + 1):
        k = i - 1
        th = moving_thetas[k]
        for b in (0, 5, 11, 17, 23):  # zeta and sampled states
            A = int(w.n_actions[s[b, k]])
            Xs = Xa[b, k][None].expand(w.a_max, -1, -1)
            vs = valid[b, k][None].expand(w.a_max, -1)
            glp = nw.grad_log_pi(th, Xs, vs, torch.arange(w.a_max), init.b[k], init.scale)[:A]
            pi = nw.policy(th, Xa[b, k], valid[b, k], init.b[k], init.scale)[:A]
            assert float(torch.einsum("a,ard->rd", pi, glp).abs().max()) <= 1e-15
            # exact expectation over a_i (a_-i fixed) of the two estimators on the single sample z_b
            acts = np.repeat(a[b][None], A, 0)
            acts[:, k] = np.arange(A)
            sb = np.repeat(s[b][None], A, 0)
            Xb = features(p.feature_name, w, sb, acts)
            Xab = action_features(p.feature_name, w, sb)
            vb = torch.from_numpy(w.valid(sb))
            at = torch.from_numpy(acts)
            g = {e: torch.stack([steps.actor_gradient(i, th, W_out, Xb[j:j + 1], Xab[j:j + 1], vb[j:j + 1],
                                                      at[j:j + 1], init, e) for j in range(A)])
                 for e in ("paper", "baseline")}
            mean = {e: torch.einsum("a,ard->rd", pi, g[e]) for e in g}
            torch.testing.assert_close(mean["baseline"], mean["paper"], rtol=0, atol=1e-15)


def test_actor_step_is_projected_ascent(problem):
    """actor_step = Proj_{ball(theta0, R)}(theta + eta_a g); weighted_output = sum_t eta_t W(t) / sum_t eta_t."""
    rng = np.random.default_rng(14)
    th0 = randn(rng, 8, 7)
    th, g = th0 + 0.1 * randn(rng, 8, 7), randn(rng, 8, 7)
    torch.testing.assert_close(steps.actor_step(th, th0, g, 1e-3, 5.0), th + 1e-3 * g, rtol=0, atol=0)
    big = steps.actor_step(th, th0, g, 1e3, 5.0)
    assert float((big - th0).norm()) == pytest.approx(5.0, rel=1e-12)
    Ws = [randn(rng, 2, 3, 4) for _ in range(3)]
    etas = [1.0, 0.5, 0.25]
    acc = sum(e * W for e, W in zip(etas, Ws))
    torch.testing.assert_close(steps.weighted_output(acc, sum(etas)), acc / 1.75, rtol=0, atol=0)
    assert steps.step_size(3, 2.0, "constant", 0.9) == 2.0
    assert steps.step_size(3, 2.0, "theory", 0.9) == pytest.approx(2.0 * 0.1 / (24 * 2.0), rel=1e-15)


# ------------------------------------------------------------------ samplers

def test_restart_chain_transitions_follow_the_world(ev321, moving_thetas):
    """restart_chain: (s2, r) = world.step(s, a) for every transition, actions valid, and each z continues from z' or restarts at zeta."""
    p, ev = ev321
    w = p.world
    pol = PolicySampler(w, p.feature_name, p.init, moving_thetas, ev.local_policies(moving_thetas).detach())
    cb = restart_chain(w, pol, 300, stream(0, "test", "chain"))
    nxt, r = w.step(cb.s, cb.a)  # batched path, independent of the sampler's single-state path
    assert np.array_equal(cb.s2, nxt) and np.array_equal(cb.r, r)
    assert (cb.a < w.n_actions[cb.s]).all() and (cb.a >= 0).all() and (cb.a2 < w.n_actions[cb.s2]).all()
    cont = (cb.s[1:] == cb.s2[:-1]).all(1)
    restart = (cb.s[1:] == w.start).all(1)
    assert (cont | restart).all()
    keep = cont & ~restart
    assert np.array_equal(cb.a[1:][keep], cb.a2[:-1][keep])
    assert restart.sum() >= 10 and keep.sum() >= 100  # both branches happen


def test_same_stream_same_draws(ev321, moving_thetas):
    """The same (seed, round) stream gives bitwise identical sampler draws; another round gives different ones; the table is only a cache."""
    p, ev = ev321
    w = p.world
    table = ev.local_policies(moving_thetas).detach()
    pol = PolicySampler(w, p.feature_name, p.init, moving_thetas, table)

    def draw(k, sampler=pol):
        rng = stream(0, "env", "round", k)
        cb = restart_chain(w, sampler, 40, rng)
        return (cb.s, cb.a, cb.s2, cb.a2, cb.r) + actor_batch(w, sampler, 30, rng)

    one, two = draw(3), draw(3)
    assert all(np.array_equal(x, y) for x, y in zip(one, two))
    assert not all(np.array_equal(x, y) for x, y in zip(one, draw(4)))
    untabled = PolicySampler(w, p.feature_name, p.init, moving_thetas)
    assert all(np.array_equal(x, y) for x, y in zip(one, draw(3, untabled)))


def _chi2(counts: np.ndarray, q: np.ndarray) -> tuple[float, int]:
    """Pearson statistic of counts against probabilities q, states with expected count < 5 pooled; (stat, df)."""
    E = counts.sum() * q
    big = E >= 5
    O_, E_ = counts[big], E[big]
    if (~big).any():
        O_, E_ = np.r_[O_, counts[~big].sum()], np.r_[E_, E[~big].sum()]
    return float(((O_ - E_) ** 2 / E_).sum()), len(O_) - 1


def _chi2_threshold(df: int, z: float = 3.719) -> float:
    """Wilson-Hilferty upper quantile of chi2(df) (z = 3.719: p = 1e-4)."""
    c = 2 / (9 * df)
    return df * (1 - c + z * math.sqrt(c)) ** 3


def test_actor_batch_follows_the_discounted_visitation_measure(ev11, dense):
    """actor_batch draws s ~ nu = (1-g) zeta^T (I - g P_pi)^-1 (chi-square and TV on 20000 draws) and a_i ~ pi_i(.|s)."""
    p, ev = ev11
    w = p.world
    thetas = p.init.W0.clone()  # the shared init: near-uniform policy
    pi = ev.local_policies(thetas).detach()
    _, P = dense(w, pi.numpy())
    zeta = np.zeros(w.n_states)
    zeta[w.start_index] = 1.0
    nu = np.linalg.solve((np.eye(w.n_states) - w.gamma * P).T, (1 - w.gamma) * zeta)
    assert nu.sum() == pytest.approx(1.0, abs=1e-12) and (nu >= -1e-15).all()
    n = 20000
    s, a = actor_batch(w, PolicySampler(w, p.feature_name, p.init, thetas, pi), n, stream(0, "test", "nu"))
    counts = np.bincount(w.state_index(s), minlength=w.n_states)
    stat, df = _chi2(counts, nu)
    assert stat < _chi2_threshold(df), stat
    assert 0.5 * np.abs(counts / n - nu).sum() < 0.03
    # actions: P(a_i = 1) = sum_s nu(s) pi_i(1|s), for every robot
    for i in range(w.n_agents):
        q = float((nu * pi[i, :, 1].numpy()).sum())
        assert abs((a[:, i] == 1).mean() - q) < 4 * math.sqrt(q * (1 - q) / n)
    # the plain visitation sampler with the same stream is the state part of actor_batch
    s2 = visitation_states(w, PolicySampler(w, p.feature_name, p.init, thetas, pi), n, stream(0, "test", "nu"))
    assert np.array_equal(s, s2)


def test_restart_chain_is_stationary_at_nu(ev11, dense):
    """Every transition of restart_chain has s ~ nu_pi (it starts from an exact draw and nu is its stationary law): chi-square at t = 0 and t = 3."""
    p, ev = ev11
    w = p.world
    thetas = p.init.W0.clone()
    pi = ev.local_policies(thetas).detach()
    _, P = dense(w, pi.numpy())
    zeta = np.zeros(w.n_states)
    zeta[w.start_index] = 1.0
    nu = np.linalg.solve((np.eye(w.n_states) - w.gamma * P).T, (1 - w.gamma) * zeta)
    pol = PolicySampler(w, p.feature_name, p.init, thetas, pi)
    n = 3000
    rng = stream(0, "test", "stationary")
    chains = [restart_chain(w, pol, 4, rng) for _ in range(n)]
    for t in (0, 3):
        counts = np.bincount(w.state_index(np.stack([c.s[t] for c in chains])), minlength=w.n_states)
        stat, df = _chi2(counts, nu)
        assert stat < _chi2_threshold(df), (t, stat)


def test_shared_init_distribution_and_determinism(problem):
    """shared_init: b in {-1,+1} (balanced), W'(0) ~ N(0, I/d), scale (mN)^-p, radius B/sqrt(N); theta_i(0) = block i; same seed, same init."""
    rng = np.random.default_rng(15)
    n, m, d = 6, 200, 40
    init = nw.shared_init(n, m, d, 0.6, 12.0, rng)
    assert init.b.shape == (n, m) and set(init.b.unique().tolist()) == {-1.0, 1.0}
    assert abs(float(init.b.mean())) < 4 / math.sqrt(n * m)
    W = init.W0.numpy()
    assert W.shape == (n, m, d) and W.dtype == np.float64
    assert abs(W.mean()) < 4 / math.sqrt(W.size * d)
    assert W.var() * d == pytest.approx(1.0, abs=4 * math.sqrt(2 / W.size))
    assert init.scale == pytest.approx((m * n) ** -0.6, rel=1e-15) and init.radius == pytest.approx(12 / math.sqrt(6))
    torch.testing.assert_close(init.sb, init.scale * init.b, rtol=0, atol=0)
    assert torch.equal(init.theta0(3), init.W0[2])
    a, b = problem("path-1-1").init, problem("path-1-1", "train.seed=0", "train.rounds=1").init
    assert a is not b and torch.equal(a.W0, b.W0) and torch.equal(a.b, b.b)
    c = problem("path-1-1", "train.seed=1").init
    assert not torch.equal(a.W0, c.W0)
