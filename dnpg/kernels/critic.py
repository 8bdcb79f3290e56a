"""The distributed critic step of Algorithm 1, compiled: eqs. (28a)-(28c) fused into two passes over W_i(t), the
range check of a received W_j(t) in one pass, and W_i,out's accumulator (eq. 29).

Layouts (flat float64, C order): a critic parameter W is (N, m, d) seen as n = N m d floats; row q = j m + r (d
floats) reads x_j; ``sb`` (N m) are the fixed output weights (mN)^-p b_r; ``x``, ``x2`` (N, d) the features of z
and z'. The specification is tests/reference.py (the paper's steps in torch); tests/test_kernels.py holds the two
to 1e-12 relative.

The fixed order: a sum over a row or a block is four partial sums over the index mod 4 (the last terms, when the
length is not a multiple of 4, into the first), added as (s0 + s1) + (s2 + s3); a sum over rows or blocks runs in
index order. Indices are unsigned (``U``): numba then emits no negative-index wrap-around, so LLVM sees the four
loads as adjacent and may put the four partial sums in one vector register -- the same four IEEE sums.
"""
from __future__ import annotations

import math

from numba import types, uint64 as U

from dnpg.kernels.jit import F1, F2, I1, R1, device, f8, i8, kernel

SLACK = 1e-9  # relative margin of the projection's bound against rounding in the mix (about 1e-16 relative)


@device
def _dots(w, base, x, y, xb, d):
    """(w[base:base+d] . x[xb:xb+d], w[base:base+d] . y[xb:xb+d]) in the module's fixed order."""
    a0 = 0.0
    a1 = 0.0
    a2 = 0.0
    a3 = 0.0
    b0 = 0.0
    b1 = 0.0
    b2 = 0.0
    b3 = 0.0
    n4 = d // 4
    for c in range(n4):
        k = U(4 * c)
        p = base + k
        t = xb + k
        w0 = w[p]
        w1 = w[p + U(1)]
        w2 = w[p + U(2)]
        w3 = w[p + U(3)]
        a0 += w0 * x[t]
        a1 += w1 * x[t + U(1)]
        a2 += w2 * x[t + U(2)]
        a3 += w3 * x[t + U(3)]
        b0 += w0 * y[t]
        b1 += w1 * y[t + U(1)]
        b2 += w2 * y[t + U(2)]
        b3 += w3 * y[t + U(3)]
    for k in range(4 * n4, d):
        a0 += w[base + U(k)] * x[xb + U(k)]
        b0 += w[base + U(k)] * y[xb + U(k)]
    return (a0 + a1) + (a2 + a3), (b0 + b1) + (b2 + b3)


@device
def _block_sq(w, W0, lo, n):
    """sum over [lo, lo + n) of (w - W(0))^2 in the module's fixed order (a NaN propagates)."""
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    s3 = 0.0
    n4 = n // 4
    for c in range(n4):
        p = lo + U(4 * c)
        e0 = w[p] - W0[p]
        e1 = w[p + U(1)] - W0[p + U(1)]
        e2 = w[p + U(2)] - W0[p + U(2)]
        e3 = w[p + U(3)] - W0[p + U(3)]
        s0 += e0 * e0
        s1 += e1 * e1
        s2 += e2 * e2
        s3 += e3 * e3
    for k in range(4 * n4, n):
        e0 = w[lo + U(k)] - W0[lo + U(k)]
        s0 += e0 * e0
    return (s0 + s1) + (s2 + s3)


@kernel(f8(R1, F1, i8), f8(F1, F1, i8))
def ball_distance(w, W0, n_blocks):
    """max over the N blocks j of ||W_j - W(0)_j|| (the distance S_B^W bounds, eq. 28c); NaN or inf for a W that
    is not finite."""
    blk = w.size // n_blocks
    worst = 0.0
    for j in range(n_blocks):
        s = _block_sq(w, W0, U(j * blk), blk)
        if not s <= worst:  # also takes a NaN, which then stays
            worst = s
    return math.sqrt(worst)


@kernel(f8(R1, F1, F1, i8))
def receive(w, dst, W0, n_blocks):
    """A received W_j(t) in one pass: copied into ``dst`` (a row of the agent's inbox) and range-checked: returns
    ``ball_distance(w)`` (the caller keeps it only within the radius, which NaN and inf never are)."""
    blk = w.size // n_blocks
    worst = 0.0
    n4 = blk // 4
    for j in range(n_blocks):
        lo = U(j * blk)
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        s3 = 0.0
        for c in range(n4):
            p = lo + U(4 * c)
            v0 = w[p]
            v1 = w[p + U(1)]
            v2 = w[p + U(2)]
            v3 = w[p + U(3)]
            dst[p] = v0
            dst[p + U(1)] = v1
            dst[p + U(2)] = v2
            dst[p + U(3)] = v3
            e0 = v0 - W0[p]
            e1 = v1 - W0[p + U(1)]
            e2 = v2 - W0[p + U(2)]
            e3 = v3 - W0[p + U(3)]
            s0 += e0 * e0
            s1 += e1 * e1
            s2 += e2 * e2
            s3 += e3 * e3
        for k in range(4 * n4, blk):
            v0 = w[lo + U(k)]
            dst[lo + U(k)] = v0
            e0 = v0 - W0[lo + U(k)]
            s0 += e0 * e0
        s = (s0 + s1) + (s2 + s3)
        if not s <= worst:
            worst = s
    return math.sqrt(worst)


@kernel(types.Tuple((f8, f8, i8))(F1, F1, F1, F2, I1, F1, i8, F2, F2, F1, F1, F1,
                                  f8, f8, f8, f8, f8, f8, f8, f8))
def critic_step(out, acc, own, inbox, rows, weights, own_pos, x, x2, W0, sb, coef,
                r, eta, gamma, gamma_next, radius, acc_eta, far, step_bound):
    """W_i(t+1) = Proj_{S_B^W}( sum_j a_ij(t) W_j(t) - eta_{c,t} delta_i(t) grad_W Q_i(z; W_i(t)) ), into ``out``.

    ``own`` = W_i(t); the neighbours' W_j(t) are rows ``rows`` of ``inbox``; ``weights`` the a_ij(t) of the whole
    row in sorted j order, ``own_pos`` the place of i in it (``rows`` are the others, in the same order). ``coef``
    (N m) is scratch. ``acc += acc_eta * own`` on the way (W_i,out's numerator, eq. 29).

    1. td_semigradient (eq. 28a): Q_i(z) = sum_q sb_q ReLU(W_q . x_j(q)), likewise Q_i(z');
       delta = Q(z) - (1 - gamma) r - gamma_next Q(z') (gamma_next = gamma, or 0 after an episode's last step);
       grad_W Q_i(z) has row q = sb_q 1{W_q . x_j > 0} x_j: kept factored, coef_q = sb_q 1{...}.
    2. Per row: consensus_mix (eq. 28b) in row order, then the TD step - (eta (coef_q delta)) x_j.
    3. project_blocks (eq. 28c), unless a bound proves no block can be outside: a convex combination of points of
       S_B^W has every block within ``far`` (>= max over the sources of their distance from W(0); a ball is
       convex), and the TD step moves block j by at most eta |delta| ``step_bound`` (>= (mN)^-p sqrt(m) ||x_j||).
       Otherwise each block's distance is measured and the blocks outside are scaled back onto the sphere.

    Returns (delta_i(t), a bound on max_j ||W_i,j(t+1) - W(0)_j|| (exact when measured), blocks projected).
    """
    N = x.shape[0]
    d = x.shape[1]
    nq = sb.size
    m = nq // N
    xf = x.ravel()
    x2f = x2.ravel()
    q = 0.0
    q2 = 0.0
    for row in range(nq):
        pre, pre2 = _dots(own, U(row * d), xf, x2f, U((row // m) * d), d)
        if pre > 0.0:
            q += pre * sb[row]
            coef[row] = sb[row]
        else:
            coef[row] = 0.0
        if pre2 > 0.0:
            q2 += pre2 * sb[row]
    delta = q - (1.0 - gamma) * r - gamma_next * q2
    k = weights.size
    for row in range(nq):
        base = U(row * d)
        xb = U((row // m) * d)
        c = eta * (coef[row] * delta)
        for l in range(k):
            a = weights[l]
            src = own if l == own_pos else inbox[rows[l if l < own_pos else l - 1]]
            if l == 0:
                for e in range(d):
                    out[base + U(e)] = src[base + U(e)] * a
            else:
                for e in range(d):
                    out[base + U(e)] = out[base + U(e)] + src[base + U(e)] * a
        for e in range(d):
            out[base + U(e)] = out[base + U(e)] - c * xf[xb + U(e)]
            acc[base + U(e)] = acc[base + U(e)] + own[base + U(e)] * acc_eta
    bound = far + abs(eta * delta) * step_bound
    if bound <= radius * (1.0 - SLACK):
        return delta, bound, 0
    moved = 0
    worst = 0.0
    blk = m * d
    for j in range(N):
        lo = U(j * blk)
        norm = math.sqrt(_block_sq(out, W0, lo, blk))
        if norm > radius:  # W(0)_j + (W_j - W(0)_j) B / (sqrt(N) ||W_j - W(0)_j||)
            moved += 1
            f = radius / norm
            for e in range(blk):
                p = lo + U(e)
                out[p] = W0[p] + (out[p] - W0[p]) * f
            norm = radius * (1.0 + SLACK)  # on the sphere, up to rounding
        if norm > worst:
            worst = norm
    return delta, worst, moved
