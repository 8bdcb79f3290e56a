"""The specification of the agent's steps in torch: the critic step, eqs. (28a)-(28c), and the actor's, eqs. (29)-(31),
written plainly, as the paper writes them.

agent/steps.py runs them as the compiled kernels of dnpg.kernels (a fixed operation order of its own: the same bits on
every CPU); tests/test_kernels.py holds the kernels to these to 1e-12 relative, on random cases and over whole runs.
"""
from __future__ import annotations

import torch

from dnpg.model import networks as nw

DTYPE = torch.float64


# ---- the networks of Section IV-A in torch: the specification of dnpg.kernels.critic / actor -------------------
# ---- critic ---------------------------------------------------------------------------------
def critic_preact(W: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """W_{i,r}^T x_{block(r)}: W (N, m, d), X (..., N, d) -> (..., N, m)."""
    if X.dim() == 2:  # one z: a batched mat-vec is the cheapest kernel
        return torch.bmm(W, X.unsqueeze(-1)).squeeze(-1)
    return torch.einsum("jrd,...jd->...jr", W, X)


def critic_q(W: torch.Tensor, X: torch.Tensor, init: nw.Init) -> torch.Tensor:
    """Q_i(z; W_i) = (mN)^-p sum_r b_r ReLU(W_{i,r}^T x_{block(r)})  (eq. 17)."""
    pre = critic_preact(W, X)
    return (init.sb * pre.clamp_min(0.0)).sum((-1, -2))


def critic_grad(W: torch.Tensor, x: torch.Tensor, init: nw.Init) -> tuple[torch.Tensor, torch.Tensor]:
    """(Q_i(z; W), grad_W Q_i(z; W)) for one z: x (N, d). grad row r = (mN)^-p b_r 1{W_r^T x > 0} x."""
    pre = critic_preact(W, x)
    coef = init.sb * (pre > 0)
    return (coef * pre).sum(), coef.unsqueeze(-1) * x.unsqueeze(1)


def project_blocks(W: torch.Tensor, init: nw.Init) -> torch.Tensor:
    """Proj onto S_B^W: every block j within B/sqrt(N) (L2) of its init (eq. 28c)."""
    diff = W - init.W0
    norm = diff.square().sum((1, 2)).sqrt()
    outside = norm > init.radius
    if not bool(outside.any()):
        return W
    factor = torch.where(outside, init.radius / norm, 1.0)
    return torch.where(outside[:, None, None], init.W0 + diff * factor[:, None, None], W)  # inside blocks: W bitwise


# ---- actor ----------------------------------------------------------------------------------
def actor_logits(theta: torch.Tensor, Xa: torch.Tensor, b_i: torch.Tensor, scale: float) -> torch.Tensor:
    """f_i(s, a'; theta_i) for every a': Xa (..., A, d) -> (..., A)  (eq. 18)."""
    pre = torch.einsum("rd,...ad->...ar", theta, Xa)
    return scale * (b_i * pre.clamp_min(0.0)).sum(-1)


def masked_log_softmax(f: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """log pi_i(a'|s): softmax of f over the valid local actions only (eq. 19)."""
    return torch.log_softmax(f.masked_fill(~valid, -torch.inf), dim=-1).masked_fill(~valid, -torch.inf)


def policy(theta: torch.Tensor, Xa: torch.Tensor, valid: torch.Tensor, b_i: torch.Tensor,
           scale: float) -> torch.Tensor:
    """pi_i(.|s): (..., A) probabilities, exactly 0 on invalid actions."""
    return masked_log_softmax(actor_logits(theta, Xa, b_i, scale), valid).exp()


def psi(theta: torch.Tensor, Xa: torch.Tensor, b_i: torch.Tensor, scale: float) -> torch.Tensor:
    """psi_{i,r}(s, a') = (mN)^-p b_r 1{theta_r^T x > 0} x: (..., A, d) -> (..., A, m, d) (eq. 20)."""
    pre = torch.einsum("rd,...ad->...ar", theta, Xa)
    return (scale * b_i * (pre > 0))[..., None] * Xa[..., None, :]


def grad_log_pi(theta: torch.Tensor, Xa: torch.Tensor, valid: torch.Tensor, a: torch.Tensor,
                b_i: torch.Tensor, scale: float) -> torch.Tensor:
    """grad log pi_i(a|s) = psi_i(s, a) - E_{a'~pi_i}[psi_i(s, a')] (eq. 25): (B, m, d)."""
    ps = psi(theta, Xa, b_i, scale)  # (B, A, m, d)
    pi = policy(theta, Xa, valid, b_i, scale)  # (B, A)
    taken = ps[torch.arange(ps.shape[0]), a]
    return taken - torch.einsum("ba,bard->brd", pi, ps)


def project_ball(theta: torch.Tensor, theta0: torch.Tensor, radius: float) -> torch.Tensor:
    """Proj onto S_{i,B}^theta = {||theta_i - theta_i(0)|| <= B/sqrt(N)} (eq. 31)."""
    diff = theta - theta0
    norm = float(diff.norm())
    return theta0 + diff * (radius / norm) if norm > radius else theta.clone()




def td_semigradient(W: torch.Tensor, xx: torch.Tensor, r: float, gamma: float,
                    init: nw.Init, gamma_next: float | None = None) -> tuple[torch.Tensor, float]:
    """g_i(t) = delta_i(t) grad_W Q_i(z; W_i(t)) with the agent's OWN reward (eq. 28a).

    delta_i = Q_i(z; W_i) - (1-gamma) r_i(z) - gamma Q_i(z'; W_i) (``gamma_next`` replaces the gamma of the
    bootstrap term: 0 after an episode's last transition). ``xx`` (N, d, 2) stacks the
    features of z and z'. grad_W Q_i(z) has rows (mN)^-p b_r 1{W_r^T x > 0} x_block(r), so g is
    returned factored as ``coef`` (N, m) with g = coef (outer) x: one outer product, applied later.
    """
    pre = torch.bmm(W, xx)  # (N, m, 2): W_r^T x and W_r^T x'
    q, q2 = (init.sb.unsqueeze(-1) * pre.clamp_min(0.0)).sum((0, 1)).tolist()
    delta = q - (1.0 - gamma) * r - (gamma if gamma_next is None else gamma_next) * q2
    return init.sb * (pre[:, :, 0] > 0) * delta, delta


def consensus_mix(row: list[tuple[int, float]], Ws: dict[int, torch.Tensor]) -> torch.Tensor:
    """sum_{j in N_i(t)} a_ij(t) W_j(t), summed in the order of ``row`` (sorted j) (eq. 28b)."""
    (j0, a0), rest = row[0], row[1:]
    out = torch.mul(Ws[j0], a0)
    for j, a in rest:
        out.add_(Ws[j], alpha=a)
    return out


def critic_step(row: list[tuple[int, float]], Ws: dict[int, torch.Tensor], own: int, xx: torch.Tensor,
                r: float, eta: float, gamma: float, init: nw.Init,
                gamma_next: float | None = None) -> tuple[torch.Tensor, float]:
    """W_i(t+1) = Proj_{S_B^W}( sum_j a_ij W_j(t) - eta_{c,t} g_i(t) ) (eqs. 28b, 28c)."""
    coef, delta = td_semigradient(Ws[own], xx, r, gamma, init, gamma_next)
    mixed = consensus_mix(row, Ws).addcmul_(coef.unsqueeze(-1), xx[:, None, :, 0], value=-eta)
    return project_blocks(mixed, init), delta


# ---- the actor's steps, eqs. (29)-(31), and the exploration term: the specification of dnpg.kernels.actor -----
def weighted_output(acc: torch.Tensor, eta_sum: float) -> torch.Tensor:
    """W_i,out = sum_t eta_{c,t} W_i(t) / sum_t eta_{c,t}, t = 0..T_c-1 (eq. 29)."""
    return acc / eta_sum


def actor_gradient(i: int, theta: torch.Tensor, W_out: torch.Tensor, X: torch.Tensor, Xa: torch.Tensor,
                   valid: torch.Tensor, a: torch.Tensor, init: nw.Init, estimator: str) -> torch.Tensor:
    """(1/|B|) sum_b Q_i,out(z_b) grad log pi_i(a_i,b | s_b) (eq. 30); "baseline" subtracts
    E_{a'~pi_i} Q_i(s, a', a_-i). X (B, N, d), Xa (B, N, A, d), valid (B, N, A), a (B, N)."""
    k = i - 1
    b_i = init.b[k]
    q = critic_q(W_out, X, init)  # (B,)
    if estimator == "baseline":
        A = Xa.shape[2]
        Xc = X[:, None].repeat(1, A, 1, 1)  # (B, A, N, d) with robot i's action replaced by a'
        Xc[:, :, k] = Xa[:, k]
        qa = critic_q(W_out, Xc, init)  # (B, A)
        pi = policy(theta, Xa[:, k], valid[:, k], b_i, init.scale)
        q = q - (pi * qa).sum(-1)
    glp = grad_log_pi(theta, Xa[:, k], valid[:, k], a[:, k], b_i, init.scale)  # (B, m, d)
    return torch.einsum("b,brd->rd", q, glp) / X.shape[0]


def actor_step(theta: torch.Tensor, theta0: torch.Tensor, grad: torch.Tensor, eta_a: float,
               radius: float) -> torch.Tensor:
    """theta_i(k+1) = Proj_{S_i,B^theta}(theta_i(k) + eta_a grad) (eq. 31)."""
    return project_ball(theta + eta_a * grad, theta0, radius)


def entropy_gradient(theta: torch.Tensor, Xa: torch.Tensor, valid: torch.Tensor, b_i: torch.Tensor,
                     scale: float) -> torch.Tensor:
    """(1/|B|) sum_b grad_theta_i H(pi_i(.|s_b)) = -(1/|B|) sum_b sum_a pi_a (log pi_a + H) psi_i(s_b, a).
    Xa (B, A, d): robot i's features for every local action; valid (B, A)."""
    lp = masked_log_softmax(actor_logits(theta, Xa, b_i, scale), valid)
    pi, logp = lp.exp(), lp.masked_fill(~valid, 0.0)
    H = -(pi * logp).sum(-1, keepdim=True)
    w = -pi * (logp + H)
    return torch.einsum("ba,bard->rd", w, psi(theta, Xa, b_i, scale)) / Xa.shape[0]
