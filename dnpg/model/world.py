"""The path-network world (paper Section VI-A).

Robots 1..N sit on nodes of a DAG. Local action 0 = stay, k = take the k-th outgoing edge (in
the order declared). All robots move at once, deterministically. Everything here is
vectorised numpy over a leading batch dimension; robots are columns 0..N-1 (robot i = col i-1).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from dnpg.model.config import EnvConfig

# joint spaces larger than this are not enumerated (exact evaluation refuses them)
MAX_ENUM_ENTRIES = 20_000_000


@dataclass(frozen=True)
class PathNetwork:
    cfg: EnvConfig
    succ: np.ndarray = field(init=False)  # (V, A_max) next node per action, -1 = invalid
    n_actions: np.ndarray = field(init=False)  # (V,) valid actions per node (1 + out-degree)

    def __post_init__(self) -> None:
        idx = {n: k for k, n in enumerate(self.cfg.nodes)}
        out: list[list[int]] = [[] for _ in self.cfg.nodes]
        for a, b in self.cfg.edges:
            out[idx[a]].append(idx[b])
        a_max = 1 + max(len(o) for o in out)
        succ = np.full((len(out), a_max), -1, dtype=np.int64)
        for v, o in enumerate(out):
            succ[v, 0] = v
            succ[v, 1:1 + len(o)] = o
        object.__setattr__(self, "succ", succ)
        object.__setattr__(self, "n_actions", (succ >= 0).sum(1))

    # ---- sizes -------------------------------------------------------------------------
    @property
    def n_agents(self) -> int:
        return len(self.cfg.starts)

    @property
    def n_nodes(self) -> int:
        return len(self.cfg.nodes)

    @property
    def a_max(self) -> int:
        return self.succ.shape[1]

    @property
    def gamma(self) -> float:
        return self.cfg.gamma

    @property
    def state_dim(self) -> int:
        """The global state as the protocol's float vector (dnpg.model.env): the robots' node indices."""
        return self.n_agents

    def native(self, states: np.ndarray) -> np.ndarray:
        """States as the path's code reads them: node indices, int64 (the wire's float64 vector holds them exactly)."""
        return np.asarray(states).astype(np.int64, copy=False)

    @cached_property
    def dest(self) -> int:
        return self.cfg.nodes.index(self.cfg.destination)

    @cached_property
    def start(self) -> np.ndarray:
        """(N,) start node of each robot: zeta is the point mass on it."""
        return np.array([self.cfg.nodes.index(s) for s in self.cfg.starts], dtype=np.int64)

    def valid(self, states: np.ndarray) -> np.ndarray:
        """(..., N, A_max) mask of valid local actions."""
        return self.succ[states] >= 0

    # ---- dynamics ----------------------------------------------------------------------
    def step(self, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Joint move. states, actions: (..., N) ints. Returns next states and rewards (..., N).

        Reward of robot i (before the destination), p = robots traversing the same edge:
        stay or p = 1: -r_cost;  p >= 2: -r_cost - (p/N) r_collision;  at the destination: 0.
        """
        if states.ndim == 1:
            return self._step_one(states, actions)
        nxt = self.succ[states, actions]
        if (nxt < 0).any():
            raise ValueError("invalid action for a robot's node")
        edge = np.where(actions > 0, states * self.a_max + actions, -1 - np.arange(states.shape[-1]))
        p = (edge[..., :, None] == edge[..., None, :]).sum(-1)
        c = self.cfg
        r = np.where(p >= 2, -c.r_cost - p / self.n_agents * c.r_collision, -c.r_cost)
        r = np.where(states == self.dest, 0.0, r)
        return nxt, r

    def _step_one(self, s: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``step`` for a single joint state (the samplers' hot path), same rule in plain Python."""
        c, n, succ = self.cfg, len(s), self.succ
        sl, al = s.tolist(), a.tolist()
        nxt = [int(succ[v, k]) for v, k in zip(sl, al)]
        if min(nxt) < 0:
            raise ValueError("invalid action for a robot's node")
        edges = [(v, k) for v, k in zip(sl, al)]
        r = []
        for i in range(n):
            if sl[i] == self.dest:
                r.append(0.0)
            elif al[i] == 0:
                r.append(-c.r_cost)
            else:
                p = edges.count(edges[i])
                r.append(-c.r_cost - p / n * c.r_collision if p >= 2 else -c.r_cost)
        return np.array(nxt, dtype=np.int64), np.array(r)

    # ---- enumeration (exact evaluator, baseline) ---------------------------------------
    @cached_property
    def reachable_mask(self) -> np.ndarray:
        """(N, V) bool: node v is reachable by robot k from its start."""
        mask = np.zeros((self.n_agents, self.n_nodes), dtype=bool)
        for k, nodes in enumerate(self.reachable_nodes):
            mask[k, nodes] = True
        return mask

    @cached_property
    def reachable_nodes(self) -> list[np.ndarray]:
        """Per robot, the sorted nodes reachable from its start (start included)."""
        res = []
        for s in self.start:
            seen, todo = {int(s)}, [int(s)]
            while todo:
                v = todo.pop()
                for w in self.succ[v, 1:]:
                    if w >= 0 and int(w) not in seen:
                        seen.add(int(w))
                        todo.append(int(w))
            res.append(np.array(sorted(seen), dtype=np.int64))
        return res

    @cached_property
    def n_states(self) -> int:
        """Number of reachable joint states (product of the robots' reachable sets)."""
        return int(np.prod([len(r) for r in self.reachable_nodes], dtype=object))

    @property
    def n_joint_actions(self) -> int:
        return self.a_max ** self.n_agents

    @property
    def enumerable(self) -> bool:
        return self.n_states * self.n_joint_actions <= MAX_ENUM_ENTRIES

    @cached_property
    def _local_index(self) -> np.ndarray:
        """(N, V) node -> index in that robot's reachable set (-1 if unreachable)."""
        li = np.full((self.n_agents, self.n_nodes), -1, dtype=np.int64)
        for i, r in enumerate(self.reachable_nodes):
            li[i, r] = np.arange(len(r))
        return li

    @cached_property
    def _strides(self) -> np.ndarray:
        sizes = [len(r) for r in self.reachable_nodes]
        st = np.ones(self.n_agents, dtype=np.int64)
        for i in range(self.n_agents - 2, -1, -1):
            st[i] = st[i + 1] * sizes[i + 1]
        return st

    @cached_property
    def states(self) -> np.ndarray:
        """(S, N) every reachable joint state, in mixed-radix order (robot 1 most significant)."""
        grids = np.meshgrid(*self.reachable_nodes, indexing="ij")
        return np.stack([g.reshape(-1) for g in grids], axis=1)

    def state_index(self, states: np.ndarray) -> np.ndarray:
        """(...) index into ``states`` of joint states (..., N)."""
        li = self._local_index[np.arange(self.n_agents), states]
        return (li * self._strides).sum(-1)

    @cached_property
    def start_index(self) -> int:
        return int(self.state_index(self.start))

    @cached_property
    def joint_actions(self) -> np.ndarray:
        """(A_max^N, N) every padded joint action, robot 1 most significant."""
        grids = np.meshgrid(*[np.arange(self.a_max)] * self.n_agents, indexing="ij")
        return np.stack([g.reshape(-1) for g in grids], axis=1)

    @cached_property
    def potential(self) -> np.ndarray:
        """(S,) sum over robots of the node's longest-path depth: every move raises it."""
        depth = np.zeros(self.n_nodes, dtype=np.int64)
        order = self._topological_order()
        for v in order:
            for w in self.succ[v, 1:]:
                if w >= 0:
                    depth[w] = max(depth[w], depth[v] + 1)
        return depth[self.states].sum(1)

    def _topological_order(self) -> list[int]:
        indeg = np.zeros(self.n_nodes, dtype=np.int64)
        for v in range(self.n_nodes):
            for w in self.succ[v, 1:]:
                if w >= 0:
                    indeg[w] += 1
        order, todo = [], [v for v in range(self.n_nodes) if indeg[v] == 0]
        while todo:
            v = todo.pop()
            order.append(v)
            for w in self.succ[v, 1:]:
                if w >= 0:
                    indeg[w] -= 1
                    if indeg[w] == 0:
                        todo.append(int(w))
        return order

    @cached_property
    def tables(self) -> "JointTables":
        """Joint transition/reward tables over (S, A_max^N); invalid actions point to self."""
        if not self.enumerable:
            raise ValueError(f"{self.n_states} joint states x {self.n_joint_actions} joint actions "
                             "is too large to enumerate")
        S, JA = self.n_states, self.n_joint_actions
        st = self.states
        ja = self.joint_actions
        nxt_idx = np.empty((S, JA), dtype=np.int64)
        rbar = np.zeros((S, JA))
        valid = np.ones((S, JA), dtype=bool)
        chunk = max(1, 2_000_000 // (JA * self.n_agents))
        for lo in range(0, S, chunk):
            s = st[lo:lo + chunk, None, :].repeat(JA, 1)
            a = np.broadcast_to(ja[None], s.shape)
            ok = (self.succ[s, a] >= 0).all(-1)
            a_safe = np.where(self.succ[s, a] >= 0, a, 0)
            nxt, r = self.step(s, a_safe)
            valid[lo:lo + chunk] = ok
            nxt_idx[lo:lo + chunk] = np.where(ok, self.state_index(nxt), np.arange(lo, lo + len(s))[:, None])
            rbar[lo:lo + chunk] = np.where(ok, r.mean(-1), 0.0)
        return JointTables(next=nxt_idx, rbar=rbar, valid=valid, potential=self.potential)


@dataclass(frozen=True)
class JointTables:
    next: np.ndarray  # (S, JA) next state index (self for invalid joint actions)
    rbar: np.ndarray  # (S, JA) mean reward of the N robots
    valid: np.ndarray  # (S, JA)
    potential: np.ndarray  # (S,)
