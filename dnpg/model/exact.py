"""Exact evaluation of J(pi) and grad J, and value iteration for J* (worlds small enough to enumerate).

J(pi) = (1-gamma) E[sum_t gamma^t rbar_t] (eq. 1). The joint
state graph of a path network is acyclic up to self-loops (every move raises the potential),
so the Bellman equation V = (1-g) r_pi + g P_pi V is solved exactly level by level, from the
highest potential down, over the sparse list of valid (state, joint action) pairs — no dense
matrix, no iteration. grad J comes from autograd through that solve (checked against finite
differences in the tests).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dnpg.model import networks as nw
from dnpg.model.features import action_features
from dnpg.model.world import PathNetwork


@dataclass(frozen=True)
class _Level:
    lo: int  # pair slice [lo, hi) of this level
    hi: int
    states: torch.Tensor  # (L,) state indices
    pos: torch.Tensor  # (hi-lo,) position of each pair's state in ``states``


class JointSolver:
    """Sparse level-by-level policy evaluation over the valid (s, a) pairs of a world."""

    def __init__(self, world: PathNetwork):
        self.world = world
        t = world.tables
        s_idx, a_idx = np.nonzero(t.valid)
        lvl = t.potential[s_idx]
        order = np.lexsort((a_idx, s_idx, -lvl))  # level descending, then state, then action
        s_idx, a_idx = s_idx[order], a_idx[order]
        self.pair_state = torch.from_numpy(s_idx)
        self.pair_action = torch.from_numpy(world.joint_actions[a_idx])  # (P, N) local actions
        self.pair_next = torch.from_numpy(t.next[s_idx, a_idx])
        self.pair_rbar = torch.from_numpy(t.rbar[s_idx, a_idx])
        self.pair_self = self.pair_next == self.pair_state
        self.n_states = world.n_states
        self.levels: list[_Level] = []
        lv = t.potential[s_idx]
        bounds = np.flatnonzero(np.diff(lv)) + 1
        for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, len(lv)]):
            st, pos = np.unique(s_idx[lo:hi], return_inverse=True)
            self.levels.append(_Level(int(lo), int(hi), torch.from_numpy(st), torch.from_numpy(pos)))

    @property
    def n_pairs(self) -> int:
        return len(self.pair_state)

    def values(self, prob: torch.Tensor) -> torch.Tensor:
        """V^pi (S,) from pair probabilities pi(a|s) (P,): exact, differentiable."""
        g = self.world.gamma
        V = torch.zeros(self.n_states, dtype=prob.dtype)
        for L in self.levels:
            p = prob[L.lo:L.hi]
            slf = self.pair_self[L.lo:L.hi]
            n = len(L.states)
            stay = torch.zeros(n, dtype=p.dtype).index_add(0, L.pos, p * slf)
            rew = torch.zeros(n, dtype=p.dtype).index_add(0, L.pos, p * self.pair_rbar[L.lo:L.hi])
            vn = torch.where(slf, 0.0, V[self.pair_next[L.lo:L.hi]])
            move = torch.zeros(n, dtype=p.dtype).index_add(0, L.pos, p * vn)
            V = V.index_put((L.states,), ((1 - g) * rew + g * move) / (1 - g * stay))
        return V

    def J(self, prob: torch.Tensor) -> torch.Tensor:
        return self.values(prob)[self.world.start_index]

    def product_prob(self, pi: torch.Tensor) -> torch.Tensor:
        """Pair probabilities of the product policy: pi (N, S, A) local policies -> (P,)."""
        prob = None
        for i in range(pi.shape[0]):
            pi_i = pi[i][self.pair_state, self.pair_action[:, i]]
            prob = pi_i if prob is None else prob * pi_i
        return prob

    def segment_softmax(self, logits: torch.Tensor) -> torch.Tensor:
        """Per-state softmax over that state's valid joint actions (tabular baseline)."""
        mx = torch.full((self.n_states,), -torch.inf, dtype=logits.dtype)
        mx = mx.scatter_reduce(0, self.pair_state, logits.detach(), reduce="amax")
        e = (logits - mx[self.pair_state]).exp()
        z = torch.zeros(self.n_states, dtype=logits.dtype).index_add(0, self.pair_state, e)
        return e / z[self.pair_state]

    def optimal_values(self) -> torch.Tensor:
        """V* by value iteration, exact by levels: V(s) = max(best move, value of staying forever).

        Staying (the all-stay joint action, the only self-loop) forever is worth rbar_stay; any
        other action a is worth (1-g) rbar(s,a) + g V*(s') with s' at a higher level.
        """
        g = self.world.gamma
        V = torch.zeros(self.n_states, dtype=nw.DTYPE)
        for L in self.levels:
            sl = slice(L.lo, L.hi)
            slf = self.pair_self[sl]
            q = torch.where(slf, self.pair_rbar[sl], (1 - g) * self.pair_rbar[sl] + g * V[self.pair_next[sl]])
            best = torch.full((len(L.states),), -torch.inf, dtype=nw.DTYPE)
            best = best.scatter_reduce(0, L.pos, q, reduce="amax")
            V = V.index_put((L.states,), best)
        return V


class ExactEvaluator:
    """J(theta) and grad_theta J for the neural product policy pi_theta on an enumerable world."""

    def __init__(self, world: PathNetwork, feature_name: str, init: nw.Init):
        self.world = world
        self.init = init
        self.solver = JointSolver(world)
        self.Xa = torch.from_numpy(action_features(feature_name, world, world.states))  # (S, N, A, d)
        self.valid = torch.from_numpy(world.valid(world.states))  # (S, N, A)

    def local_policies(self, thetas) -> np.ndarray:
        """(N, S, A) pi_i(a_i | s) for thetas (N, m, d)."""
        return self._local_policies(torch.as_tensor(thetas)).detach().numpy()

    def _local_policies(self, thetas: torch.Tensor) -> torch.Tensor:
        return torch.stack([nw.policy(thetas[i], self.Xa[:, i], self.valid[:, i], self.init.b[i], self.init.scale)
                            for i in range(thetas.shape[0])])

    def J(self, thetas) -> float:
        return self.J_and_policies(thetas)[0]

    def J_and_policies(self, thetas) -> tuple[float, np.ndarray]:
        """J(theta) and the local policies pi (N, S, A), without the gradient."""
        with torch.no_grad():
            pi = self._local_policies(torch.as_tensor(thetas))
            return float(self.solver.J(self.solver.product_prob(pi))), pi.numpy()

    def J_and_grad(self, thetas) -> tuple[float, np.ndarray, np.ndarray]:
        """J(theta), grad_theta J (N, m, d) and the local policies pi (N, S, A)."""
        th = torch.as_tensor(thetas).detach().clone().requires_grad_(True)
        pi = self._local_policies(th)
        J = self.solver.J(self.solver.product_prob(pi))
        (grad,) = torch.autograd.grad(J, th)
        return float(J.detach()), grad.numpy(), pi.detach().numpy()



def uniform_J(world: PathNetwork) -> float:
    """J of the uniform policy (every robot uniform over its valid local actions)."""
    solver = JointSolver(world)
    valid = torch.from_numpy(world.valid(world.states)).to(nw.DTYPE)  # (S, N, A)
    pi = (valid / valid.sum(-1, keepdim=True)).permute(1, 0, 2)
    return float(solver.J(solver.product_prob(pi)))


def optimal_J(world: PathNetwork) -> float:
    solver = JointSolver(world)
    return float(solver.optimal_values()[world.start_index])
