"""Samplers of Algorithm 1 (the sampling the paper assumes, made concrete), on the environment protocol
(dnpg.model.env): the path network, or any env behind the PettingZoo adapter.

Critic: the restart chain over z = (s, a): from z' continue with probability gamma, else
restart from zeta (and always after an episode's last transition); its stationary law is the discounted visitation
nu_pi x pi, so the chain is started from an exact draw of it (a geometric rollout). Actor: T ~ Geometric(1-gamma),
roll out T steps from zeta, take s_T and a ~ pi(s_T) -- an exact draw from sigma_k (an episode that ends first is
drawn again). Every draw comes from the Generator it is handed (dnpg.rng.stream(seed, "env", ..., k)), in the order
the path network's samplers always drew them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dnpg.kernels import actor as ka
from dnpg.model import networks as nw
from dnpg.model.env import Env
from dnpg.model.features import action_features


class PolicySampler:
    """a ~ pi_theta(.|s) for the joint product policy, with one uniform per agent."""

    def __init__(self, world, feature_name: str, init: nw.Init, thetas: np.ndarray, table: np.ndarray | None = None):
        self.world, self.feature_name, self.init, self.thetas = world, feature_name, init, thetas
        # (S, N, A) cumulative probabilities of every reachable state, when the world is enumerable
        self.cdf = None if table is None else np.cumsum(table.transpose(1, 0, 2), axis=-1)

    def probs_cdf(self, states: np.ndarray, masks: np.ndarray) -> np.ndarray:
        if self.cdf is not None:
            return self.cdf[self.world.state_index(self.world.native(states))]
        Xa = action_features(self.feature_name, self.world, states)
        pi = ka.local_policies(self.thetas, Xa, np.ascontiguousarray(masks, dtype=bool), self.init.b_np, self.init.scale)
        return np.cumsum(pi.transpose(1, 0, 2), axis=-1)

    def act(self, states: np.ndarray, masks: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return draw(self.probs_cdf(states, masks), masks, rng)


class UniformPolicy:
    """Every agent uniform over the actions its mask allows (J of the uniform policy, by Monte Carlo)."""

    def act(self, states: np.ndarray, masks: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        p = masks / masks.sum(-1, keepdims=True)
        return draw(p.cumsum(-1), masks, rng)


def draw(cdf: np.ndarray, masks: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One action per agent from its cumulative probabilities cdf (L, N, A): one uniform each; rounding at the top
    of the cdf falls back to the last allowed action."""
    u = rng.random(cdf.shape[:2])
    a = (u[..., None] >= cdf).sum(-1)
    return np.minimum(a, cdf.shape[-1] - 1 - np.argmax(masks[..., ::-1], -1))


def visitation_states(env: Env, pol, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``count`` exact draws of s ~ nu_pi and their masks: T ~ Geometric(1-gamma) on {0,1,..}, s_T of a rollout from
    zeta (env.reset). An episode that ends within its first T steps is redrawn (new T, new episode): the draw is then
    exact for the discounted visitation measure of the episodic task, normalised (docs/environments.md). In waves of
    ``env.max_lanes`` lanes (the path network: one); the lanes of the last wave are left at their s_T (the restart
    chain goes on from lane 0 of a draw of one)."""
    wave = count if env.max_lanes is None else max(1, min(count, env.max_lanes))
    states, masks = [], []
    for lo in range(0, count, wave):
        lanes = np.arange(min(wave, count - lo))
        left = rng.geometric(1.0 - env.gamma, size=len(lanes)) - 1
        env.reset(lanes, rng)
        while True:
            go = np.flatnonzero(left > 0)
            if not len(go):
                break
            a = pol.act(env.states(go), env.masks(go), rng)
            ended = env.step(go, a).ended
            left[go] -= 1
            if ended.any():  # s_T must be a state of the episode before its end: draw this lane again
                cut = go[ended]
                left[cut] = rng.geometric(1.0 - env.gamma, size=len(cut)) - 1
                env.reset(cut, rng)
        states.append(env.states(lanes))
        masks.append(env.masks(lanes))
    return (states[0], masks[0]) if len(states) == 1 else (np.concatenate(states), np.concatenate(masks))


@dataclass(frozen=True)
class CriticBatch:
    s: np.ndarray  # (T_c, D) states of z
    a: np.ndarray  # (T_c, N) actions of z
    s2: np.ndarray  # (T_c, D) states of z'
    a2: np.ndarray  # (T_c, N) actions of z' (0 after the episode's end: not read)
    r: np.ndarray  # (T_c, N) reward of every agent for z (private: agent i gets column i-1)
    done: np.ndarray  # (T_c,) bool: the episode ended with this transition (its TD target has no bootstrap term)


def restart_chain(env: Env, pol, T_c: int, rng: np.random.Generator) -> CriticBatch:
    """T_c consecutive transitions (z, r(z), z') of the restart chain (stationary from its first draw): from z' go on
    with probability gamma, else restart from zeta; always restart after an episode's last transition."""
    n, lane = env.n_agents, np.zeros(1, dtype=np.int64)
    out = {k: np.empty((T_c, env.state_dim)) for k in ("s", "s2")} | \
        {k: np.empty((T_c, n), dtype=np.int64) for k in ("a", "a2")}
    r_all, done = np.empty((T_c, n)), np.zeros(T_c, dtype=bool)
    s, m = visitation_states(env, pol, 1, rng)
    a = pol.act(s, m, rng)
    for t in range(T_c):
        step = env.step(lane, a)
        s2, ended = env.states(lane), bool(step.ended[0])
        a2 = np.zeros((1, n), dtype=np.int64) if ended else pol.act(s2, env.masks(lane), rng)
        out["s"][t], out["a"][t], out["s2"][t], out["a2"][t], r_all[t], done[t] = s[0], a[0], s2[0], a2[0], \
            step.rewards[0], ended
        if not ended and rng.random() < env.gamma:
            s, a = s2, a2
        else:
            env.reset(lane, rng)
            s = env.states(lane)
            a = pol.act(s, env.masks(lane), rng)
    return CriticBatch(r=r_all, done=done, **out)


def actor_batch(env: Env, pol, size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """|B| draws z_b = (s_b, a_b) from the state-action visitation measure sigma_k, and the masks of the s_b."""
    s, m = visitation_states(env, pol, size, rng)
    return s, pol.act(s, m, rng), m


# ---- Monte Carlo ------------------------------------------------------------------------------
@dataclass(frozen=True)
class MCEstimate:
    J: float
    half_width: float  # 95% normal confidence half-width
    episodes: int

    @property
    def interval(self) -> tuple[float, float]:
        return self.J - self.half_width, self.J + self.half_width


def monte_carlo_J(env: Env, pol, rng: np.random.Generator, episodes: int = 2000, tol: float = 1e-10) -> MCEstimate:
    """Unbiased rollouts of ``pol`` from zeta, each to its episode's end, truncated when gamma^t < tol (bias < tol
    max |r|); ``env.max_lanes`` episodes at a time (the path network: all at once)."""
    g = env.gamma
    horizon = int(math.ceil(math.log(tol) / math.log(g)))
    wave = episodes if env.max_lanes is None else max(1, min(episodes, env.max_lanes))
    ret = np.zeros(episodes)
    for lo in range(0, episodes, wave):
        lanes = np.arange(min(wave, episodes - lo))
        env.reset(lanes, rng)
        live, part, disc = np.ones(len(lanes), dtype=bool), ret[lo:lo + len(lanes)], 1.0
        for _ in range(horizon):
            live &= ~env.settled(lanes)
            if not live.any():
                break
            go = lanes[live]
            step = env.step(go, pol.act(env.states(go), env.masks(go), rng))
            part[live] += disc * step.rewards.mean(1)
            disc *= g
    ret *= 1 - g
    hw = 1.96 * ret.std(ddof=1) / math.sqrt(episodes) if episodes > 1 else math.inf
    return MCEstimate(float(ret.mean()), float(hw), episodes)
