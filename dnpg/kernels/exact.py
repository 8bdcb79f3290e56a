"""The exact evaluator, compiled: J(pi) (eq. 1) by the level-by-level solve of the Bellman equation, grad_theta J
by the policy gradient theorem (Lemma 1, eq. 6, in its neural form, Proposition 1 of Section IV-A, eq. 24), V*
by value iteration by levels, and the consensus error of the critics.

Layouts. The solver's sparse pairs (state, joint action), P of them, in its order: level (potential) descending,
then state, then joint action (dnpg.model.exact.JointSolver). The pairs of one state are contiguous: a *run*;
``run_lo`` (S+1) are the runs' bounds, ``run_state`` (S) their states, ``state_run`` (S) the inverse map.
``pair_action`` (P, N) the local actions, ``pair_next`` (P) the next state, ``pair_rbar`` (P) the mean reward,
``pair_self`` (P) next == state. Local policies ``pi`` (N, S, A) as dnpg.kernels.actor.local_policies makes them.

Every move raises the potential, so a run only reads the values of earlier runs (its self-loop is solved in
closed form) and a forward pass over the runs in reverse order only pushes into later ones. Fixed orders: sums
over a run's pairs in pair order; the product over agents in agent order; the gradient's sum over states in
state index order, then local actions in index order; dot products of length d in dnpg.kernels.critic's
four-partial-sum order (via dnpg.kernels.actor._dot); the consensus sums as spelled out there.
The specification is tests/exact_reference.py (the former torch evaluator, autograd through the same solve);
tests/test_kernels_exact.py holds them to 1e-12 (J) and 1e-10 (grad J) relative.
"""
from __future__ import annotations

import math

import numpy as np
from numba import types, uint64 as U

from dnpg.kernels.actor import _dot
from dnpg.kernels.jit import B3, F1, F2, F3, F4, I1, I2, b1, f8, i8, kernel

B1 = types.Array(b1, 1, "C")


@kernel(F1(F3, I1, I2))
def pair_probs(pi, pair_state, pair_action):
    """pi(a|s) = prod_i pi_i(a_i|s) of the product policy at every pair (P,), the product in agent order."""
    P, N = pair_action.shape
    out = np.empty(P)
    for p in range(P):
        s = pair_state[p]
        q = pi[0, s, pair_action[p, 0]]
        for i in range(1, N):
            q = q * pi[i, s, pair_action[p, i]]
        out[p] = q
    return out


@kernel(F1(F1, I1, I1, I1, F1, B1, f8))
def values(prob, run_lo, run_state, pair_next, pair_rbar, pair_self, gamma):
    """V^pi (S,) with V = (1-g) r_pi + g P_pi V (so J = V(s_0), eq. 1), run by run in the solver's order:
    V(s) = ((1-g) sum_a p rbar + g sum_{a not self} p V(next)) / (1 - g sum_{a self} p)."""
    S = run_state.size
    V = np.zeros(S)
    for u in range(S):
        stay = 0.0
        rew = 0.0
        move = 0.0
        for p in range(run_lo[u], run_lo[u + 1]):
            pp = prob[p]
            rew += pp * pair_rbar[p]
            if pair_self[p]:
                stay += pp
            else:
                move += pp * V[pair_next[p]]
        V[run_state[u]] = ((1.0 - gamma) * rew + gamma * move) / (1.0 - gamma * stay)
    return V


@kernel(F1(I1, I1, I1, F1, B1, f8))
def optimal_values(run_lo, run_state, pair_next, pair_rbar, pair_self, gamma):
    """V* (S,) by value iteration, exact by levels: V*(s) = max over the pairs of s of rbar (the self-loop: staying
    forever) or (1-g) rbar + g V*(next) (a move, to a higher level). A max is exact: any order gives the same."""
    S = run_state.size
    V = np.zeros(S)
    for u in range(S):
        best = -math.inf
        for p in range(run_lo[u], run_lo[u + 1]):
            if pair_self[p]:
                q = pair_rbar[p]
            else:
                q = (1.0 - gamma) * pair_rbar[p] + gamma * V[pair_next[p]]
            if q > best:
                best = q
        V[run_state[u]] = best
    return V


@kernel(F1(F1, I1, I1, I1, B1, i8, f8))
def discounted_visits(prob, run_lo, run_state, pair_next, pair_self, s0, gamma):
    """d(s) = sum_t g^t P(s_t = s | s_0) (S,) (the visitation measure of eq. 5 without its 1-g), by a forward pass
    over the runs in reverse order (potential ascending): d(s) (1 - g P(s->s)) = 1[s = s0] + g (inflow from the
    other states). Inflow is pushed: into d(next) += g (d(s) p), runs in reverse order, a run's pairs in order."""
    S = run_state.size
    d = np.zeros(S)
    for u in range(S - 1, -1, -1):
        s = run_state[u]
        stay = 0.0
        for p in range(run_lo[u], run_lo[u + 1]):
            if pair_self[p]:
                stay += prob[p]
        ds = d[s] + 1.0 if s == s0 else d[s]
        ds = ds / (1.0 - gamma * stay)
        d[s] = ds
        if ds != 0.0:
            for p in range(run_lo[u], run_lo[u + 1]):
                if not pair_self[p]:
                    d[pair_next[p]] += gamma * (ds * prob[p])
    return d


@kernel(F3(F3, F4, B3, F2, f8, F3, F1, F1, F1, I1, I1, I2, I1, F1, f8))
def policy_gradient(thetas, Xa, valid, b, scale, pi, prob, V, dvis, run_lo, state_run, pair_action, pair_next,
                    pair_rbar, gamma):
    """grad_theta_i J (N, m, d) by the policy gradient theorem (eq. 6) with grad log pi_i = psi_i - E_pi_i[psi_i]
    (eq. 25), i.e. Proposition 1 (eq. 24), summed exactly over the visited states:

        grad_i J = sum_s d(s) sum_{a_i} psi_i(s, a_i) (w_i(s, a_i) - pi_i(a_i|s) sum_c w_i(s, c)),
        w_i(s, a_i) = pi_i(a_i|s) Qbar_i(s, a_i) = sum over the pairs of s with that a_i of pi(a|s) Q(s, a),

    Q(s, a) = (1-g) rbar(s, a) + g V(next) (V carries the 1-g of eq. 1, so no other factor), d = ``dvis``
    (discounted_visits), psi_i,r(s, a_i) = (mN)^-p b_r 1{theta_r . x_i(s, a_i) > 0} x_i(s, a_i) (eq. 20).
    w(c) - pi(c) sum_c' w(c') is evaluated as sum_{c' != c} (w(c) pi(c') - pi(c) w(c')) (equal since sum pi = 1):
    each term is pi(c) pi(c') (Qbar(c) - Qbar(c')) to rounding, so a near-deterministic policy keeps its digits
    (the plain form cancels to nothing once 1 - pi_max < 1e-16; autograd through the softmax does that).
    Order: states in index order, then a_i, then c', then r, in index order; w sums a state's pairs in pair order."""
    N, m, d = thetas.shape
    S, _, A, _ = Xa.shape
    g = np.zeros(N * m * d)
    w = np.empty((N, A))
    xa = Xa.ravel()
    for s in range(S):
        ds = dvis[s]
        if ds == 0.0:
            continue
        u = state_run[s]
        for i in range(N):
            for c in range(A):
                w[i, c] = 0.0
        for p in range(run_lo[u], run_lo[u + 1]):
            q = prob[p] * ((1.0 - gamma) * pair_rbar[p] + gamma * V[pair_next[p]])
            for i in range(N):
                w[i, pair_action[p, i]] += q
        for i in range(N):
            tf = thetas[i].ravel()
            for c in range(A):
                if not valid[s, i, c]:
                    continue
                coef = 0.0  # w(c) - pi(c) sum_c' w(c') as sum_{c' != c} (w(c) pi(c') - pi(c) w(c')): no cancellation
                for c2 in range(A):
                    if c2 != c and valid[s, i, c2]:
                        coef += w[i, c] * pi[i, s, c2] - pi[i, s, c] * w[i, c2]
                coef = ds * coef
                if coef == 0.0:
                    continue
                base = U(((s * N + i) * A + c) * d)
                for r in range(m):
                    if _dot(tf, U(r * d), xa, base, d) > 0.0:
                        k = coef * (scale * b[i, r])
                        row = U((i * m + r) * d)
                        for e in range(d):
                            g[row + U(e)] += k * xa[base + U(e)]
    return g.reshape((N, m, d))


@kernel(f8(F2))
def consensus_error(Ws):
    """sqrt((1/N) sum_i ||W_i - Wbar||^2), Wbar = (1/N) sum_j W_j, for Ws (N, n) (the live agents' critics).
    Wbar: a sum over j in index order per coordinate, then / N; ||.||^2 in four partial sums over the index mod 4
    (the tail into the first), (s0 + s1) + (s2 + s3); the sum over i in index order, / N, sqrt."""
    N, n = Ws.shape
    mean = np.zeros(n)
    for j in range(N):
        for e in range(n):
            mean[e] += Ws[j, e]
    for e in range(n):
        mean[e] = mean[e] / N
    wf = Ws.ravel()
    n4 = n // 4
    tot = 0.0
    for i in range(N):
        lo = U(i * n)
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        s3 = 0.0
        for c in range(n4):
            k = U(4 * c)
            e0 = wf[lo + k] - mean[k]
            e1 = wf[lo + k + U(1)] - mean[k + U(1)]
            e2 = wf[lo + k + U(2)] - mean[k + U(2)]
            e3 = wf[lo + k + U(3)] - mean[k + U(3)]
            s0 += e0 * e0
            s1 += e1 * e1
            s2 += e2 * e2
            s3 += e3 * e3
        for k in range(4 * n4, n):
            e0 = wf[lo + U(k)] - mean[U(k)]
            s0 += e0 * e0
        tot += (s0 + s1) + (s2 + s3)
    return math.sqrt(tot / N)
