"""The former torch exact evaluator, kept as the specification of dnpg.kernels.exact: the local policies by
dnpg.model.networks.policy (torch), the pair probabilities and the level solve by JointSolver's torch methods,
grad J by autograd through all of it; uniform J and V* written out in torch as they were."""
from __future__ import annotations

import numpy as np
import torch

from dnpg.model import networks as nw
from tests import reference as ref
from dnpg.model.exact import JointSolver
from dnpg.model.features import action_features


class TorchExactEvaluator:
    """J(theta) and grad_theta J by autograd through JointSolver's torch level solve; thetas torch (N, m, d)."""

    def __init__(self, world, feature_name: str, init: nw.Init):
        self.world = world
        self.init = init
        self.solver = JointSolver(world)
        self.Xa = torch.as_tensor(np.asarray(action_features(feature_name, world, world.states)))  # (S, N, A, d)
        self.valid = torch.from_numpy(world.valid(world.states))  # (S, N, A)
        self.b = torch.as_tensor(np.asarray(init.b))

    def local_policies(self, thetas: torch.Tensor) -> torch.Tensor:
        return torch.stack([ref.policy(thetas[i], self.Xa[:, i], self.valid[:, i], self.b[i], self.init.scale)
                            for i in range(thetas.shape[0])])

    def J_and_policies(self, thetas: torch.Tensor) -> tuple[float, torch.Tensor]:
        with torch.no_grad():
            pi = self.local_policies(thetas)
            return float(self.solver.J(self.solver.product_prob(pi))), pi

    def J_and_grad(self, thetas: torch.Tensor) -> tuple[float, torch.Tensor, torch.Tensor]:
        th = thetas.detach().clone().requires_grad_(True)
        pi = self.local_policies(th)
        J = self.solver.J(self.solver.product_prob(pi))
        (grad,) = torch.autograd.grad(J, th)
        return float(J.detach()), grad, pi.detach()


def uniform_J(world) -> float:
    solver = JointSolver(world)
    valid = torch.from_numpy(world.valid(world.states)).to(torch.float64)  # (S, N, A)
    pi = (valid / valid.sum(-1, keepdim=True)).permute(1, 0, 2)
    return float(solver.J(solver.product_prob(pi)))


def optimal_values(world) -> torch.Tensor:
    """V* by value iteration by levels, in torch (scatter_reduce amax per level)."""
    solver = JointSolver(world)
    g = world.gamma
    V = torch.zeros(solver.n_states, dtype=torch.float64)
    for L in solver.levels:
        sl = slice(L.lo, L.hi)
        slf = solver.pair_self[sl]
        q = torch.where(slf, solver.pair_rbar[sl], (1 - g) * solver.pair_rbar[sl] + g * V[solver.pair_next[sl]])
        best = torch.full((len(L.states),), -torch.inf, dtype=torch.float64)
        best = best.scatter_reduce(0, L.pos, q, reduce="amax")
        V = V.index_put((L.states,), best)
    return V


def long_double_J_and_grad(ev, thetas: np.ndarray) -> tuple[float, np.ndarray]:
    """J and grad J in numpy long double (x87: 64-bit significand) for an ExactEvaluator ``ev``: the policy
    gradient theorem written with whole arrays, softmax derivative as pi(c) sum_c' pi(c') (Qbar(c) - Qbar(c')).
    For saturated policies, where autograd's pi(c) (G(c) - sum pi G) loses every digit once 1 - pi_max < 1e-16."""
    L = np.longdouble
    sv, w, g = ev.solver, ev.world, L(ev.world.gamma)
    N, m, d = thetas.shape
    A = ev.Xa.shape[2]
    pre = np.einsum("nrd,snad->nsar", thetas.astype(L), ev.Xa.astype(L))  # (N, S, A, m)
    f = L(ev.scale) * np.einsum("nr,nsar->nsa", ev.b.astype(L), np.maximum(pre, 0))
    f = np.where(ev.valid.transpose(1, 0, 2), f, -np.inf)
    e = np.exp(f - f.max(-1, keepdims=True))
    pi = e / e.sum(-1, keepdims=True)  # (N, S, A)
    prob = np.prod([pi[i, sv.state_np, sv.action_np[:, i]] for i in range(N)], axis=0)
    S = sv.n_states
    V, dv = np.zeros(S, dtype=L), np.zeros(S, dtype=L)
    runs = [(sv.run_state[u], slice(sv.run_lo[u], sv.run_lo[u + 1])) for u in range(S)]
    for s, sl in runs:
        p, slf = prob[sl], sv.self_np[sl]
        V[s] = ((1 - g) * (p * sv.rbar_np[sl]).sum() + g * (p[~slf] * V[sv.next_np[sl][~slf]]).sum()) \
            / (1 - g * p[slf].sum())
    for s, sl in reversed(runs):
        p, slf = prob[sl], sv.self_np[sl]
        dv[s] = (dv[s] + (s == w.start_index)) / (1 - g * p[slf].sum())
        np.add.at(dv, sv.next_np[sl][~slf], g * dv[s] * p[~slf])
    Q = (1 - g) * sv.rbar_np + g * V[sv.next_np]
    grad = np.zeros((N, m, d), dtype=L)
    for i in range(N):
        wq = np.zeros((S, A), dtype=L)  # pi_i(c|s) Qbar_i(s, c)
        np.add.at(wq, (sv.state_np, sv.action_np[:, i]), prob * Q)
        coef = dv[:, None] * sum(wq * pi[i][:, c:c + 1] - pi[i] * wq[:, c:c + 1] for c in range(A))
        psi = L(ev.scale) * ev.b[i][None, None, :, None] * (pre[i] > 0)[..., None] * ev.Xa[:, i][:, :, None, :]
        grad[i] = np.einsum("sa,sard->rd", coef, psi)
    return float(V[w.start_index]), grad.astype(np.float64)
