"""The distributed critic step of Algorithm 1, compiled: eqs. (28a)-(28c) fused into two passes over W_i(t), the
range check of a received W_j(t) in one pass, and W_i,out's accumulator (eq. 29).

Layouts (flat float64, C order): a critic parameter W is (N, m, d) seen as n = N m d floats; row q = j m + r (d
floats) reads x_j; ``sb`` (N m) are the fixed output weights (mN)^-p b_r; ``x``, ``x2`` (N, d) the features of z
and z'. The specification is tests/reference.py (the paper's steps in torch); tests/test_kernels.py holds the two
to 1e-12 relative.

The fixed order: a sum over a row or a block is four partial sums over the index mod 4 (the last terms, when the
length is not a multiple of 4, into the first), added as (s0 + s1) + (s2 + s3); a sum over rows or blocks runs in
index order. The hot sums (the pre-activations' dot products, a block's squared distance) are written in that order
as explicit 4-lane vectors (``dnpg.kernels.lanes``: lane l is partial sum l, several rows or blocks at once as
independent chains); the rest is scalar or element-wise code. Indices are unsigned (``U``): numba then emits no
negative-index wrap-around, so LLVM sees adjacent loads as adjacent.
"""
from __future__ import annotations

import math

from numba import types, uint64 as U

from dnpg.kernels.jit import F1, F2, R1, R2, device, f8, i8, kernel
from dnpg.kernels.lanes import blocks_sq1, blocks_sq2, rows_dots1, rows_dots2, rows_dots4

SLACK = 1e-9  # relative margin of the projection's bound against rounding in the mix (about 1e-16 relative)


@kernel(f8(R1, F1, i8))
def ball_distance(w, W0, n_blocks):
    """max over the N blocks j of ||W_j - W(0)_j|| (the distance S_B^W bounds, eq. 28c); NaN or inf for a W that
    is not finite. Two blocks at a time (``lanes.blocks_sq2``: each block's sum in its own order)."""
    blk = U(w.size // n_blocks)
    worst = 0.0
    j = 0
    while j < n_blocks:
        if j + 1 < n_blocks:
            s, s2 = blocks_sq2(w, W0, U(j) * blk, blk)
            j += 2
        else:
            (s,) = blocks_sq1(w, W0, U(j) * blk, blk)
            s2 = 0.0
            j += 1
        if s != s or s2 != s2:
            return s if s != s else s2  # NaN: a NaN anywhere in W
        if s > worst:
            worst = s
        if s2 > worst:
            worst = s2
    return math.sqrt(worst)


@device
def _pre_pass(own, x, x2, pre, pre2, m, d):
    """The pre-activations W_q . x_j(q) and W_q . x'_j(q) of every row q into ``pre``, ``pre2``: block by block, four
    rows at a time (``lanes.rows_dots4``; then two, then one), each dot product in the module's fixed order."""
    xf = x.ravel()
    x2f = x2.ravel()
    dd = U(d)
    for j in range(pre.size // m):
        xb = U(j * d)
        q = j * m
        last = q + m
        while q + 4 <= last:
            rows_dots4(own, xf, x2f, pre, pre2, U(q), U(q) * dd, xb, dd)
            q += 4
        if q + 2 <= last:
            rows_dots2(own, xf, x2f, pre, pre2, U(q), U(q) * dd, xb, dd)
            q += 2
        if q < last:
            rows_dots1(own, xf, x2f, pre, pre2, U(q), U(q) * dd, xb, dd)


@device
def _td_terms(pre, pre2, sb, coef):
    """Q_i(z) = sum_q sb_q ReLU(pre_q), Q_i(z') likewise (q in order), and coef_q = sb_q 1{pre_q > 0} (eq. 28a)."""
    q = 0.0
    q2 = 0.0
    for row in range(sb.size):
        if pre[row] > 0.0:
            q += pre[row] * sb[row]
            coef[row] = sb[row]
        else:
            coef[row] = 0.0
        if pre2[row] > 0.0:
            q2 += pre2[row] * sb[row]
    return q, q2


@device
def _term(l, own_pos, own, nb0, nb1, nb2, rest):
    """The l-th term of the row (sorted j order): W_i(t) at own_pos, the neighbours' W_j(t) around it."""
    if l == own_pos:
        return own
    n = l if l < own_pos else l - 1
    if n == 0:
        return nb0
    if n == 1:
        return nb1
    if n == 2:
        return nb2
    return rest[n - 3]


@device
def _mix_pass(out, acc, own, nb0, nb1, nb2, rest, weights, own_pos, xf, coef, delta, eta, acc_eta, m, d):
    """Pass 2 (eq. 28b and the TD step), row by row: out = sum_l a_l W_l (row order) - (eta (coef_q delta)) x_j;
    acc += acc_eta own. Rows of up to 4 terms in a loop of their own each (the row length chosen once, outside the
    loop over rows, so LLVM vectorises each), longer ones term by term: the same operations in the same order
    either way."""
    k = weights.size
    s0 = _term(0, own_pos, own, nb0, nb1, nb2, rest)
    s1 = _term(1, own_pos, own, nb0, nb1, nb2, rest) if k > 1 else own
    s2 = _term(2, own_pos, own, nb0, nb1, nb2, rest) if k > 2 else own
    s3 = _term(3, own_pos, own, nb0, nb1, nb2, rest) if k > 3 else own
    a0 = weights[0]
    a1 = weights[1] if k > 1 else 0.0
    a2 = weights[2] if k > 2 else 0.0
    a3 = weights[3] if k > 3 else 0.0
    if k == 1:
        _rows1(out, s0, a0, xf, coef, delta, eta, m, d)
    elif k == 2:
        _rows2(out, s0, s1, a0, a1, xf, coef, delta, eta, m, d)
    elif k == 3:
        _rows3(out, s0, s1, s2, a0, a1, a2, xf, coef, delta, eta, m, d)
    elif k == 4:
        _rows4(out, s0, s1, s2, s3, a0, a1, a2, a3, xf, coef, delta, eta, m, d)
    else:
        for row in range(coef.size):
            base = U(row * d)
            xb = U((row // m) * d)
            c = eta * (coef[row] * delta)
            for e in range(d):
                out[base + U(e)] = s0[base + U(e)] * a0
            for l in range(1, k):
                src = _term(l, own_pos, own, nb0, nb1, nb2, rest)
                a = weights[l]
                for e in range(d):
                    out[base + U(e)] = out[base + U(e)] + src[base + U(e)] * a
            for e in range(d):
                out[base + U(e)] = out[base + U(e)] - c * xf[xb + U(e)]
    for p in range(out.size):
        acc[U(p)] = acc[U(p)] + own[U(p)] * acc_eta


@device
def _rows1(out, s0, a0, xf, coef, delta, eta, m, d):
    for row in range(coef.size):
        base = U(row * d)
        xb = U((row // m) * d)
        c = eta * (coef[row] * delta)
        for e in range(d):
            p = base + U(e)
            out[p] = s0[p] * a0 - c * xf[xb + U(e)]


@device
def _rows2(out, s0, s1, a0, a1, xf, coef, delta, eta, m, d):
    for row in range(coef.size):
        base = U(row * d)
        xb = U((row // m) * d)
        c = eta * (coef[row] * delta)
        for e in range(d):
            p = base + U(e)
            out[p] = (s0[p] * a0 + s1[p] * a1) - c * xf[xb + U(e)]


@device
def _rows3(out, s0, s1, s2, a0, a1, a2, xf, coef, delta, eta, m, d):
    for row in range(coef.size):
        base = U(row * d)
        xb = U((row // m) * d)
        c = eta * (coef[row] * delta)
        for e in range(d):
            p = base + U(e)
            out[p] = ((s0[p] * a0 + s1[p] * a1) + s2[p] * a2) - c * xf[xb + U(e)]


@device
def _rows4(out, s0, s1, s2, s3, a0, a1, a2, a3, xf, coef, delta, eta, m, d):
    for row in range(coef.size):
        base = U(row * d)
        xb = U((row // m) * d)
        c = eta * (coef[row] * delta)
        for e in range(d):
            p = base + U(e)
            out[p] = (((s0[p] * a0 + s1[p] * a1) + s2[p] * a2) + s3[p] * a3) - c * xf[xb + U(e)]


@kernel(types.Tuple((f8, f8, i8))(F1, F1, R1, R1, R1, R1, R2, F1, i8, F2, F2, F1, F1, F1, F1, F1,
                                  f8, f8, f8, f8, f8, f8, f8, f8))
def critic_step(out, acc, own, nb0, nb1, nb2, rest, weights, own_pos, x, x2, pre, pre2, W0, sb, coef,
                r, eta, gamma, gamma_next, radius, acc_eta, far, step_bound):
    """W_i(t+1) = Proj_{S_B^W}( sum_j a_ij(t) W_j(t) - eta_{c,t} delta_i(t) grad_W Q_i(z; W_i(t)) ), into ``out``.

    ``own`` = W_i(t); the neighbours' W_j(t) in sorted j order are ``nb0``, ``nb1``, ``nb2`` and then the rows of
    ``rest`` (read in place: the received messages' bytes); ``weights`` the a_ij(t) of the whole row in sorted j
    order, ``own_pos`` the place of i in it. ``coef`` (N m) is scratch. ``acc += acc_eta * own`` on the way
    (W_i,out's numerator, eq. 29). ``pre``, ``pre2`` (N m) are scratch for the pre-activations at z, z'.

    1. td_semigradient (eq. 28a): Q_i(z) = sum_q sb_q ReLU(W_q . x_j(q)) (q in order), likewise Q_i(z');
       delta = Q(z) - (1 - gamma) r - gamma_next Q(z') (gamma_next = gamma, or 0 after an episode's last step);
       grad_W Q_i(z) has row q = sb_q 1{W_q . x_j > 0} x_j: kept factored, coef_q = sb_q 1{...}.
    2. Per row: consensus_mix (eq. 28b) in row order, (a_0 W_0 + a_1 W_1) + a_2 W_2 ..., then the TD step
       - (eta (coef_q delta)) x_j.
    3. project_blocks (eq. 28c), unless a bound proves no block can be outside: a convex combination of points of
       S_B^W has every block within ``far`` (>= max over the sources of their distance from W(0); a ball is
       convex), and the TD step moves block j by at most eta |delta| ``step_bound`` (>= (mN)^-p sqrt(m) ||x_j||).
       Otherwise each block's distance is measured and the blocks outside are scaled back onto the sphere.

    Returns (delta_i(t), a bound on max_j ||W_i,j(t+1) - W(0)_j|| (exact when measured), blocks projected).
    """
    N = x.shape[0]
    d = x.shape[1]
    m = sb.size // N
    _pre_pass(own, x, x2, pre, pre2, m, d)
    q, q2 = _td_terms(pre, pre2, sb, coef)
    delta = q - (1.0 - gamma) * r - gamma_next * q2
    _mix_pass(out, acc, own, nb0, nb1, nb2, rest, weights, own_pos, x.ravel(), coef, delta, eta, acc_eta, m, d)
    bound = far + abs(eta * delta) * step_bound
    if bound <= radius * (1.0 - SLACK):
        return delta, bound, 0
    moved = 0
    worst = 0.0
    blk = m * d
    for j in range(N):
        lo = U(j * blk)
        norm = math.sqrt(blocks_sq1(out, W0, lo, U(blk))[0])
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
