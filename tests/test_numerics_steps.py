"""Numerical properties of the agent's steps and the samplers (ALGORITHM.md 2-3), each against an
independent computation: the defining formula of the paper, autograd, a dense solve, chi-squared tests.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from agent import steps
from dnpg.model import networks as nw
from dnpg.model.features import action_features, features
from dnpg.model.rng import stream
from dnpg.envs.path import PathEnv
from envserver.sampler import PolicySampler, actor_batch, restart_chain, visitation_states
from tests import reference as ref
from tests.numerics_common import M8, ev11, ev321, moving_thetas, randn, random_valid_actions  # noqa: F401 (fixtures)


# ------------------------------------------------------------------ agent steps

def _td(W, x, x2, r, gamma, init):
    """(g, delta) of ref.td_semigradient with g as the full (N, m, d) gradient (it returns g factored as
    coef (N, m) with g = coef (outer) x)."""
    coef, delta = ref.td_semigradient(W, torch.stack([x, x2], -1).contiguous(), r, gamma, init)
    return coef.unsqueeze(-1) * x.unsqueeze(1), delta


def _critic_step(row, Ws, own, x, x2, r, eta, gamma, init):
    return ref.critic_step(row, Ws, own, torch.stack([x, x2], -1).contiguous(), r, eta, gamma, init)


def test_td_semigradient_is_delta_times_grad_Q(problem):
    """td_semigradient: delta = Q(z) - (1-g) r - g Q(z') with the agent's own reward, and g = delta * grad_W Q(z)."""
    p = problem("path-3-2-1", M8)
    w, init = p.world, p.init
    rng = np.random.default_rng(11)
    s = w.states[rng.choice(w.n_states, 2)]
    X = torch.from_numpy(features(p.feature_name, w, s, random_valid_actions(w, s, rng)))
    W = init.W0 + 0.5 * randn(rng, *init.W0.shape)
    Wc = W.clone()
    r, gam = -0.6666, 0.9
    g, delta = _td(W, X[0], X[1], r, gam, init)
    want = float(ref.critic_q(W, X[0], init)) - (1 - gam) * r - gam * float(ref.critic_q(W, X[1], init))
    assert delta == pytest.approx(want, rel=1e-12, abs=1e-15) and abs(delta) > 1e-3
    auto = torch.func.grad(lambda V: ref.critic_q(V, X[0], init))(W)
    torch.testing.assert_close(g, delta * auto, rtol=1e-12, atol=1e-16)
    assert torch.equal(W, Wc)
    # critic_step = Proj(sum_j a_ij W_j - eta g_i)
    Ws = {1: W, 2: W + 0.01, 3: W - 0.02}
    row = [(1, 0.5), (2, 0.25), (3, 0.25)]
    new, d2 = _critic_step(row, Ws, 1, X[0], X[1], r, 2.0, gam, init)
    assert d2 == delta
    torch.testing.assert_close(new, ref.project_blocks(0.5 * W + 0.25 * Ws[2] + 0.25 * Ws[3] - 2.0 * g, init),
                               rtol=1e-12, atol=1e-14)


def test_consensus_mix_preserves_consensus_and_is_linear():
    """consensus_mix: identical W_j with weights summing to 1 return W (1e-15); the mix is linear in the W_j; inputs are not modified."""
    rng = np.random.default_rng(12)
    W = randn(rng, 6, 4, 5) / math.sqrt(5)
    rows = [[(1, 1 / 3), (2, 1 / 3), (6, 1 / 3)], [(2, 0.5), (3, 0.5)], [(4, 1.0)],
            [(1, 0.25), (2, 0.125), (3, 0.125), (4, 0.25), (5, 0.125), (6, 0.125)]]
    for row in rows:
        Ws = {j: W.clone() for j, _ in row}
        assert float((ref.consensus_mix(row, Ws) - W).abs().max()) <= 1e-15
        for j in Ws:
            assert torch.equal(Ws[j], W)
    row = rows[3]
    A = {j: randn(rng, 6, 4, 5) for j, _ in row}
    B = {j: randn(rng, 6, 4, 5) for j, _ in row}
    a, b = 0.7, -1.9
    lhs = ref.consensus_mix(row, {j: a * A[j] + b * B[j] for j in A})
    torch.testing.assert_close(lhs, a * ref.consensus_mix(row, A) + b * ref.consensus_mix(row, B),
                               rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(ref.consensus_mix(row, A), sum(w_ * A[j] for j, w_ in row), rtol=1e-14, atol=1e-15)


@pytest.fixture(scope="module")
def actor_setup(ev321, moving_thetas):
    p, ev = ev321
    w = p.world
    table = ev.local_policies(moving_thetas)
    pol = PolicySampler(w, p.feature_name, p.init, moving_thetas, table)
    rng_s = stream(0, "test", "actor")
    s, a, _ = actor_batch(PathEnv(w), pol, 20, rng_s)
    s = w.native(s)
    s0 = np.repeat(w.start[None], 4, 0)  # z_b at zeta too: every robot there has >= 2 actions
    s, a = np.vstack([s0, s]), np.vstack([pol.act(s0, w.valid(s0), rng_s), a])
    rng = np.random.default_rng(13)
    W_out = p.init.W0 + 0.5 * randn(rng, *p.init.W0.shape)
    X = torch.from_numpy(features(p.feature_name, w, s, a))
    Xa = torch.from_numpy(action_features(p.feature_name, w, s))
    valid = torch.from_numpy(w.valid(s))
    return p, s, a, W_out, X, Xa, valid


def _kernel_gradient(i, th, W_out, X, Xa, valid, a, init, estimator):
    """agent.steps.actor_gradient (the kernel) on the torch inputs of these tests, as a torch tensor."""
    return torch.from_numpy(steps.actor_gradient(i, np.ascontiguousarray(th.numpy()), W_out.numpy(), X.numpy(),
                                                 Xa.numpy(), valid.numpy(), np.asarray(a), init, estimator))


def test_actor_gradient_paper_and_baseline_estimators(actor_setup, moving_thetas):
    """actor_gradient (the kernel): paper = (1/B) sum Q_i(z_b) grad log pi_i(a_i,b|s_b) by autograd; paper - baseline =
    (1/B) sum b_i(s_b, a_-i,b) grad log pi_i, b_i = E_{a'~pi_i} Q_i(s, a', a_-i) by brute force."""
    p, s, a, W_out, X, Xa, valid = actor_setup
    w, init = p.world, p.init
    B = len(s)
    for i in range(1, w.n_agents + 1):
        k = i - 1
        th = torch.from_numpy(moving_thetas[k])
        glp = torch.stack([torch.func.grad(lambda t: ref.masked_log_softmax(
            ref.actor_logits(t, Xa[b, k], init.b[k], init.scale), valid[b, k])[a[b, k]])(th) for b in range(B)])
        q = torch.stack([ref.critic_q(W_out, X[b], init) for b in range(B)])
        paper = _kernel_gradient(i, th, W_out, X, Xa, valid, a, init, "paper")
        torch.testing.assert_close(paper, torch.einsum("b,brd->rd", q, glp) / B, rtol=1e-10, atol=1e-16)
        base = _kernel_gradient(i, th, W_out, X, Xa, valid, a, init, "baseline")
        bval = torch.zeros(B, dtype=torch.float64)
        for b in range(B):
            pi = ref.policy(th, Xa[b, k], valid[b, k], init.b[k], init.scale)
            for ap in range(int(w.n_actions[s[b, k]])):
                acts = a[b].copy()
                acts[k] = ap
                bval[b] += pi[ap] * ref.critic_q(W_out, torch.from_numpy(features(p.feature_name, w, s[b][None],
                                                                                 acts[None])[0]), init)
        torch.testing.assert_close(paper - base, torch.einsum("b,brd->rd", bval, glp) / B, rtol=1e-9, atol=1e-15)
        assert float((paper - base).abs().max()) > 1e-8  # the baseline does something


def test_score_has_zero_mean_so_the_baseline_is_unbiased(actor_setup, moving_thetas):
    """sum_a pi_i(a|s) grad log pi_i(a|s) = 0, hence E_{a_i~pi_i}[baseline estimate] = E_{a_i~pi_i}[paper estimate] exactly."""
    p, s, a, W_out, X, Xa, valid = actor_setup
    w, init = p.world, p.init
    for i in range(1, w.n_agents + 1):
        k = i - 1
        th = torch.from_numpy(moving_thetas[k])
        for b in (0, 5, 11, 17, 23):  # zeta and sampled states
            A = int(w.n_actions[s[b, k]])
            Xs = Xa[b, k][None].expand(w.a_max, -1, -1)
            vs = valid[b, k][None].expand(w.a_max, -1)
            glp = ref.grad_log_pi(th, Xs, vs, torch.arange(w.a_max), init.b[k], init.scale)[:A]
            pi = ref.policy(th, Xa[b, k], valid[b, k], init.b[k], init.scale)[:A]
            assert float(torch.einsum("a,ard->rd", pi, glp).abs().max()) <= 1e-15
            # exact expectation over a_i (a_-i fixed) of the two estimators on the single sample z_b
            acts = np.repeat(a[b][None], A, 0)
            acts[:, k] = np.arange(A)
            sb = np.repeat(s[b][None], A, 0)
            Xb = torch.from_numpy(features(p.feature_name, w, sb, acts))
            Xab = torch.from_numpy(action_features(p.feature_name, w, sb))
            vb = torch.from_numpy(w.valid(sb))
            g = {e: torch.stack([_kernel_gradient(i, th, W_out, Xb[j:j + 1], Xab[j:j + 1], vb[j:j + 1],
                                                  acts[j:j + 1], init, e) for j in range(A)])
                 for e in ("paper", "baseline")}
            mean = {e: torch.einsum("a,ard->rd", pi, g[e]) for e in g}
            torch.testing.assert_close(mean["baseline"], mean["paper"], rtol=0, atol=1e-15)


def test_actor_step_is_projected_ascent(problem):
    """actor_step (the kernel) = Proj_{ball(theta0, R)}(theta + eta_a g), with the entropy term: theta + eta_a (g + tau
    gH); weighted_output = sum_t eta_t W(t) / sum_t eta_t."""
    rng = np.random.default_rng(14)
    th0 = rng.standard_normal((8, 7))
    th, g, gH = th0 + 0.1 * rng.standard_normal((8, 7)), rng.standard_normal((8, 7)), rng.standard_normal((8, 7))
    assert np.array_equal(steps.actor_step(th, th0, g, 1e-3, 5.0), th + 1e-3 * g)
    assert np.array_equal(steps.actor_step(th, th0, g, 1e-3, 5.0, gH, 0.25), th + 1e-3 * (g + 0.25 * gH))
    big = steps.actor_step(th, th0, g, 1e3, 5.0)
    assert float(np.sqrt(((big - th0) ** 2).sum())) == pytest.approx(5.0, rel=1e-12)
    np.testing.assert_allclose(big - th0, (th + 1e3 * g - th0) * (5.0 / np.sqrt(((th + 1e3 * g - th0) ** 2).sum())),
                               rtol=1e-13, atol=0)
    Ws = [rng.standard_normal((2, 3, 4)) for _ in range(3)]
    etas = [1.0, 0.5, 0.25]
    acc = sum(e * W for e, W in zip(etas, Ws))
    assert np.array_equal(steps.weighted_output(acc, sum(etas)), acc / 1.75)
    assert steps.step_size(3, 2.0, "constant", 0.9) == 2.0
    assert steps.step_size(3, 2.0, "theory", 0.9) == pytest.approx(2.0 * 0.1 / (24 * 2.0), rel=1e-15)


# ------------------------------------------------------------------ samplers

def test_restart_chain_transitions_follow_the_world(ev321, moving_thetas):
    """restart_chain: (s2, r) = world.step(s, a) for every transition, actions valid, and each z continues from z' or restarts at zeta."""
    p, ev = ev321
    w = p.world
    pol = PolicySampler(w, p.feature_name, p.init, moving_thetas, ev.local_policies(moving_thetas))
    cb = restart_chain(PathEnv(w), pol, 300, stream(0, "test", "chain"))
    S, S2 = w.native(cb.s), w.native(cb.s2)
    assert np.array_equal(S, cb.s) and not cb.done.any()  # node indices as exact floats; its episodes never end
    nxt, r = w.step(S, cb.a)  # batched path, independent of the sampler's single-state path
    assert np.array_equal(S2, nxt) and np.array_equal(cb.r, r)
    assert (cb.a < w.n_actions[S]).all() and (cb.a >= 0).all() and (cb.a2 < w.n_actions[S2]).all()
    cont = (S[1:] == S2[:-1]).all(1)
    restart = (S[1:] == w.start).all(1)
    assert (cont | restart).all()
    keep = cont & ~restart
    assert np.array_equal(cb.a[1:][keep], cb.a2[:-1][keep])
    assert restart.sum() >= 10 and keep.sum() >= 100  # both branches happen


def test_same_stream_same_draws(ev321, moving_thetas):
    """The same (seed, round) stream gives bitwise identical sampler draws; another round gives different ones; the table is only a cache."""
    p, ev = ev321
    w = p.world
    table = ev.local_policies(moving_thetas)
    pol = PolicySampler(w, p.feature_name, p.init, moving_thetas, table)

    def draw(k, sampler=pol):
        rng = stream(0, "env", "round", k)
        env = PathEnv(w)
        cb = restart_chain(env, sampler, 40, rng)
        return (cb.s, cb.a, cb.s2, cb.a2, cb.r, cb.done) + actor_batch(env, sampler, 30, rng)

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
    thetas = p.init.W0.numpy()  # the shared init: near-uniform policy
    pi = ev.local_policies(thetas)
    _, P = dense(w, pi)
    zeta = np.zeros(w.n_states)
    zeta[w.start_index] = 1.0
    nu = np.linalg.solve((np.eye(w.n_states) - w.gamma * P).T, (1 - w.gamma) * zeta)
    assert nu.sum() == pytest.approx(1.0, abs=1e-12) and (nu >= -1e-15).all()
    n = 20000
    s, a, m = actor_batch(PathEnv(w), PolicySampler(w, p.feature_name, p.init, thetas, pi), n, stream(0, "test", "nu"))
    s = w.native(s)
    assert np.array_equal(m, w.valid(s))
    counts = np.bincount(w.state_index(s), minlength=w.n_states)
    stat, df = _chi2(counts, nu)
    assert stat < _chi2_threshold(df), stat
    assert 0.5 * np.abs(counts / n - nu).sum() < 0.03
    # actions: P(a_i = 1) = sum_s nu(s) pi_i(1|s), for every robot
    for i in range(w.n_agents):
        q = float((nu * pi[i, :, 1]).sum())
        assert abs((a[:, i] == 1).mean() - q) < 4 * math.sqrt(q * (1 - q) / n)
    # the plain visitation sampler with the same stream is the state part of actor_batch
    s2, m2 = visitation_states(PathEnv(w), PolicySampler(w, p.feature_name, p.init, thetas, pi), n, stream(0, "test", "nu"))
    assert np.array_equal(s, s2) and np.array_equal(m, m2)


def test_restart_chain_is_stationary_at_nu(ev11, dense):
    """Every transition of restart_chain has s ~ nu_pi (it starts from an exact draw and nu is its stationary law): chi-square at t = 0 and t = 3."""
    p, ev = ev11
    w = p.world
    thetas = p.init.W0.numpy()
    pi = ev.local_policies(thetas)
    _, P = dense(w, pi)
    zeta = np.zeros(w.n_states)
    zeta[w.start_index] = 1.0
    nu = np.linalg.solve((np.eye(w.n_states) - w.gamma * P).T, (1 - w.gamma) * zeta)
    pol = PolicySampler(w, p.feature_name, p.init, thetas, pi)
    n = 3000
    rng = stream(0, "test", "stationary")
    env = PathEnv(w)
    chains = [restart_chain(env, pol, 4, rng) for _ in range(n)]
    for t in (0, 3):
        counts = np.bincount(w.state_index(w.native(np.stack([c.s[t] for c in chains]))), minlength=w.n_states)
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
