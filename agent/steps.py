"""The agent's steps of Algorithm 1, named after the paper, each citing its equation (numbers as the paper's
LaTeX source numbers them).

The distributed critic step, eqs. (28a)-(28c), is :class:`CriticStep`: td_semigradient, consensus_mix and the
projection on preallocated buffers (the hot path). Its specification -- the same three steps written plainly, as
the paper writes them -- is ``tests/reference.py``, and ``tests/test_hotpath.py`` holds the two to the same bits.
The rest are pure functions of torch float64 tensors: W_i,out (eq. 29), the actor's gradient estimate (eq. 30)
and its projected ascent step (eq. 31). The agent core (both modes) calls exactly these.
"""
from __future__ import annotations

import math

import torch

from dnpg.model import networks as nw


class CriticStep:
    """W_i(t+1) = Proj_{S_B^W}( sum_j a_ij(t) W_j(t) - eta_{c,t} g_i(t) ), g_i(t) = delta_i(t) grad_W Q_i(z; W_i(t))
    (eqs. 28a-28c), on preallocated buffers: the torch operations of the reference (tests/reference.py) on the same
    layouts in the same order -- so bitwise the same W_i(t+1) and delta_i -- without the allocations and Python
    overhead of the hot loop.

    ``step`` returns W_i(t+1) in one of two alternating mix buffers (never the one holding ``own``), or a new
    tensor when a block had to be projected; the caller keeps it until the next step.

    The projection test is skipped when a bound proves it unnecessary: every block of a convex combination of
    points of S_B^W is within max_k ||W_k,j - W(0)_j|| of W(0)_j (a ball is convex), and the TD step moves block j
    by eta |delta| (mN)^-p sqrt(#active rows) ||x_j|| <= eta |delta| (mN)^-p sqrt(m) max_j ||x_j||. ``dist`` is
    such a bound for ``own`` (exact after each test); the result is the same bits either way.
    """

    SLACK = 1e-9  # relative margin of the bound against rounding in the mix (about 1e-16 relative)

    def __init__(self, init: nw.Init):
        n, m, d = init.W0.shape
        e = lambda *shape, dtype=torch.float64: torch.empty(shape, dtype=dtype)  # noqa: E731
        self.init, self.sb3, self.radius = init, init.sb.unsqueeze(-1), init.radius
        self.pre, self.relu, self.q = e(n, m, 2), e(n, m, 2), e(2)
        self.mask, self.coef = e(n, m, dtype=torch.bool), e(n, m)
        self.pre0, self.coef3 = self.pre[:, :, 0], self.coef.unsqueeze(-1)  # fixed views of the buffers
        self.mix = (e(n, m, d), e(n, m, d))
        self.diff, self.sq, self.norm2 = e(n, m, d), e(n, m, d), e(n)
        self.step_bound = init.scale * math.sqrt(m)  # ||TD step of block j|| <= eta |delta| this ||x_j||
        self.dist = 0.0  # bound on max_j ||own_j - W(0)_j|| (own = W(0) at the start)
        self.tests = 0  # projection tests made (the rest were skipped by the bound)

    def step(self, row: list[tuple[int, float]], Ws: list[torch.Tensor], own: torch.Tensor, xx: torch.Tensor,
             x0: torch.Tensor, r: float, eta: float, gamma: float, far: float = math.inf,
             x_max: float = math.inf, gamma_next: float | None = None) -> tuple[torch.Tensor, float]:
        """One critic step of agent i: ``row`` its (j, a_ij(t)) in sorted j order, ``Ws`` the W_j(t) in ``row`` order
        (``own`` = W_i(t) among them), ``xx`` (N, d, 2) the features of z and z', ``x0`` = ``xx[:, None, :, 0]``,
        ``r`` its own reward r_i(z), ``far`` >= the neighbours' max_j ||W_k,j - W(0)_j|| and ``x_max`` >=
        max_j ||x_j|| (their defaults always run the projection test); ``gamma_next`` the weight of the bootstrap term
        Q_i(z') (default ``gamma``; 0.0 for an episode's last transition: its TD target is (1-gamma) r_i(z) alone).
        Returns (W_i(t+1), delta_i(t))."""
        # td_semigradient (eq. 28a): delta_i = Q_i(z) - (1-gamma) r_i(z) - gamma Q_i(z'), g_i = coef (outer) x
        pre = torch.bmm(own, xx, out=self.pre)
        relu = torch.clamp_min(pre, 0.0, out=self.relu).mul_(self.sb3)
        q, q2 = torch.sum(relu, (0, 1), out=self.q).tolist()
        delta = q - (1.0 - gamma) * r - (gamma if gamma_next is None else gamma_next) * q2
        torch.mul(self.init.sb, torch.gt(self.pre0, 0, out=self.mask), out=self.coef).mul_(delta)
        # consensus_mix (eq. 28b), in row order, then the TD step -eta_{c,t} g_i(t)
        out = self.mix[1] if own is self.mix[0] else self.mix[0]
        torch.mul(Ws[0], row[0][1], out=out)
        for k in range(1, len(row)):
            out.add_(Ws[k], alpha=row[k][1])
        out.addcmul_(self.coef3, x0, value=-eta)  # coef3 is coef (N, m) as (N, m, 1)
        bound = max(self.dist, far) + abs(eta * delta) * self.step_bound * x_max
        if bound <= self.radius * (1.0 - self.SLACK):
            self.dist = bound
            return out, delta
        # the projection (eq. 28c): max over blocks of the squared distance decides (sqrt is monotone, correctly rounded)
        self.tests += 1
        diff = torch.sub(out, self.init.W0, out=self.diff)
        norm2 = torch.sum(torch.square(diff, out=self.sq), (1, 2), out=self.norm2)
        dist = math.sqrt(norm2.max().item())
        if dist <= self.radius:
            self.dist = dist
            return out, delta
        self.dist = self.radius * (1.0 + self.SLACK)  # projected blocks sit on the sphere, up to rounding
        return nw.project_blocks(out, self.init), delta


def step_size(t: int, eta: float, schedule: str, gamma: float) -> float:
    """eta_{c,t}: constant, or the theorem's (1-gamma)/(24 sqrt(t+1)) times eta."""
    if schedule == "theory":
        return eta * (1.0 - gamma) / (24.0 * (t + 1) ** 0.5)
    return eta


def weighted_output(acc: torch.Tensor, eta_sum: float) -> torch.Tensor:
    """W_i,out = sum_t eta_{c,t} W_i(t) / sum_t eta_{c,t}, t = 0..T_c-1 (eq. 29)."""
    return acc / eta_sum


def actor_gradient(i: int, theta: torch.Tensor, W_out: torch.Tensor, X: torch.Tensor, Xa: torch.Tensor,
                   valid: torch.Tensor, a: torch.Tensor, init: nw.Init, estimator: str) -> torch.Tensor:
    """(1/|B|) sum_b Q_i,out(z_b) grad log pi_i(a_i,b | s_b) (eq. 30).

    X (B, N, d): features of z_b; Xa (B, N, A, d): every robot's features for every local action;
    valid (B, N, A); a (B, N). estimator "baseline" subtracts E_{a'~pi_i} Q_i(s, a', a_-i)
    (unbiased: E_{a_i}[grad log pi_i] = 0), "paper" uses Q_i alone.
    """
    k = i - 1
    b_i = init.b[k]
    q = nw.critic_q(W_out, X, init)  # (B,)
    if estimator == "baseline":
        A = Xa.shape[2]
        Xc = X[:, None].repeat(1, A, 1, 1)  # (B, A, N, d) with robot i's action replaced by a'
        Xc[:, :, k] = Xa[:, k]
        qa = nw.critic_q(W_out, Xc, init)  # (B, A)
        pi = nw.policy(theta, Xa[:, k], valid[:, k], b_i, init.scale)
        q = q - (pi * qa).sum(-1)
    glp = nw.grad_log_pi(theta, Xa[:, k], valid[:, k], a[:, k], b_i, init.scale)  # (B, m, d)
    return torch.einsum("b,brd->rd", q, glp) / X.shape[0]


def actor_step(theta: torch.Tensor, theta0: torch.Tensor, grad: torch.Tensor, eta_a: float,
               radius: float) -> torch.Tensor:
    """theta_i(k+1) = Proj_{S_i,B^theta}(theta_i(k) + eta_a grad) (eq. 31)."""
    return nw.project_ball(theta + eta_a * grad, theta0, radius)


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


def entropy_gradient(theta: torch.Tensor, Xa: torch.Tensor, valid: torch.Tensor, b_i: torch.Tensor,
                     scale: float) -> torch.Tensor:
    """(1/|B|) sum_b grad_theta_i H(pi_i(.|s_b)), H(pi_i(.|s)) = -sum_a pi_i(a|s) log pi_i(a|s), over the states of
    the actor's batch: the gradient of agent i's own policy entropy (the entropy bonus of Williams & Peng 1991 and
    Mnih et al. 2016), which the actor step adds with weight tau_k to its estimate of eq. (30).

    grad H = -sum_a pi_a (log pi_a + H) psi_i(s, a), from grad log pi_a = psi_i(s, a) - E_pi[psi_i] (eq.
    (25)) and sum_a pi_a grad log pi_a = 0; zero at the uniform policy. Only robot i's valid
    actions count. Xa (B, A, d): robot i's features x_i(s_b, a') for every local action a'; valid (B, A).
    Returns (m, d), the shape of theta_i.
    """
    lp = nw.masked_log_softmax(nw.actor_logits(theta, Xa, b_i, scale), valid)  # -inf on invalid actions (eq. 19)
    pi, logp = lp.exp(), lp.masked_fill(~valid, 0.0)  # pi exactly 0 there, as nw.policy; logp 0 (0 log 0 = 0)
    H = -(pi * logp).sum(-1, keepdim=True)
    w = -pi * (logp + H)  # (B, A): d H / d f_a, 0 on invalid actions
    return torch.einsum("ba,bard->rd", w, nw.psi(theta, Xa, b_i, scale)) / Xa.shape[0]
