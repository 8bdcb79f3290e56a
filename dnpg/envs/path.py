"""The path network behind the environment protocol (dnpg.model.env): one implementation of it.

Lanes hold joint states (node indices); the global state is their float64 vector. Episodes never end: a robot at
the destination is absorbing (reward 0, the single action "stay"), as in the paper, and ``settled`` tells Monte Carlo
when every robot is there. ``reset`` draws nothing: zeta is the point mass on the start nodes, so the samplers
consume their stream exactly as they did before the protocol existed (the golden digests hold them to it).
"""
from __future__ import annotations

import numpy as np

from dnpg.model.env import StepOut
from dnpg.model.world import PathNetwork


class PathEnv:
    max_lanes = None  # lanes are rows of an array: any number at once

    def __init__(self, world: PathNetwork):
        self.world = world
        self.n_agents, self.a_max, self.state_dim, self.gamma = world.n_agents, world.a_max, world.n_agents, world.gamma
        self.s = np.empty((0, world.n_agents), dtype=np.int64)  # (lanes, N) node indices

    def reset(self, lanes: np.ndarray, rng: np.random.Generator) -> None:
        need = int(lanes.max()) + 1 if len(lanes) else 0
        if need > len(self.s):
            self.s = np.concatenate([self.s, np.broadcast_to(self.world.start, (need - len(self.s), self.n_agents))])
        self.s[lanes] = self.world.start

    def states(self, lanes: np.ndarray) -> np.ndarray:
        return self.s[lanes].astype(np.float64)

    def nodes(self, lanes: np.ndarray) -> np.ndarray:
        """The lanes' joint states as node indices (what the path's code reads; ``states`` is their float form)."""
        return self.s[lanes]

    def masks(self, lanes: np.ndarray) -> np.ndarray:
        return self.world.valid(self.s[lanes])

    def step(self, lanes: np.ndarray, actions: np.ndarray) -> StepOut:
        if len(lanes) == 1:  # one joint state (the restart chain): the world's plain-Python hot path, the same bits
            nxt, r = self.world.step(self.s[lanes[0]], actions[0])
            nxt, r = nxt[None], r[None]
        else:
            nxt, r = self.world.step(self.s[lanes], actions)
        self.s[lanes] = nxt
        never = np.zeros(r.shape, dtype=bool)
        return StepOut(r, never, never)

    def settled(self, lanes: np.ndarray) -> np.ndarray:
        return (self.s[lanes] == self.world.dest).all(-1)
