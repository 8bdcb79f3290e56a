"""The two-layer ReLU critic and actor of Section IV-A, and their projections. float64 torch.

Shapes: a critic parameter W_i is (N, m, d) — block j (rows (j-1)m+1..jm of the paper) reads
x_j. An actor parameter theta_i is (m, d). Signs b are (N, m), b[i-1] are actor i's signs.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np
import torch

from dnpg.kernels import critic as critic_kernels
from dnpg.kernels.mathlib import power

DTYPE = torch.float64


@dataclass(frozen=True)
class Init:
    """Shared initialisation: fixed signs b_r ~ Unif{-1,+1} and W'(0)_r ~ N(0, I_d/d)."""

    b: torch.Tensor  # (N, m)
    W0: torch.Tensor  # (N, m, d)
    scale: float  # (mN)^-p
    radius: float  # B / sqrt(N)
    sb: torch.Tensor  # (N, m) (mN)^-p b_r: the critic's fixed output weights

    def __post_init__(self) -> None:
        # the same memory as numpy arrays, in the kernels' layouts (dnpg.kernels): W(0) flat, sb flat, b (N, m)
        object.__setattr__(self, "W0_flat", self.W0.numpy().reshape(-1))
        object.__setattr__(self, "sb_flat", np.ascontiguousarray(self.sb.numpy()).reshape(-1))
        object.__setattr__(self, "b_np", np.ascontiguousarray(self.b.numpy()))

    @property
    def n_agents(self) -> int:
        return self.W0.shape[0]

    def theta0(self, i: int) -> torch.Tensor:
        """theta_i(0) = block i of W'(0) (agents 1..N)."""
        return self.W0[i - 1].clone()


def shared_init(n: int, m: int, d: int, p: float, B: float, rng: np.random.Generator) -> Init:
    """Algorithm 1, Initialization: W_i(0) = W'(0), theta_j(0) = block j of W'(0)."""
    b = rng.choice(np.array([-1.0, 1.0]), size=(n, m))
    W0 = rng.standard_normal((n, m, d)) / np.sqrt(d)
    scale = power(float(m * n), -p)  # (mN)^-p with dnpg's own exp and log: the same bits on every CPU
    return Init(b=torch.from_numpy(b), W0=torch.from_numpy(W0), scale=scale, radius=float(B / np.sqrt(n)),
                sb=scale * torch.from_numpy(b))


# ---- critic ---------------------------------------------------------------------------------
def critic_preact(W: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """W_{i,r}^T x_{block(r)}: W (N, m, d), X (..., N, d) -> (..., N, m)."""
    if X.dim() == 2:  # one z: a batched mat-vec is the cheapest kernel
        return torch.bmm(W, X.unsqueeze(-1)).squeeze(-1)
    return torch.einsum("jrd,...jd->...jr", W, X)


def critic_q(W: torch.Tensor, X: torch.Tensor, init: Init) -> torch.Tensor:
    """Q_i(z; W_i) = (mN)^-p sum_r b_r ReLU(W_{i,r}^T x_{block(r)})  (eq. 17)."""
    pre = critic_preact(W, X)
    return (init.sb * pre.clamp_min(0.0)).sum((-1, -2))


def critic_grad(W: torch.Tensor, x: torch.Tensor, init: Init) -> tuple[torch.Tensor, torch.Tensor]:
    """(Q_i(z; W), grad_W Q_i(z; W)) for one z: x (N, d). grad row r = (mN)^-p b_r 1{W_r^T x > 0} x."""
    pre = critic_preact(W, x)
    coef = init.sb * (pre > 0)
    return (coef * pre).sum(), coef.unsqueeze(-1) * x.unsqueeze(1)


def project_blocks(W: torch.Tensor, init: Init) -> torch.Tensor:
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


# ---- the projection sets as seen by a receiver: distance of a flat float64 W from W(0) -----------
def ball_distance(data, init: Init) -> float:
    """max over blocks j of ||W_j - W(0)_j|| for a W's float64 bytes (inf or NaN for non-finite values)."""
    return critic_kernels.ball_distance(np.frombuffer(data, "<f8"), init.W0_flat, init.n_agents)


def in_critic_ball(data, init: Init) -> bool:
    """Every block of W within B/sqrt(N) of W(0), as the projection S_B^W leaves it (1e-9 relative slack)."""
    return ball_distance(data, init) <= init.radius * (1 + 1e-9)


def digest(x) -> str:
    """sha256 of a tensor's or an array's float64 bytes (C order)."""
    arr = x.detach().numpy() if isinstance(x, torch.Tensor) else x
    return hashlib.sha256(np.ascontiguousarray(arr, dtype="<f8").tobytes()).hexdigest()
