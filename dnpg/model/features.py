"""Feature maps x_i = phi_i(s, a_i) with ||x_i||_2 = 1 (Section IV-A). Pluggable by name.

A feature map takes joint states and joint actions (B, N) (ints) and returns the float64 features of every agent,
(B, N, d): row j is x_j = phi_j(s, a_j). The states are the world's own form (``world.native``): the path network's
(B, N) node indices, or the (B, D) float vectors of any other env (``dnpg.model.env.VectorWorld``). Every map is
numpy elementwise arithmetic and ``.sum()``: no BLAS kernel, so the same bits on every CPU.
"""
from __future__ import annotations

from typing import Callable, Protocol

import numpy as np

from dnpg.model.env import VectorWorld


class World(Protocol):
    n_agents: int
    n_nodes: int
    a_max: int


FeatureMap = Callable[[World, np.ndarray, np.ndarray], np.ndarray]
_REGISTRY: dict[str, tuple[FeatureMap, Callable[[World], int]]] = {}
_KIND: dict[str, str] = {}  # feature map -> the kind of world it reads: "path" (node indices) or "vector"


def register(name: str, dim: Callable[[World], int], kind: str = "path"):
    def deco(fn: FeatureMap) -> FeatureMap:
        _REGISTRY[name] = (fn, dim)
        _KIND[name] = kind
        return fn
    return deco


def names(kind: str | None = None) -> list[str]:
    return sorted(n for n in _REGISTRY if kind is None or _KIND[n] == kind)


def kind_of(world) -> str:
    return "vector" if isinstance(world, VectorWorld) else "path"


def feature_dim(name: str, world: World) -> int:
    return _REGISTRY[name][1](world)


@register("onehot", dim=lambda w: w.n_agents * w.n_nodes + w.a_max)
def onehot(world: World, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """One-hot of every robot's node (N*|V|) then one-hot of a_j (A_max), divided by sqrt(N+1)."""
    n, v, a_max = world.n_agents, world.n_nodes, world.a_max
    b = states.shape[0]
    one = 1.0 / np.sqrt(n + 1.0)  # what 1 / sqrt(N+1) rounds to: the entries, written scaled (no pass to divide)
    x = np.zeros((b, n, n * v + a_max))
    pos = states + v * np.arange(n)  # (B, N) column of robot k's node
    rows = np.arange(b)[:, None]
    shared = np.zeros((b, n * v))
    shared[rows, pos] = one  # state part shared by every robot's x_j: built once, broadcast to all j
    x[:, :, :n * v] = shared[:, None, :]
    x[rows, np.arange(n)[None, :], n * v + actions] = one
    return x


@register("onehot-id", dim=lambda w: w.n_agents * w.n_nodes + w.a_max + w.n_agents)
def onehot_id(world: World, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """``onehot`` plus a one-hot of the robot's own id (lets block j know whose action it reads)."""
    n = world.n_agents
    base = onehot(world, states, actions) * np.sqrt(n + 1.0)
    ident = np.broadcast_to(np.eye(n), (states.shape[0], n, n))
    return np.concatenate([base, ident], axis=-1) / np.sqrt(n + 2.0)


def _centered_tables(world) -> tuple[np.ndarray, np.ndarray, int]:
    """The tables of ``onehot-centered``: (N, V) column of (robot k, node v) among the pairs robot k can reach
    from its start (-1 elsewhere: no dimension for a node a robot never visits), (V, A, A) the unit-norm
    zero-sum action codes c(v, a), and the number of pairs. Cached on the world (it is immutable)."""
    got = world.__dict__.get("_centered_tables")
    if got is None:
        mask = world.reachable_mask  # (N, V); its True entries, robot-major, are the pairs in column order
        cols = np.where(mask, np.cumsum(mask.ravel()).reshape(mask.shape) - 1, -1)
        c = int(mask.sum())
        A = world.a_max
        code = np.zeros((world.n_nodes, A, A))
        for v, k in enumerate(world.n_actions.tolist()):
            if k == 1:
                code[v, :, 0] = 1.0  # only "stay": e_0 (its actor has no choice to make)
                continue
            code[v, :, :k] = -1.0 / k
            code[v] += np.eye(A)  # row a: e_a - mean of the valid e's (a >= k is invalid, masked out wherever used)
            code[v] /= np.linalg.norm(code[v], axis=-1, keepdims=True)
        got = (cols, code, c)
        world.__dict__["_centered_tables"] = got  # a frozen dataclass: bypass __setattr__, like cached_property
    return got


@register("onehot-centered", dim=lambda w: _centered_tables(w)[2] * w.a_max)
def onehot_centered(world: World, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """u(s) (x) c(s_j, a_j): the one-hot u of every robot's node (over the (robot, node) pairs reachable from the
    starts, unit norm) times a zero-sum code c of the action.

    c(n, a) = e_a - mean of e_0..e_{k-1} over the k valid actions at node n, scaled to unit norm (e_0 if k = 1).
    For any parameter row theta_r the pre-activations theta_r . x(s, a) over the valid actions sum to zero, so
    every actor neuron is active at some valid action of every state: no state can lose all its neurons
    (the dead-ReLU trap of ``onehot``, where a shared state part can push all of them below zero).
    """
    n, a_max = world.n_agents, world.a_max
    cols, code, n_pairs = _centered_tables(world)
    b = states.shape[0]
    col = cols[np.arange(n), states]  # (B, N)
    if (col < 0).any():
        raise ValueError("a robot is on a node it cannot reach from its start")
    c = code[states, actions] / np.sqrt(n)  # (B, N, A): robot j's code, times u's 1/sqrt(N)
    x = np.zeros((b, n, n_pairs, a_max))
    x[np.arange(b)[:, None, None], np.arange(n)[None, :, None], col[:, None, :]] = c[:, :, None, :]
    return x.reshape(b, n, n_pairs * a_max)


def _vector_codes(world: VectorWorld) -> np.ndarray:
    """(N, A_max, A_max): agent j's zero-sum unit code of action a, c_j(a) = e_a - mean of e_0..e_{A_j-1}, unit norm
    (e_0 for an agent with one action). Cached on the world (it is immutable)."""
    got = world.__dict__.get("_vector_codes")
    if got is None:
        A = world.a_max
        got = np.zeros((world.n_agents, A, A))
        for j, k in enumerate(world.n_actions_agent.tolist()):
            if k == 1:
                got[j, :, 0] = 1.0
                continue
            got[j, :, :k] = -1.0 / k
            got[j] += np.eye(A)
            got[j] /= np.sqrt((got[j] * got[j]).sum(-1, keepdims=True))
        world.__dict__["_vector_codes"] = got
    return got


@register("vector-centered", dim=lambda w: (w.state_dim + 1) * w.a_max, kind="vector")
def vector_centered(world: VectorWorld, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """u(s) (x) c_j(a_j): u = [(s - center) / scale, 1] scaled to unit norm (the spec's per-coordinate centre and
    spread, from the env's probe; the constant 1 lets a neuron act on the action alone), times agent j's zero-sum unit
    code c_j of its action (the idea of ``onehot-centered``: the pre-activations of a neuron over an agent's actions sum
    to zero, so every neuron is active for some action of every state). Dimension (D + 1) A_max."""
    b, n, A = states.shape[0], world.n_agents, world.a_max
    u = np.ones((b, world.state_dim + 1))
    u[:, :-1] = (states - world.center) / world.scale
    u /= np.sqrt((u * u).sum(-1, keepdims=True))
    c = _vector_codes(world)[np.arange(n)[None, :], actions]  # (B, N, A)
    return (u[:, None, :, None] * c[:, :, None, :]).reshape(b, n, (world.state_dim + 1) * A)


SPLIT_BETA = 0.9  # vector-split: the weight of the action-independent state part


@register("vector-split", dim=lambda w: (w.state_dim + 1) * (w.a_max + 1), kind="vector")
def vector_split(world: VectorWorld, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """[sqrt(1 - beta^2) u(s) (x) c_j(a_j), beta u(s)], beta = 0.9: ``vector-centered``'s product beside the state
    part u(s) alone (u and c_j as there). With the product alone every pre-activation averages to zero over an
    agent's actions, so a critic block carries a state value only through its ReLUs' asymmetry; the
    action-independent part u gives it a direct one (measured offline on simple_spread: advantage correlation 0.23 against
    0.08, bench/envs_critic_offline.py). ||x_j||^2 = (1 - beta^2) + beta^2 = 1. Dimension (D + 1)(A_max + 1)."""
    b, n, A = states.shape[0], world.n_agents, world.a_max
    u = np.ones((b, world.state_dim + 1))
    u[:, :-1] = (states - world.center) / world.scale
    u /= np.sqrt((u * u).sum(-1, keepdims=True))
    c = _vector_codes(world)[np.arange(n)[None, :], actions]  # (B, N, A)
    x = np.empty((b, n, (world.state_dim + 1) * (A + 1)))
    k = (world.state_dim + 1) * A
    x[:, :, :k] = (np.sqrt(1.0 - SPLIT_BETA * SPLIT_BETA) * u[:, None, :, None] * c[:, :, None, :]).reshape(b, n, k)
    x[:, :, k:] = SPLIT_BETA * u[:, None, :]
    return x


AUTO = "auto"
AUTO_MAX_W_FLOATS = 2 ** 17  # 1 MiB of float64: the largest critic parameter W_i for which "auto" is onehot-centered


def resolve(name: str, world: World, m: int) -> str:
    """The feature map a scenario's ``model.features`` names; ``"auto"`` is decided from the world's size:
    ``onehot-centered`` while its critic parameter W_i (N x m x d floats) is at most ``AUTO_MAX_W_FLOATS``
    (1 MiB), else ``onehot``, whose d = N|V| + A_max grows slower (the 48-robot runs of bench/scale.py
    only fit with it). A world whose state is a float vector (any env but the path network) gets
    ``vector-centered``."""
    if name != AUTO:
        return name
    if kind_of(world) == "vector":
        return "vector-split"
    return "onehot-centered" if world.n_agents * m * feature_dim("onehot-centered", world) <= AUTO_MAX_W_FLOATS \
        else "onehot"


def features(name: str, world: World, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """(B, N, d) float64 array (C order) of phi_j(s_b, a_b,j) for every robot j."""
    try:
        fn = _REGISTRY[name][0]
    except KeyError:
        raise ValueError(f"unknown feature map {name!r} (known: {', '.join(names())})") from None
    return np.ascontiguousarray(fn(world, world.native(states), np.asarray(actions)), dtype=np.float64)


def action_features(name: str, world: World, states: np.ndarray) -> np.ndarray:
    """(B, N, A_max, d): x_j(s_b, a') for every robot j and every local action a' (actor, baseline)."""
    b, n = states.shape[0], world.n_agents
    s = np.repeat(states, world.a_max, axis=0)  # (B*A, N)
    a = np.tile(np.arange(world.a_max), b)[:, None].repeat(n, 1)
    x = features(name, world, s, a)  # (B*A, N, d)
    return np.ascontiguousarray(x.reshape(b, world.a_max, n, -1).transpose(0, 2, 1, 3))
