"""Exact evaluation of J(pi) and grad J, and value iteration for J* (worlds small enough to enumerate).

J(pi) = (1-gamma) E[sum_t gamma^t rbar_t] (eq. 1). The joint state graph of a path network is acyclic up to
self-loops (every move raises the potential), so the Bellman equation V = (1-g) r_pi + g P_pi V is solved exactly
level by level, from the highest potential down, over the sparse list of valid (state, joint action) pairs -- no
dense matrix, no iteration. grad J is the policy gradient theorem (Lemma 1, eq. 6; Section IV-A, eq. 24) summed
exactly over the states, with the discounted visits d(s) from a forward pass over the same levels.

The numbers (J, grad J, the local policies, V*) come from dnpg.kernels.exact and dnpg.kernels.actor: numpy in and
out, the same bits on every x86-64 CPU. ``JointSolver`` keeps its torch methods (values, J, product_prob,
segment_softmax: differentiable, for ``dnpg baseline``'s tabular softmax with autograd, dnpg/experiments/
centralized.py); tests/exact_reference.py keeps the former torch evaluator (autograd through the solve).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from dnpg.kernels import actor as ka
from dnpg.kernels import exact as kx
from dnpg.model import networks as nw
from dnpg.model.features import action_features
from dnpg.model.world import PathNetwork


class _TorchView:
    """A torch view of a numpy attribute, made on first use (torch is imported then, by the torch methods only)."""

    def __init__(self, name: str):
        self.name = name

    def __set_name__(self, owner, attr: str) -> None:
        self.attr = attr

    def __get__(self, obj, cls=None):
        if obj is None:
            return self
        import torch
        view = obj.__dict__[self.attr] = torch.from_numpy(getattr(obj, self.name))
        return view


@dataclass(frozen=True)
class _Level:
    lo: int  # pair slice [lo, hi) of this level
    hi: int
    states: "torch.Tensor"  # noqa: F821 (L,) state indices
    pos: "torch.Tensor"  # noqa: F821 (hi-lo,) position of each pair's state in ``states``


class JointSolver:
    """Sparse level-by-level policy evaluation over the valid (s, a) pairs of a world.

    Pairs are sorted by level (potential) descending, then state, then joint action; the pairs of a state are a
    contiguous run. numpy (the kernels' inputs): ``state_np``, ``action_np`` (P, N), ``next_np``, ``rbar_np``,
    ``self_np``, the runs ``run_lo`` (S+1), ``run_state`` (S), ``state_run`` (S). torch: ``pair_*``, ``levels``.
    """

    def __init__(self, world: PathNetwork):
        self.world = world
        t = world.tables
        s_idx, a_idx = np.nonzero(t.valid)
        lvl = t.potential[s_idx]
        order = np.lexsort((a_idx, s_idx, -lvl))  # level descending, then state, then action
        s_idx, a_idx = s_idx[order], a_idx[order]
        self.n_states = world.n_states
        self.state_np = np.ascontiguousarray(s_idx, dtype=np.int64)
        self.action_np = np.ascontiguousarray(world.joint_actions[a_idx], dtype=np.int64)  # (P, N) local actions
        self.next_np = np.ascontiguousarray(t.next[s_idx, a_idx], dtype=np.int64)
        self.rbar_np = np.ascontiguousarray(t.rbar[s_idx, a_idx], dtype=np.float64)
        self.self_np = self.next_np == self.state_np
        cut = np.flatnonzero(np.diff(s_idx)) + 1  # a state's pairs are contiguous (one level, sorted within it)
        self.run_lo = np.r_[0, cut, len(s_idx)].astype(np.int64)
        self.run_state = np.ascontiguousarray(s_idx[self.run_lo[:-1]], dtype=np.int64)
        if len(self.run_state) != self.n_states or len(np.unique(self.run_state)) != self.n_states:
            raise ValueError("every joint state needs one contiguous run of valid pairs")
        self.state_run = np.empty(self.n_states, dtype=np.int64)
        self.state_run[self.run_state] = np.arange(self.n_states)
        self.level_bounds = np.flatnonzero(np.diff(t.potential[s_idx])) + 1  # where each level's pairs start

    @property
    def n_pairs(self) -> int:
        return len(self.state_np)

    # ---- numpy, compiled (dnpg.kernels.exact): the same bits on every CPU --------------------------------------
    def pair_probs(self, pi: np.ndarray) -> np.ndarray:
        """(P,) pair probabilities of the product policy from local policies pi (N, S, A)."""
        return kx.pair_probs(pi, self.state_np, self.action_np)

    def exact_values(self, prob: np.ndarray) -> np.ndarray:
        """V^pi (S,) from pair probabilities (P,)."""
        return kx.values(prob, self.run_lo, self.run_state, self.next_np, self.rbar_np, self.self_np,
                         float(self.world.gamma))

    def visits(self, prob: np.ndarray) -> np.ndarray:
        """d(s) = sum_t g^t P(s_t = s) (S,) from the start state."""
        return kx.discounted_visits(prob, self.run_lo, self.run_state, self.next_np, self.self_np,
                                    int(self.world.start_index), float(self.world.gamma))

    def optimal_values_np(self) -> np.ndarray:
        """V* (S,) by value iteration, exact by levels (dnpg.kernels.exact.optimal_values)."""
        return kx.optimal_values(self.run_lo, self.run_state, self.next_np, self.rbar_np, self.self_np,
                                 float(self.world.gamma))

    # ---- torch, differentiable (the tabular baseline; the tests' reference): torch is imported here only ------------
    def optimal_values(self):
        """V* (S,) as a torch tensor (the kernel's numbers: V(s) = max(best move, value of staying forever))."""
        import torch
        return torch.from_numpy(self.optimal_values_np())

    @cached_property
    def levels(self) -> list[_Level]:
        import torch
        out, s_idx = [], self.state_np
        for lo, hi in zip(np.r_[0, self.level_bounds], np.r_[self.level_bounds, len(s_idx)]):
            st, pos = np.unique(s_idx[lo:hi], return_inverse=True)
            out.append(_Level(int(lo), int(hi), torch.from_numpy(st), torch.from_numpy(pos)))
        return out

    pair_state = _TorchView("state_np")
    pair_action = _TorchView("action_np")
    pair_next = _TorchView("next_np")
    pair_rbar = _TorchView("rbar_np")
    pair_self = _TorchView("self_np")

    def values(self, prob):
        """V^pi (S,) from pair probabilities pi(a|s) (P,), torch: exact, differentiable."""
        import torch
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

    def J(self, prob):
        return self.values(prob)[self.world.start_index]

    def product_prob(self, pi):
        """Pair probabilities of the product policy: pi (N, S, A) local policies -> (P,)."""
        prob = None
        for i in range(pi.shape[0]):
            pi_i = pi[i][self.pair_state, self.pair_action[:, i]]
            prob = pi_i if prob is None else prob * pi_i
        return prob

    def segment_softmax(self, logits):
        """Per-state softmax over that state's valid joint actions (tabular baseline)."""
        import torch
        mx = torch.full((self.n_states,), -torch.inf, dtype=logits.dtype)
        mx = mx.scatter_reduce(0, self.pair_state, logits.detach(), reduce="amax")
        e = (logits - mx[self.pair_state]).exp()
        z = torch.zeros(self.n_states, dtype=logits.dtype).index_add(0, self.pair_state, e)
        return e / z[self.pair_state]


class ExactEvaluator:
    """J(theta) and grad_theta J for the neural product policy pi_theta on an enumerable world; thetas (N, m, d)
    float64 numpy in, numpy out."""

    def __init__(self, world: PathNetwork, feature_name: str, init: nw.Init):
        self.world = world
        self.init = init
        self.solver = JointSolver(world)
        self.Xa = action_features(feature_name, world, world.states)  # (S, N, A, d)
        self.valid = world.valid(world.states)  # (S, N, A)
        self.b, self.scale = init.b_np, init.scale  # (N, m)
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # (thetas, pi): a round samples and evaluates one theta

    def _thetas(self, thetas) -> np.ndarray:
        th = np.ascontiguousarray(np.asarray(thetas), dtype=np.float64)
        if th.shape != (self.b.shape[0], self.b.shape[1], self.Xa.shape[3]):
            raise ValueError(f"thetas: shape {th.shape}, expected {(*self.b.shape, self.Xa.shape[3])}")
        return th

    def local_policies(self, thetas: np.ndarray) -> np.ndarray:
        """(N, S, A) pi_i(a_i | s) for thetas (N, m, d): the envserver's kernel, dnpg.kernels.actor.local_policies
        (the last table is kept: the envserver samples round k and then evaluates J with the same theta(k))."""
        th = self._thetas(thetas)
        if self._last is not None and np.array_equal(self._last[0], th):
            return self._last[1]
        pi = ka.local_policies(th, self.Xa, self.valid, self.b, self.scale)  # shared: callers only read it
        self._last = (th.copy(), pi)
        return pi

    def J(self, thetas: np.ndarray) -> float:
        return self.J_and_policies(thetas)[0]

    def J_and_policies(self, thetas: np.ndarray) -> tuple[float, np.ndarray]:
        """J(theta) = V(s_0) (eq. 1) and the local policies pi (N, S, A)."""
        pi = self.local_policies(thetas)
        V = self.solver.exact_values(self.solver.pair_probs(pi))
        return float(V[self.world.start_index]), pi

    def J_and_grad(self, thetas: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """J(theta), grad_theta J (N, m, d) (eqs. 6, 24: dnpg.kernels.exact.policy_gradient) and pi (N, S, A)."""
        th = self._thetas(thetas)
        sv = self.solver
        pi = self.local_policies(th)
        prob = sv.pair_probs(pi)
        V = sv.exact_values(prob)
        grad = kx.policy_gradient(th, self.Xa, self.valid, self.b, self.scale, pi, prob, V, sv.visits(prob),
                                  sv.run_lo, sv.state_run, sv.action_np, sv.next_np, sv.rbar_np,
                                  float(self.world.gamma))
        return float(V[self.world.start_index]), grad, pi


def uniform_policies(world: PathNetwork) -> np.ndarray:
    """(N, S, A) every robot uniform over its valid local actions (IEEE divisions: the same bits everywhere)."""
    valid = world.valid(world.states).astype(np.float64)  # (S, N, A)
    return np.ascontiguousarray((valid / valid.sum(-1, keepdims=True)).transpose(1, 0, 2))


def uniform_J(world: PathNetwork) -> float:
    """J of the uniform policy (every robot uniform over its valid local actions)."""
    solver = JointSolver(world)
    return float(solver.exact_values(solver.pair_probs(uniform_policies(world)))[world.start_index])


def optimal_values(world: PathNetwork) -> np.ndarray:
    """V* (S,) of the joint MDP (value iteration by levels, exact)."""
    return JointSolver(world).optimal_values_np()


def optimal_J(world: PathNetwork) -> float:
    return float(optimal_values(world)[world.start_index])
