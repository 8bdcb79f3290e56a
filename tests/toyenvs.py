"""Small PettingZoo envs written for the tests of the adapter (tests/test_envs_adapter.py): factories named
"tests.toyenvs:..." in scenario files, as a user names theirs.

``corridor``: agents walk a line 0..L (actions 0 stay, 1 left, 2 right; "left" masked at 0 through
``infos[agent]["action_mask"]``); an agent that reaches L is terminated and leaves ``env.agents`` (the others go
on); every agent pays 1 per step it is on the line, agent j also 0.5 when it shares a cell with another (so the
rewards differ). The episode is truncated after ``horizon`` steps. ``state()`` is every agent's position (an agent
that is done stays at L) and the step count: 1 + N floats. Options make it misbehave for the bad-input tests.
"""
from __future__ import annotations

import functools

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import AECEnv, ParallelEnv


class Corridor(ParallelEnv):
    metadata = {"name": "corridor_v0", "render_modes": []}

    def __init__(self, n: int = 2, length: int = 3, horizon: int = 8, actions: str = "discrete",
                 nan_after: int | None = None, nan_in: str = "state", join: bool = False, no_state: bool = False,
                 big_state: bool = False):
        self.n, self.L, self.horizon = n, length, horizon
        self.possible_agents = [f"walker_{j}" for j in range(n)]
        self.agents: list[str] = []
        self.kind, self.nan_after, self.nan_in, self.join = actions, nan_after, nan_in, join
        self.no_state, self.big_state = no_state, big_state
        self.resets = 0
        self.pos = np.zeros(n, dtype=np.int64)
        self.t = 0
        self.rng = np.random.default_rng(0)

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent):
        if self.kind == "box":
            return spaces.Box(-1.0, 1.0, shape=(2,))
        if self.kind == "multidiscrete":
            return spaces.MultiDiscrete([3, 2])
        return spaces.Discrete(3)

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent):
        return spaces.Box(0.0, float(self.L), shape=(2,), dtype=np.float64)

    def state(self):
        if self.no_state:
            raise NotImplementedError
        s = np.concatenate([self.pos.astype(np.float64), [float(self.t)]])
        if self.big_state and self.resets > 3:
            s = np.concatenate([s, [0.0]])
        if self.nan_in == "state" and self.nan_after is not None and self.resets > self.nan_after and self.t >= 2:
            s[0] = np.nan
        return s

    def _obs(self):
        return {a: np.array([float(self.pos[j]), float(self.t)]) for j, a in enumerate(self.possible_agents)
                if a in self.agents}

    def _infos(self):
        return {a: {"action_mask": np.array([1, int(self.pos[j] > 0), 1], dtype=np.int8)}
                for j, a in enumerate(self.possible_agents) if a in self.agents}

    def reset(self, seed=None, options=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.resets += 1
        self.pos = self.rng.integers(0, self.L, size=self.n)  # a random start (zeta is not a point mass here)
        self.t = 0
        self.agents = self.possible_agents[1:] if self.join else self.possible_agents[:]
        return self._obs(), self._infos()

    def step(self, actions):
        self.t += 1
        rewards, term, trunc = {}, {}, {}
        for j, a in enumerate(self.possible_agents):
            if a in self.agents:
                k = int(actions[a])
                self.pos[j] = min(self.L, max(0, self.pos[j] + (k == 2) - (k == 1)))
        for j, a in enumerate(self.possible_agents):
            if a not in self.agents:
                continue
            shared = sum(1 for i, b in enumerate(self.possible_agents) if b in self.agents and i != j
                         and self.pos[i] == self.pos[j])
            rewards[a] = -1.0 - (0.5 * (j + 1) if shared else 0.0)
            if self.nan_in == "reward" and self.nan_after is not None and self.resets > self.nan_after:
                rewards[a] = float("nan")
            term[a] = bool(self.pos[j] == self.L)
            trunc[a] = self.t >= self.horizon and not term[a]
        obs, infos = self._obs(), self._infos()
        self.agents = [a for a in self.agents if not (term[a] or trunc[a])]
        if self.join and self.t == 2 and self.possible_agents[0] not in self.agents:
            self.agents = [self.possible_agents[0]] + self.agents  # joins within the episode
        return obs, rewards, term, trunc, infos


def corridor(**kw) -> Corridor:
    return Corridor(**kw)


class TurnBased(AECEnv):
    """An AECEnv (not a ParallelEnv): refused."""
    metadata = {"name": "turns_v0"}
    possible_agents = ["a"]


def aec_env() -> TurnBased:
    return TurnBased()


def not_an_env() -> dict:
    return {"agents": ["a"]}


def raises(**kw):
    raise RuntimeError("the simulator could not start")


NOT_CALLABLE = 3
