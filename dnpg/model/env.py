"""The environment protocol: what the samplers, the Monte Carlo evaluator and the envserver need of a world.

An :class:`Env` runs a batch of *lanes*, each its own episode, in lockstep where the caller asks for several (the
samplers vectorise their policy over lanes). Sans-IO and seeded only by the caller: ``reset`` takes a numpy Generator
of dnpg's own streams (``dnpg.model.rng.stream``) and draws every seed it needs from it, in lane order. The protocol
covers reset, a step of a joint action, the global state as a float64 vector, the agents' own rewards, termination and
truncation per agent, per-agent discrete action counts and action masks:

* ``states(lanes)`` (L, D) float64: the global state of each lane (the path network: the robots' node indices);
* ``masks(lanes)`` (L, N, A_max) bool: the actions each agent may take there (an agent that is done: action 0 only);
* ``step(lanes, actions)`` with actions (L, N) int64: a :class:`StepOut` of rewards (L, N) (0 for an agent that is
  done), terminated and truncated (L, N); the episode of a lane ended when every agent is done (``StepOut.ended``):
  that transition has no successor to bootstrap from, and the lane needs a ``reset`` before its next step;
* ``settled(lanes)`` (L,) bool: every reward of the lane is 0 from here on (the episode ended, or the path network's
  robots are all at the destination): Monte Carlo stops there.

Implementations: the path network (``dnpg.envs.path``, never ends: its robots at the destination are absorbing), and the
PettingZoo adapter (``dnpg.envs.pettingzoo``). :class:`VectorWorld` is what an agent knows of an env that is not a path
network (sizes and the feature scaling of its spec, no dynamics): an agent process never imports the env's package.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import numpy as np


class EnvError(Exception):
    """The env misbehaved (a NaN in its state, an agent that joined mid-episode, ...): the run stops with this line."""


class StepOut(NamedTuple):
    rewards: np.ndarray     # (L, N) float64
    terminated: np.ndarray  # (L, N) bool
    truncated: np.ndarray   # (L, N) bool

    @property
    def ended(self) -> np.ndarray:
        """(L,) the episode ended with this transition (every agent terminated or truncated)."""
        return (self.terminated | self.truncated).all(-1)


class Env(Protocol):
    n_agents: int
    a_max: int
    state_dim: int
    gamma: float
    max_lanes: int | None  # the most lanes it runs at once (None: any number)

    def reset(self, lanes: np.ndarray, rng: np.random.Generator) -> None: ...
    def states(self, lanes: np.ndarray) -> np.ndarray: ...
    def masks(self, lanes: np.ndarray) -> np.ndarray: ...
    def step(self, lanes: np.ndarray, actions: np.ndarray) -> StepOut: ...
    def settled(self, lanes: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class VectorWorld:
    """An env's sizes and feature scaling, from its spec (``dnpg.model.config.EnvSpec``): the agents' and the feature
    maps' view of a world whose state is a float vector. No dynamics: those stay in the envserver."""

    agents: tuple[str, ...]
    n_actions_agent: np.ndarray  # (N,) Discrete action count of every agent
    state_dim: int
    center: np.ndarray  # (D,)
    scale: np.ndarray  # (D,)
    gamma: float
    reward_scale: float = 1.0
    masks: bool = False
    enumerable: bool = field(default=False, init=False)
    n_states: None = field(default=None, init=False)  # not enumerated: Monte Carlo J

    @classmethod
    def of(cls, spec, gamma: float) -> "VectorWorld":
        return cls(tuple(spec.agents), np.array(spec.n_actions, dtype=np.int64), spec.state_dim,
                   np.array(spec.center, dtype=np.float64), np.array(spec.scale, dtype=np.float64), gamma,
                   spec.reward_scale, spec.masks)

    @property
    def n_agents(self) -> int:
        return len(self.agents)

    @property
    def a_max(self) -> int:
        return int(self.n_actions_agent.max())

    def native(self, states: np.ndarray) -> np.ndarray:
        """States as the feature maps read them: float64 vectors (B, D)."""
        return np.asarray(states, dtype=np.float64)

    def action_range(self) -> np.ndarray:
        """(N, A_max) bool: the actions every agent has (its mask can only take some away)."""
        return np.arange(self.a_max)[None, :] < self.n_actions_agent[:, None]
