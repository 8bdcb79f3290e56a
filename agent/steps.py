"""The agent's steps of Algorithm 1, named after the paper, each citing its equation (numbers as the paper's
LaTeX source numbers them), on the compiled kernels of :mod:`dnpg.kernels` (a fixed operation order: the same bits
on every x86-64 CPU).

The distributed critic step, eqs. (28a)-(28c), is :class:`CriticStep`: the kernel ``dnpg.kernels.critic.
critic_step`` (td_semigradient, consensus_mix and the projection fused in two passes over W_i(t), writing W_i(t+1)
into the caller's buffer: the frame that travels) and the agent's inbox of received W_j(t) (each copied in and
range-checked in one pass). Its specification -- the same steps written plainly, as the paper writes them -- is
``tests/reference.py``; ``tests/test_kernels.py`` holds the two to 1e-12 relative. The rest: W_i,out (eq. 29),
the actor's gradient estimate (eq. 30) and its projected ascent step (eq. 31), and the exploration term. The agent
core (both modes) calls exactly these. Arrays are numpy float64, C order.
"""
from __future__ import annotations

import math

import numpy as np

from dnpg.kernels import actor as ka
from dnpg.kernels import critic as kc
from dnpg.kernels.jit import entry
from dnpg.model import networks as nw


_critic_step, _ball_distance = entry(kc.critic_step), entry(kc.ball_distance)  # the hot path's calls


class CriticStep:
    """W_i(t+1) = Proj_{S_B^W}( sum_j a_ij(t) W_j(t) - eta_{c,t} g_i(t) ), g_i(t) = delta_i(t) grad_W Q_i(z; W_i(t))
    (eqs. 28a-28c) on the kernel ``dnpg.kernels.critic.critic_step``; the neighbours' W_j(t) are read in place, from
    the bytes they arrived in.

    ``dist`` bounds max_j ||W_i,j(t) - W(0)_j|| of the agent's own W_i(t): the kernel skips the projection's
    distance pass when a bound proves no block can leave the ball; the bits are the same either way.
    """

    def __init__(self, init: nw.Init):
        n, m, d = init.W0_np.shape
        self.init, self.n_blocks, self.size = init, n, n * m * d
        self.W0, self.sb, self.radius = init.W0_flat, init.sb_flat, init.radius
        self.coef = np.empty(n * m)
        self.step_bound = init.scale * math.sqrt(m)  # ||TD step of block j|| <= eta |delta| this ||x_j||
        self.none = np.zeros(1)  # an unused neighbour argument
        self.none2 = np.zeros((1, 1))
        self.pre, self.pre2 = np.empty(n * m), np.empty(n * m)  # scratch: pre-activations at z, z'
        self.dist = 0.0  # own = W(0) at the start

    def receive(self, data) -> tuple[np.ndarray, float]:
        """A received W_j(t) (its float64 bytes) as the step reads it, and its distance from W(0)."""
        w = np.frombuffer(data, "<f8")
        return w, self.distance(w)

    def distance(self, w: np.ndarray) -> float:
        """max_j ||W_j - W(0)_j|| of a received W (a read-only float64 view of ``size`` floats): the range check,
        inf or NaN when it is not finite, in one pass."""
        return _ball_distance(w, self.W0, self.n_blocks)

    def step(self, out: np.ndarray, acc: np.ndarray, own: np.ndarray, nbrs: list[np.ndarray], weights: np.ndarray,
             own_pos: int, x: np.ndarray, x2: np.ndarray, r: float, eta: float, gamma: float, gamma_next: float,
             far: float, x_max: float = math.inf) -> float:
        """One critic step of agent i into ``out``: ``own`` = W_i(t), ``nbrs`` its neighbours' W_j(t) in sorted j
        order, ``weights`` the row's a_ij(t) (i at ``own_pos``), ``x``, ``x2`` (N, d) the features of z and z',
        ``r`` its own reward r_i(z), ``far`` >= the neighbours' max_j ||W_k,j - W(0)_j||, ``x_max`` >= max_j
        ||x_j||; ``acc += eta * own`` (eq. 29's numerator). Returns delta_i(t)."""
        k = len(nbrs)
        if k == 1:  # the common rows: one or two neighbours
            nb0, nb1, nb2, rest = nbrs[0], self.none, self.none, self.none2
        elif k == 2:
            nb0, nb1, nb2, rest = nbrs[0], nbrs[1], self.none, self.none2
        else:
            none = self.none
            nb0, nb1, nb2 = nbrs[0] if k > 0 else none, nbrs[1] if k > 1 else none, nbrs[2] if k > 2 else none
            rest = np.stack(nbrs[3:]) if k > 3 else self.none2
        dist = self.dist
        delta, self.dist, _ = _critic_step(out, acc, own, nb0, nb1, nb2, rest, weights, own_pos, x, x2, self.pre,
                                           self.pre2, self.W0, self.sb, self.coef, r, eta, gamma, gamma_next,
                                           self.radius, eta, far if far > dist else dist, self.step_bound * x_max)
        return delta


def step_size(t: int, eta: float, schedule: str, gamma: float) -> float:
    """eta_{c,t}: constant, or the theorem's (1-gamma)/(24 sqrt(t+1)) times eta."""
    if schedule == "theory":
        return eta * (1.0 - gamma) / (24.0 * math.sqrt(t + 1))
    return eta


def weighted_output(acc: np.ndarray, eta_sum: float) -> np.ndarray:
    """W_i,out = sum_t eta_{c,t} W_i(t) / sum_t eta_{c,t}, t = 0..T_c-1 (eq. 29)."""
    return acc / eta_sum


def actor_gradient(i: int, theta: np.ndarray, W_out: np.ndarray, X: np.ndarray, Xa: np.ndarray, valid: np.ndarray,
                   a: np.ndarray, init: nw.Init, estimator: str) -> np.ndarray:
    """(1/|B|) sum_b Q_i,out(z_b) grad log pi_i(a_i,b | s_b) (eq. 30).

    X (B, N, d): features of z_b; Xa (B, N, A, d): every robot's features for every local action;
    valid (B, N, A); a (B, N). estimator "baseline" subtracts E_{a'~pi_i} Q_i(s, a', a_-i)
    (unbiased: E_{a_i}[grad log pi_i] = 0), "paper" uses Q_i alone, "expected" replaces the sampled a_i by the sum
    over all of agent i's actions, sum_a pi_i(a|s) (Q_i(s, a, a_-i) - V) grad log pi_i(a|s) (the expectation of
    "baseline" over a_i ~ pi_i: no sampling noise from robot i's own action).
    """
    if estimator == "expected":
        return ka.actor_gradient_expected(theta, W_out, Xa, valid, i - 1, init.sb_flat, init.b_np[i - 1], init.scale)
    return ka.actor_gradient(theta, W_out, X, Xa, valid, a, i - 1, init.sb_flat, init.b_np[i - 1], init.scale,
                             estimator == "baseline")


def actor_step(theta: np.ndarray, theta0: np.ndarray, grad: np.ndarray, eta_a: float, radius: float,
               entropy_grad: np.ndarray | None = None, tau: float = 0.0) -> np.ndarray:
    """theta_i(k+1) = Proj_{S_i,B^theta}(theta_i(k) + eta_a (grad + tau entropy_grad)) (eq. 31; tau = 0: exactly)."""
    return ka.actor_step(theta, theta0, grad, grad if entropy_grad is None else entropy_grad, tau, eta_a, radius)


# ---- exploration: an extension of the paper's actor step (tau_0 = 0: eq. (31) exactly) -------
def entropy_temperature(k: int, tau0: float, rounds: int) -> float:
    """tau_k = tau_0 max(0, 1 - k / rounds): the temperature of round k, annealed linearly to 0 at round ``rounds``
    (the entropy-regularised optimum tends to the unregularised one as tau -> 0, Mei et al. 2020)."""
    if tau0 == 0.0 or k >= rounds:
        return 0.0
    return tau0 * (1.0 - k / rounds)


def entropy_rounds(rounds: int, fraction: float) -> int:
    """K_tau = round(fraction * K), at least 1: the annealing length is a fixed fraction of the run's K = train.rounds
    rounds (a longer run anneals more slowly; the same fraction of it is left for the paper's step alone)."""
    return max(1, round(fraction * rounds))


def entropy_gradient(i: int, theta: np.ndarray, Xa: np.ndarray, valid: np.ndarray, init: nw.Init) -> np.ndarray:
    """(1/|B|) sum_b grad_theta_i H(pi_i(.|s_b)), H(pi_i(.|s)) = -sum_a pi_i(a|s) log pi_i(a|s), over the states of
    the actor's batch: the gradient of agent i's own policy entropy (the entropy bonus of Williams & Peng 1991 and
    Mnih et al. 2016), which the actor step adds with weight tau_k to its estimate of eq. (30).

    grad H = -sum_a pi_a (log pi_a + H) psi_i(s, a), from grad log pi_a = psi_i(s, a) - E_pi[psi_i] (eq.
    (25)) and sum_a pi_a grad log pi_a = 0; zero at the uniform policy. Only robot i's valid
    actions count. Xa (B, N, A, d), valid (B, N, A). Returns (m, d), the shape of theta_i.
    """
    return ka.entropy_gradient(theta, Xa, valid, i - 1, init.b_np[i - 1], init.scale)
