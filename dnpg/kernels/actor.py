"""The actor of Algorithm 1, compiled: the softmax policy (eqs. 18, 19), grad log pi (eqs. 20, 25), the
policy-gradient estimate with the agent's own critic (eq. 30), the entropy term, the projected step (eq. 31).

Layouts: theta_i (m, d); a critic parameter (N, m, d); ``X`` (B, N, d) the features of z_b; ``Xa`` (B, N, A, d)
every robot's features for every local action; ``valid`` (B, N, A); ``a`` (B, N). ``k`` = i - 1 is the agent's
column. The specification is dnpg/model/networks.py and agent's reference functions in torch (tests/test_kernels.py:
1e-12 relative). Dot products of length d run in dnpg.kernels.critic's fixed order; every other sum in index order.
"""
from __future__ import annotations

import math

import numpy as np

from dnpg.kernels.jit import B3, F1, F2, F3, F4, I2, b1, device, f8, i8, kernel
from dnpg.kernels.mathlib import exp, log
from numba import uint64 as U


@device
def _dot(w, base, x, xb, d):
    """w[base:base+d] . x[xb:xb+d] in dnpg.kernels.critic's fixed order: four partial sums over the index mod 4, the
    last d mod 4 terms into the first, added as (s0 + s1) + (s2 + s3)."""
    a0 = 0.0
    a1 = 0.0
    a2 = 0.0
    a3 = 0.0
    n4 = d // 4
    for c in range(n4):
        k = U(4 * c)
        p = base + k
        t = xb + k
        a0 += w[p] * x[t]
        a1 += w[p + U(1)] * x[t + U(1)]
        a2 += w[p + U(2)] * x[t + U(2)]
        a3 += w[p + U(3)] * x[t + U(3)]
    for k in range(4 * n4, d):
        a0 += w[base + U(k)] * x[xb + U(k)]
    return (a0 + a1) + (a2 + a3)


@device
def _policy_at(theta, xa, xa_base, valid, v_base, A, b, scale, f, pre, pi):
    """log pi_i(.|s) into ``f`` and pi_i(.|s) into ``pi`` at one state (A actions); ``pre`` (A, m) gets the actor's
    pre-activations theta_r . x_i(s, a') of the valid actions. f_i(s, a') = (mN)^-p sum_r b_r ReLU(theta_r . x)
    (eq. 18), the softmax over the valid actions (eq. 19): log pi = (f - max) - log sum exp(f - max), pi = exp(log
    pi); -inf and 0 where invalid."""
    m, d = theta.shape
    tf = theta.ravel()
    mx = -math.inf
    for c in range(A):
        if not valid[v_base + c]:
            continue
        s = 0.0
        for r in range(m):
            p = _dot(tf, U(r * d), xa, U(xa_base + c * d), d)
            pre[c, r] = p
            if p > 0.0:
                s += b[r] * p
        f[c] = scale * s
        if f[c] > mx:
            mx = f[c]
    z = 0.0
    for c in range(A):
        if valid[v_base + c]:
            z += exp(f[c] - mx)
    lz = log(z)
    for c in range(A):
        if valid[v_base + c]:
            f[c] = (f[c] - mx) - lz
            pi[c] = exp(f[c])
        else:
            f[c] = -math.inf
            pi[c] = 0.0


@kernel(F2(F2, F4, B3, i8, F1, f8))
def policy(theta, Xa, valid, k, b, scale):
    """pi_i(a'|s) (S, A) for the states of ``Xa`` (S, N, A, d) (exactly 0 where invalid), agent column k."""
    S, N, A, d = Xa.shape
    m = theta.shape[0]
    out = np.empty((S, A))
    f = np.empty(A)
    pre = np.empty((A, m))
    xa = Xa.ravel()
    va = valid.ravel()
    for s in range(S):
        _policy_at(theta, xa, (s * N + k) * A * d, va, (s * N + k) * A, A, b, scale, f, pre, out[s])
    return out


@kernel(F3(F3, F4, B3, F2, f8))
def local_policies(thetas, Xa, valid, b, scale):
    """pi_i(a_i|s) (N, S, A) of every agent i (thetas (N, m, d), signs b (N, m)): the envserver's policy table."""
    N = thetas.shape[0]
    S, _, A, _ = Xa.shape
    out = np.empty((N, S, A))
    for k in range(N):
        out[k] = policy(thetas[k], Xa, valid, k, b[k], scale)
    return out


@device
def _critic_blocks(W, x, xb_step, N, m, d, sb, qb):
    """Q_i's block sums at one z: qb[j] = sum_r sb_jr ReLU(W_jr . x_j) (eq. 17 is their sum in j order)."""
    wf = W.ravel()
    for j in range(N):
        s = 0.0
        for r in range(m):
            p = _dot(wf, U((j * m + r) * d), x, U(xb_step + j * d), d)
            if p > 0.0:
                s += p * sb[j * m + r]
        qb[j] = s


@kernel(F2(F2, F3, F3, F4, B3, I2, i8, F1, F1, f8, b1))
def actor_gradient(theta, W_out, X, Xa, valid, a, k, sb, b, scale, baseline):
    """g_i = (1/|B|) sum_b Q_i,out(z_b) grad log pi_i(a_i,b | s_b) (eq. 30), grad log pi = psi(a) - E_pi[psi]
    (eq. 25), psi_r(s, a') = (mN)^-p b_r 1{theta_r . x > 0} x (eq. 20). ``baseline``: Q_i,out(z_b) minus
    E_{a'~pi_i} Q_i,out(s_b, a', a_-i) (only block i of the critic reads robot i's action). ``sb`` (N m) the
    critic's output weights, ``b`` (m) the actor's signs."""
    B, N, d = X.shape
    A = Xa.shape[2]
    m = theta.shape[0]
    g = np.zeros((m, d))
    qb = np.empty(N)
    f = np.empty(A)
    pi = np.empty(A)
    pre = np.empty((A, m))
    mean = np.empty(d)
    xf = X.ravel()
    xa = Xa.ravel()
    va = valid.ravel()
    wf = W_out.ravel()
    for s in range(B):
        _critic_blocks(W_out, xf, s * N * d, N, m, d, sb, qb)
        q = 0.0
        for j in range(N):
            q += qb[j]
        base_a = (s * N + k) * A * d
        _policy_at(theta, xa, base_a, va, (s * N + k) * A, A, b, scale, f, pre, pi)
        if baseline:
            expect = 0.0
            for c in range(A):
                if not va[(s * N + k) * A + c]:
                    continue
                qi = 0.0  # block k of Q_i,out with robot i's action replaced by c
                for r in range(m):
                    p = _dot(wf, U((k * m + r) * d), xa, U(base_a + c * d), d)
                    if p > 0.0:
                        qi += p * sb[k * m + r]
                t = 0.0
                for j in range(N):
                    t += qi if j == k else qb[j]
                expect += pi[c] * t
            q = q - expect
        at = a[s, k]
        for r in range(m):
            cr = scale * b[r]
            mean[:] = 0.0  # E_pi[psi_r] (eq. 25), summed over the actions in order
            for c in range(A):
                if va[(s * N + k) * A + c] and pre[c, r] > 0.0:
                    for e in range(d):
                        mean[e] += pi[c] * (cr * xa[base_a + c * d + e])
            active = pre[at, r] > 0.0
            for e in range(d):
                taken = cr * xa[base_a + at * d + e] if active else 0.0
                g[r, e] += q * (taken - mean[e])
    for r in range(m):
        for e in range(d):
            g[r, e] = g[r, e] / B
    return g


@kernel(F2(F2, F4, B3, i8, F1, f8))
def entropy_gradient(theta, Xa, valid, k, b, scale):
    """(1/|B|) sum_b grad_theta_i H(pi_i(.|s_b)), H = -sum_a pi_a log pi_a: grad H = -sum_a pi_a (log pi_a + H)
    psi_i(s, a) (from eq. 25 and sum_a pi_a grad log pi_a = 0); only robot i's valid actions count."""
    B, N, A, d = Xa.shape
    m = theta.shape[0]
    g = np.zeros((m, d))
    f = np.empty(A)
    pi = np.empty(A)
    pre = np.empty((A, m))
    w = np.empty(A)
    xa = Xa.ravel()
    va = valid.ravel()
    for s in range(B):
        base_a = (s * N + k) * A * d
        _policy_at(theta, xa, base_a, va, (s * N + k) * A, A, b, scale, f, pre, pi)
        H = 0.0
        for c in range(A):
            if va[(s * N + k) * A + c]:
                H += pi[c] * f[c]
        H = -H
        for c in range(A):
            w[c] = -pi[c] * (f[c] + H) if va[(s * N + k) * A + c] else 0.0
        for r in range(m):
            cr = scale * b[r]
            for c in range(A):
                if w[c] == 0.0 or not pre[c, r] > 0.0:
                    continue
                for e in range(d):
                    g[r, e] += w[c] * (cr * xa[base_a + c * d + e])
    for r in range(m):
        for e in range(d):
            g[r, e] = g[r, e] / B
    return g


@kernel(F2(F2, F2, F2, F2, f8, f8, f8))
def actor_step(theta, theta0, g, gH, tau, eta_a, radius):
    """theta_i(k+1) = Proj_{S_i,B^theta}(theta_i(k) + eta_a (g + tau gH)) (eq. 31 with the entropy term; tau = 0:
    eq. 31 exactly): the ball ||theta - theta_i(0)|| <= B / sqrt(N)."""
    m, d = theta.shape
    t = np.empty((m, d))
    for r in range(m):
        for e in range(d):
            gg = g[r, e] + tau * gH[r, e] if tau > 0.0 else g[r, e]
            t[r, e] = theta[r, e] + eta_a * gg
    tf = t.ravel()
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    s3 = 0.0
    t0 = theta0.ravel()
    n = tf.size
    n4 = n // 4
    for c in range(n4):
        p = U(4 * c)
        e0 = tf[p] - t0[p]
        e1 = tf[p + U(1)] - t0[p + U(1)]
        e2 = tf[p + U(2)] - t0[p + U(2)]
        e3 = tf[p + U(3)] - t0[p + U(3)]
        s0 += e0 * e0
        s1 += e1 * e1
        s2 += e2 * e2
        s3 += e3 * e3
    for c in range(4 * n4, n):
        e0 = tf[U(c)] - t0[U(c)]
        s0 += e0 * e0
    norm = math.sqrt((s0 + s1) + (s2 + s3))
    if norm > radius:
        f_ = radius / norm
        for c in range(n):
            tf[c] = t0[c] + (tf[c] - t0[c]) * f_
    return t


@kernel(F2(F2, F3, F4, B3, i8, F1, F1, f8))
def actor_gradient_expected(theta, W_out, Xa, valid, k, sb, b, scale):
    """The all-action estimate g_i = (1/|B|) sum_b sum_a pi_i(a|s_b) (Q_i,out(s_b, a, a_-i) - V_b) grad log
    pi_i(a|s_b) over agent i's valid actions, V_b = sum_a pi_i(a|s_b) Q_i,out(s_b, a, a_-i): the expectation over
    a_i ~ pi_i of the baseline estimate (the taken a_i is not read). Only block k of the critic reads robot i's
    action, so Q - V is block k's q_k(a) - sum_c pi(c) q_k(c); and sum_a pi (Q - V) = 0 turns grad log pi(a) =
    psi(a) - E_pi[psi] (eq. 25) into psi(a). Fixed order: V over the actions and g over the batch each in four
    partial sums by index mod 4, combined (s0 + s1) + (s2 + s3)."""
    B, N, A, d = Xa.shape
    m = theta.shape[0]
    g = np.zeros((4, m, d))
    f = np.empty(A)
    pi = np.empty(A)
    pre = np.empty((A, m))
    qk = np.empty(A)
    part = np.empty(4)
    xa = Xa.ravel()
    va = valid.ravel()
    wf = W_out.ravel()
    for s in range(B):
        base_a = (s * N + k) * A * d
        vb = (s * N + k) * A
        _policy_at(theta, xa, base_a, va, vb, A, b, scale, f, pre, pi)
        part[:] = 0.0
        for c in range(A):
            qk[c] = 0.0
            if not va[vb + c]:
                continue
            q = 0.0  # block k of Q_i,out with robot i's action c, its neurons in order
            for r in range(m):
                p = _dot(wf, U((k * m + r) * d), xa, U(base_a + c * d), d)
                if p > 0.0:
                    q += p * sb[k * m + r]
            qk[c] = q
            part[c % 4] += pi[c] * q
        V = (part[0] + part[1]) + (part[2] + part[3])
        gs = g[s % 4]
        for c in range(A):
            if not va[vb + c]:
                continue
            wc = pi[c] * (qk[c] - V)
            for r in range(m):
                if not pre[c, r] > 0.0:
                    continue
                cr = wc * (scale * b[r])
                for e in range(d):
                    gs[r, e] += cr * xa[base_a + c * d + e]
    out = np.empty((m, d))
    for r in range(m):
        for e in range(d):
            out[r, e] = ((g[0, r, e] + g[1, r, e]) + (g[2, r, e] + g[3, r, e])) / B
    return out
