"""The paper's world as a PettingZoo ``ParallelEnv``: train on it with RLlib, BenchMARL, CleanRL, ... (the other
direction of dnpg.envs.pettingzoo).

    from dnpg.envs.export import parallel_env
    env = parallel_env(scenario="scenarios/path-3-2-1.toml")      # or the [env] keys: nodes=..., edges=..., ...
    obs, infos = env.reset(seed=0)

Agents ``robot_1`` .. ``robot_N``. Every robot observes the global state: a dict with ``"observation"``, the robots'
node indices (float64, N) in the order of ``nodes``, and ``"action_mask"`` (int8, A_max): action 0 stays, action k
takes the node's k-th outgoing edge. ``state()`` is the same vector. Rewards are the paper's (dnpg.model.world); a
robot that reaches the destination is terminated (it would get 0 for ever: absorbing); the episode ends when every
robot is there, or after ``max_steps`` steps (truncation; default: never). An action the mask forbids is "stay".
Through the adapter (``[env] kind = "pettingzoo"``, ``factory = "dnpg.envs.export:parallel_env"``) its Monte Carlo J
equals the native world's exact J (tests/test_envs_path.py).
"""
from __future__ import annotations

import functools

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv

from dnpg.model.config import EnvConfig, load_scenario
from dnpg.model.world import PathNetwork


class PathParallelEnv(ParallelEnv):
    metadata = {"name": "dnpg_path_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(self, cfg: EnvConfig, max_steps: int | None = None, render_mode: str | None = None):
        self.world = PathNetwork(cfg)
        self.max_steps, self.render_mode = max_steps, render_mode
        w = self.world
        self.possible_agents = [f"robot_{i}" for i in range(1, w.n_agents + 1)]
        self.agents: list[str] = []
        self.state_space = spaces.Box(0.0, float(w.n_nodes - 1), shape=(w.n_agents,), dtype=np.float64)
        self._obs_space = spaces.Dict({"observation": self.state_space,
                                       "action_mask": spaces.Box(0, 1, shape=(w.a_max,), dtype=np.int8)})
        self._act_space = spaces.Discrete(w.a_max)
        self.s = w.start.copy()
        self.t = 0

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent: str) -> spaces.Space:
        return self._act_space

    def state(self) -> np.ndarray:
        return self.s.astype(np.float64)

    def _obs(self) -> tuple[dict, dict]:
        valid = self.world.valid(self.s).astype(np.int8)  # (N, A)
        state = self.state()
        obs = {a: {"observation": state.copy(), "action_mask": valid[j]} for j, a in enumerate(self.possible_agents)
               if a in self.agents}
        return obs, {a: {"action_mask": obs[a]["action_mask"]} for a in obs}

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        self.s, self.t = self.world.start.copy(), 0  # zeta is a point mass: the seed changes nothing
        self.agents = self.possible_agents[:]
        return self._obs()

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        w, idx = self.world, {a: j for j, a in enumerate(self.possible_agents)}
        act = np.zeros(w.n_agents, dtype=np.int64)  # robots that are done (at the destination) stay
        for a in self.agents:
            k = int(actions.get(a, 0))
            act[idx[a]] = k if 0 <= k < w.n_actions[self.s[idx[a]]] else 0
        nxt, r = w.step(self.s, act)
        self.s, self.t = nxt, self.t + 1
        trunc = self.max_steps is not None and self.t >= self.max_steps
        rewards = {a: float(r[idx[a]]) for a in self.agents}
        terminations = {a: bool(self.s[idx[a]] == w.dest) for a in self.agents}
        truncations = {a: trunc and not terminations[a] for a in self.agents}
        self.agents = [a for a in self.agents if not (terminations[a] or truncations[a])]
        obs, infos = self._obs()
        done = {a for a in rewards if a not in self.agents}  # their last observation, as PettingZoo gives it
        state = self.state()
        valid = w.valid(self.s).astype(np.int8)
        for a in done:
            obs[a] = {"observation": state.copy(), "action_mask": valid[idx[a]]}
            infos[a] = {"action_mask": valid[idx[a]]}
        return obs, rewards, terminations, truncations, infos

    def render(self) -> None:
        return None

    def close(self) -> None:
        pass


def parallel_env(scenario: str | None = None, max_steps: int | None = None, **env) -> PathParallelEnv:
    """The path network of a scenario file's ``[env]`` (``scenario=PATH``), or of the ``[env]`` keys given here
    (nodes, edges, destination, starts, r_cost, r_collision)."""
    if scenario is not None:
        cfg = load_scenario(scenario).env
        if cfg.kind != "path":
            raise ValueError(f"{scenario}: not a path network")
    else:
        cfg = EnvConfig(**env)
    return PathParallelEnv(cfg, max_steps=max_steps)
