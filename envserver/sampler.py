"""Samplers of Algorithm 1 (the sampling the paper assumes, made concrete).

Critic: the restart chain over z = (s, a): from z' continue with probability gamma, else
restart from zeta; its stationary law is the discounted visitation nu_pi x pi, so the chain is
started from an exact draw of it (a geometric rollout). Actor: T ~ Geometric(1-gamma), roll
out T steps from zeta, take s_T and a ~ pi(s_T) — an exact draw from sigma_k.
Every draw comes from the Generator it is handed (dnpg.rng.stream(seed, "env", ..., k)).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dnpg.kernels import actor as ka
from dnpg.model import networks as nw
from dnpg.model.features import action_features
from dnpg.model.world import PathNetwork


class PolicySampler:
    """a ~ pi_theta(.|s) for the joint product policy, with one uniform per robot."""

    def __init__(self, world: PathNetwork, feature_name: str, init: nw.Init, thetas: np.ndarray,
                 table: np.ndarray | None = None):
        self.world, self.feature_name, self.init, self.thetas = world, feature_name, init, thetas
        # (S, N, A) cumulative probabilities of every reachable state, when the world is enumerable
        self.cdf = None if table is None else np.cumsum(table.transpose(1, 0, 2), axis=-1)

    def probs_cdf(self, states: np.ndarray) -> np.ndarray:
        if self.cdf is not None:
            return self.cdf[self.world.state_index(states)]
        Xa = action_features(self.feature_name, self.world, states)
        pi = ka.local_policies(self.thetas, Xa, self.world.valid(states), self.init.b_np, self.init.scale)
        return np.cumsum(pi.transpose(1, 0, 2), axis=-1)

    def act(self, states: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        cdf = self.probs_cdf(states)
        u = rng.random(states.shape)
        a = (u[..., None] >= cdf).sum(-1)
        return np.minimum(a, self.world.n_actions[states] - 1)


def visitation_states(world: PathNetwork, pol: PolicySampler, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` exact draws of s ~ nu_pi: T ~ Geometric(1-gamma) on {0,1,..}, s_T of a rollout from zeta."""
    T = rng.geometric(1.0 - world.gamma, size=count) - 1
    s = np.broadcast_to(world.start, (count, world.n_agents)).copy()
    for t in range(int(T.max()) if count else 0):
        go = T > t
        a = pol.act(s[go], rng)
        s[go], _ = world.step(s[go], a)
    return s


@dataclass(frozen=True)
class CriticBatch:
    s: np.ndarray  # (T_c, N) states of z
    a: np.ndarray  # (T_c, N) actions of z
    s2: np.ndarray  # (T_c, N) states of z'
    a2: np.ndarray  # (T_c, N) actions of z'
    r: np.ndarray  # (T_c, N) reward of every robot for z (private: agent i gets column i-1)


def restart_chain(world: PathNetwork, pol: PolicySampler, T_c: int, rng: np.random.Generator) -> CriticBatch:
    """T_c consecutive transitions (z, r(z), z') of the restart chain (stationary from its first draw)."""
    n = world.n_agents
    out = {k: np.empty((T_c, n), dtype=np.int64) for k in ("s", "a", "s2", "a2")}
    r_all = np.empty((T_c, n))
    s = visitation_states(world, pol, 1, rng)[0]
    a = pol.act(s[None], rng)[0]
    for t in range(T_c):
        s2, r = world.step(s, a)
        a2 = pol.act(s2[None], rng)[0]
        out["s"][t], out["a"][t], out["s2"][t], out["a2"][t], r_all[t] = s, a, s2, a2, r
        if rng.random() < world.gamma:
            s, a = s2, a2
        else:
            s = world.start.copy()
            a = pol.act(s[None], rng)[0]
    return CriticBatch(r=r_all, **out)


def actor_batch(world: PathNetwork, pol: PolicySampler, size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """|B| draws z_b = (s_b, a_b) from the state-action visitation measure sigma_k."""
    s = visitation_states(world, pol, size, rng)
    return s, pol.act(s, rng)


# ---- Monte Carlo ------------------------------------------------------------------------------
@dataclass(frozen=True)
class MCEstimate:
    J: float
    half_width: float  # 95% normal confidence half-width
    episodes: int

    @property
    def interval(self) -> tuple[float, float]:
        return self.J - self.half_width, self.J + self.half_width


def monte_carlo_J(world: PathNetwork, feature_name: str, init: nw.Init, thetas: np.ndarray,
                  rng: np.random.Generator, episodes: int = 2000, tol: float = 1e-10) -> MCEstimate:
    """Unbiased rollouts of pi_theta from zeta, truncated when gamma^t < tol (bias < tol)."""
    g = world.gamma
    horizon = int(math.ceil(math.log(tol) / math.log(g)))
    pol = PolicySampler(world, feature_name, init, thetas)
    s = np.broadcast_to(world.start, (episodes, world.n_agents)).copy()
    ret = np.zeros(episodes)
    disc = 1.0
    for _ in range(horizon):
        live = (s != world.dest).any(1)
        if not live.any():
            break
        a = pol.act(s[live], rng)
        s_next, r = world.step(s[live], a)
        ret[live] += disc * r.mean(1)
        s[live] = s_next
        disc *= g
    ret *= 1 - g
    hw = 1.96 * ret.std(ddof=1) / math.sqrt(episodes) if episodes > 1 else math.inf
    return MCEstimate(float(ret.mean()), float(hw), episodes)
