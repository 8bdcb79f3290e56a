"""The specification of the distributed critic step: eqs. (28a)-(28c) written plainly, as the paper writes them.

agent/steps.py runs :class:`agent.steps.CriticStep`, the same operations on preallocated buffers;
tests/test_hotpath.py and tests/test_numerics_steps.py check it against these, bit for bit.
"""
from __future__ import annotations

import torch

from dnpg.model import networks as nw


def td_semigradient(W: torch.Tensor, xx: torch.Tensor, r: float, gamma: float,
                    init: nw.Init) -> tuple[torch.Tensor, float]:
    """g_i(t) = delta_i(t) grad_W Q_i(z; W_i(t)) with the agent's OWN reward (eq. 28a).

    delta_i = Q_i(z; W_i) - (1-gamma) r_i(z) - gamma Q_i(z'; W_i). ``xx`` (N, d, 2) stacks the
    features of z and z'. grad_W Q_i(z) has rows (mN)^-p b_r 1{W_r^T x > 0} x_block(r), so g is
    returned factored as ``coef`` (N, m) with g = coef (outer) x: one outer product, applied later.
    """
    pre = torch.bmm(W, xx)  # (N, m, 2): W_r^T x and W_r^T x'
    q, q2 = (init.sb.unsqueeze(-1) * pre.clamp_min(0.0)).sum((0, 1)).tolist()
    delta = q - (1.0 - gamma) * r - gamma * q2
    return init.sb * (pre[:, :, 0] > 0) * delta, delta


def consensus_mix(row: list[tuple[int, float]], Ws: dict[int, torch.Tensor]) -> torch.Tensor:
    """sum_{j in N_i(t)} a_ij(t) W_j(t), summed in the order of ``row`` (sorted j) (eq. 28b)."""
    (j0, a0), rest = row[0], row[1:]
    out = torch.mul(Ws[j0], a0)
    for j, a in rest:
        out.add_(Ws[j], alpha=a)
    return out


def critic_step(row: list[tuple[int, float]], Ws: dict[int, torch.Tensor], own: int, xx: torch.Tensor,
                r: float, eta: float, gamma: float, init: nw.Init) -> tuple[torch.Tensor, float]:
    """W_i(t+1) = Proj_{S_B^W}( sum_j a_ij W_j(t) - eta_{c,t} g_i(t) ) (eqs. 28b, 28c)."""
    coef, delta = td_semigradient(Ws[own], xx, r, gamma, init)
    mixed = consensus_mix(row, Ws).addcmul_(coef.unsqueeze(-1), xx[:, None, :, 0], value=-eta)
    return nw.project_blocks(mixed, init), delta
