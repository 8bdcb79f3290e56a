"""Feature maps x_i = phi_i(s, a_i) with ||x_i||_2 = 1 (Section IV-A). Pluggable by name.

A feature map takes joint states (B, N) and joint actions (B, N) (ints) and returns the
float64 features of every robot, (B, N, d): row j is x_j = phi_j(s, a_j).
"""
from __future__ import annotations

from typing import Callable, Protocol

import numpy as np
import torch


class World(Protocol):
    n_agents: int
    n_nodes: int
    a_max: int


FeatureMap = Callable[[World, np.ndarray, np.ndarray], np.ndarray]
_REGISTRY: dict[str, tuple[FeatureMap, Callable[[World], int]]] = {}


def register(name: str, dim: Callable[[World], int]):
    def deco(fn: FeatureMap) -> FeatureMap:
        _REGISTRY[name] = (fn, dim)
        return fn
    return deco


def names() -> list[str]:
    return sorted(_REGISTRY)


def feature_dim(name: str, world: World) -> int:
    return _REGISTRY[name][1](world)


@register("onehot", dim=lambda w: w.n_agents * w.n_nodes + w.a_max)
def onehot(world: World, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """One-hot of every robot's node (N*|V|) then one-hot of a_j (A_max), divided by sqrt(N+1)."""
    n, v, a_max = world.n_agents, world.n_nodes, world.a_max
    b = states.shape[0]
    x = np.zeros((b, n, n * v + a_max))
    pos = states + v * np.arange(n)  # (B, N) column of robot k's node
    rows = np.arange(b)[:, None]
    shared = np.zeros((b, n * v))
    shared[rows, pos] = 1.0  # state part shared by every robot's x_j: built once, broadcast to all j
    x[:, :, :n * v] = shared[:, None, :]
    x[rows, np.arange(n)[None, :], n * v + actions] = 1.0
    return x / np.sqrt(n + 1.0)


@register("onehot-id", dim=lambda w: w.n_agents * w.n_nodes + w.a_max + w.n_agents)
def onehot_id(world: World, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """``onehot`` plus a one-hot of the robot's own id (lets block j know whose action it reads)."""
    n = world.n_agents
    base = onehot(world, states, actions) * np.sqrt(n + 1.0)
    ident = np.broadcast_to(np.eye(n), (states.shape[0], n, n))
    return np.concatenate([base, ident], axis=-1) / np.sqrt(n + 2.0)


def features(name: str, world: World, states: np.ndarray, actions: np.ndarray) -> torch.Tensor:
    """(B, N, d) float64 torch tensor of phi_j(s_b, a_b,j) for every robot j."""
    try:
        fn = _REGISTRY[name][0]
    except KeyError:
        raise ValueError(f"unknown feature map {name!r} (known: {', '.join(names())})") from None
    return torch.from_numpy(np.ascontiguousarray(fn(world, np.asarray(states), np.asarray(actions))))


def action_features(name: str, world: World, states: np.ndarray) -> torch.Tensor:
    """(B, N, A_max, d): x_j(s_b, a') for every robot j and every local action a' (actor, baseline)."""
    b, n = states.shape
    s = np.repeat(states, world.a_max, axis=0)  # (B*A, N)
    a = np.tile(np.arange(world.a_max), b)[:, None].repeat(n, 1)
    x = features(name, world, s, a)  # (B*A, N, d)
    return x.reshape(b, world.a_max, n, -1).transpose(1, 2).contiguous()
