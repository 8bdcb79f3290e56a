"""The PettingZoo adapter: any ``ParallelEnv`` with discrete actions behind the environment protocol (dnpg.model.env).

``[env] kind = "pettingzoo"``, ``factory = "module:callable"`` (imported with PYTHONPATH and the current directory on
the path), ``kwargs`` passed to it. Agents are numbered in ``possible_agents`` order. The global state is the env's
``state()`` (``state = "state"``, the default where the env has one) or its agents' observations concatenated
(``"observations"``). Each lane is one instance of the env; ``reset`` seeds every lane's episode with a seed drawn
from dnpg's stream. An agent that is done before the others is absorbing: reward 0, the single action 0, its part of
an ``"observations"`` state frozen at its last observation. Action masks come from ``infos[agent]["action_mask"]``
or a dict observation's ``"action_mask"``.

Refused with one line (:class:`dnpg.errors.UserError` while checking, :class:`dnpg.model.env.EnvError` mid-run): a
factory that does not import or is not callable, an env that is not a ParallelEnv, actions that are not
``Discrete`` (Box, MultiDiscrete, ...), agents that join within an episode, NaN or inf in the state or a reward.
"""
from __future__ import annotations

import importlib
import math
import os
import sys
from typing import Any

import numpy as np

from dnpg.errors import UserError
from dnpg.model.env import EnvError, StepOut

MAX_LANES = 16  # env instances at once: the samplers' lockstep batch (an MPE2 instance holds a 2 MB pygame surface)


def load_factory(factory: str):
    """The callable named by ``"module:callable"`` (attributes may be dotted)."""
    mod_name, _, attr = factory.partition(":")
    if os.getcwd() not in sys.path:  # the rule of docs/environments.md: PYTHONPATH and the current directory
        sys.path.append(os.getcwd())
    try:
        obj: Any = importlib.import_module(mod_name)
    except Exception as e:  # ImportError, or anything the module raises while importing
        raise UserError(f"env.factory {factory!r}: module {mod_name!r} does not import ({type(e).__name__}: "
                        f"{str(e).splitlines()[0] if str(e) else ''})") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise UserError(f"env.factory {factory!r}: module {mod_name!r} has no {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise UserError(f"env.factory {factory!r}: {attr!r} is a {type(obj).__name__}, not callable")
    return obj


def _discrete(space, agent: str) -> tuple[int, int]:
    """(n, start) of a Discrete action space; anything else is refused."""
    from gymnasium import spaces
    if isinstance(space, spaces.Discrete):
        return int(space.n), int(space.start)
    what = {spaces.Box: "continuous (Box)", spaces.MultiDiscrete: "multi-discrete (MultiDiscrete)",
            spaces.MultiBinary: "multi-binary (MultiBinary)"}.get(type(space), type(space).__name__)
    raise UserError(f"env: agent {agent!r} has {what} actions; dnpg takes Discrete action spaces only")


def _mask(obs, info, n: int, agent: str) -> np.ndarray | None:
    m = info.get("action_mask") if isinstance(info, dict) else None
    if m is None and isinstance(obs, dict):
        m = obs.get("action_mask")
    if m is None:
        return None
    m = np.asarray(m).reshape(-1)
    if m.shape != (n,):
        raise EnvError(f"agent {agent!r}: an action mask of {m.size} entries for {n} actions")
    return m.astype(bool)


def _flat(obs, agent: str) -> np.ndarray:
    if isinstance(obs, dict):
        if "observation" not in obs:
            raise EnvError(f"agent {agent!r}: a dict observation without an 'observation' entry")
        obs = obs["observation"]
    try:
        return np.asarray(obs, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise EnvError(f"agent {agent!r}: an observation that is not an array of numbers") from None


class PettingZooEnv:
    """Lanes of a PettingZoo ParallelEnv: the protocol of dnpg.model.env."""

    def __init__(self, factory: str, kwargs: dict, gamma: float, state: str | None = None, max_lanes: int = MAX_LANES):
        from pettingzoo.utils.env import AECEnv, ParallelEnv
        self.factory_name, self.kwargs, self.gamma = factory, dict(kwargs), gamma
        self.make = load_factory(factory)
        self.max_lanes = max_lanes
        first = self._build()
        if not isinstance(first, ParallelEnv):
            hint = " (an AECEnv: wrap it with pettingzoo.utils.conversions.aec_to_parallel)" \
                if isinstance(first, AECEnv) else ""
            raise UserError(f"env.factory {factory!r} returned a {type(first).__name__}, not a PettingZoo "
                            f"ParallelEnv{hint}")
        self.agents = list(first.possible_agents)
        if not self.agents:
            raise UserError(f"env.factory {factory!r}: the env has no possible_agents")
        spaces = [_discrete(first.action_space(a), a) for a in self.agents]
        self.n_actions = np.array([n for n, _ in spaces], dtype=np.int64)
        self.offset = [s for _, s in spaces]
        self.n_agents, self.a_max = len(self.agents), int(self.n_actions.max())
        self.envs = [first]
        self.lane: list[dict] = [{}]
        self.mode = state
        self.has_masks = False
        try:
            out = first.reset(seed=0)  # fixes the state's source and size (no draw from dnpg's streams)
        except Exception as e:
            raise UserError(f"env.reset raised {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}") \
                from None
        try:
            self._begin(0, out)
        except EnvError as e:
            raise UserError(f"env: {e}") from None
        self.state_dim = len(self.lane[0]["state"])

    # ---- building and checking -----------------------------------------------------------
    def _build(self):
        try:
            return self.make(**self.kwargs)
        except UserError:
            raise
        except Exception as e:
            raise UserError(f"env.factory {self.factory_name!r} raised {type(e).__name__}: "
                            f"{str(e).splitlines()[0] if str(e) else ''}") from None

    def _state(self, k: int, env, obs: dict) -> np.ndarray:
        lane = self.lane[k]
        if self.mode is None:  # the env's state() where it has one, else the observations
            try:
                env.state()
                self.mode = "state"
            except (NotImplementedError, AttributeError):
                self.mode = "observations"
        if self.mode == "state":
            try:
                s = np.asarray(env.state(), dtype=np.float64).reshape(-1)
            except (NotImplementedError, AttributeError):
                raise UserError('env: state = "state", but the env has no state(); use state = "observations"') \
                    from None
        else:
            last = lane.setdefault("obs", {})
            for a in self.agents:
                if a in obs:
                    last[a] = _flat(obs[a], a)
            if len(last) != self.n_agents:
                raise EnvError(f"no observation of {sorted(set(self.agents) - set(last))} at the episode's start")
            s = np.concatenate([last[a] for a in self.agents])
        if not np.isfinite(s).all():
            raise EnvError("the env's state holds NaN or inf")
        if hasattr(self, "state_dim") and len(s) != self.state_dim:
            raise EnvError(f"the env's state changed size: {len(s)} floats, {self.state_dim} before")
        return s

    def _begin(self, k: int, reset_out) -> None:
        env = self.envs[k]
        obs, infos = reset_out if isinstance(reset_out, tuple) and len(reset_out) == 2 else (reset_out, {})
        if list(env.agents) != self.agents:
            raise EnvError(f"the episode started with agents {list(env.agents)}, not possible_agents {self.agents}: "
                           "agents that join within an episode are not supported")
        self.lane[k] = {"active": [True] * self.n_agents, "over": False, "obs": {}}
        self.lane[k]["state"] = self._state(k, env, obs)
        self.lane[k]["mask"] = self._masks(obs, infos or {})

    def _masks(self, obs: dict, infos: dict) -> np.ndarray:
        out = np.zeros((self.n_agents, self.a_max), dtype=bool)
        for j, a in enumerate(self.agents):
            if a not in obs:  # done: absorbing, action 0
                out[j, 0] = True
                continue
            m = _mask(obs[a], infos.get(a, {}), int(self.n_actions[j]), a)
            if m is None:
                out[j, :self.n_actions[j]] = True
            else:
                if not m.any():
                    raise EnvError(f"agent {a!r}: an action mask that allows no action")
                self.has_masks = True
                out[j, :self.n_actions[j]] = m
        return out

    # ---- the protocol ----------------------------------------------------------------------
    def _lane_env(self, k: int):
        while k >= len(self.envs):
            self.envs.append(self._build())
            self.lane.append({})
        return self.envs[k]

    def reset(self, lanes: np.ndarray, rng: np.random.Generator) -> None:
        seeds = rng.integers(0, 2 ** 31 - 1, size=len(lanes))
        for k, seed in zip(lanes.tolist(), seeds.tolist()):
            if k >= self.max_lanes:
                raise ValueError(f"lane {k}: at most {self.max_lanes} lanes")
            env = self._lane_env(k)
            try:
                out = env.reset(seed=int(seed))
            except EnvError:
                raise
            except Exception as e:
                raise EnvError(f"env.reset raised {type(e).__name__}: {e}") from None
            self._begin(k, out)

    def states(self, lanes: np.ndarray) -> np.ndarray:
        return np.stack([self.lane[k]["state"] for k in lanes.tolist()]) if len(lanes) \
            else np.empty((0, self.state_dim))

    def masks(self, lanes: np.ndarray) -> np.ndarray:
        return np.stack([self.lane[k]["mask"] for k in lanes.tolist()]) if len(lanes) \
            else np.empty((0, self.n_agents, self.a_max), dtype=bool)

    def settled(self, lanes: np.ndarray) -> np.ndarray:
        return np.array([self.lane[k]["over"] for k in lanes.tolist()], dtype=bool)

    def step(self, lanes: np.ndarray, actions: np.ndarray) -> StepOut:
        L, n = len(lanes), self.n_agents
        r, term, trunc = np.zeros((L, n)), np.zeros((L, n), dtype=bool), np.zeros((L, n), dtype=bool)
        for row, k in enumerate(lanes.tolist()):
            lane, env = self.lane[k], self.envs[k]
            if lane["over"]:
                raise ValueError(f"lane {k}: its episode ended; reset it first")
            act = {a: int(actions[row, j]) + self.offset[j] for j, a in enumerate(self.agents) if lane["active"][j]}
            try:
                obs, rew, te, tr, infos = env.step(act)
            except EnvError:
                raise
            except Exception as e:
                raise EnvError(f"env.step raised {type(e).__name__}: {e}") from None
            now = set(env.agents)
            for j, a in enumerate(self.agents):
                if not lane["active"][j]:
                    term[row, j] = True  # done before: absorbing, reward 0
                    if a in now:
                        raise EnvError(f"agent {a!r} came back within an episode: agents that join within an "
                                       "episode are not supported")
                    continue
                if a not in rew:
                    raise EnvError(f"env.step gave no reward for agent {a!r}")
                v = float(rew[a])
                if not math.isfinite(v):
                    raise EnvError(f"the reward of agent {a!r} is {v}")
                r[row, j] = v
                term[row, j], trunc[row, j] = bool(te.get(a, False)), bool(tr.get(a, False))
                if a not in now:  # gone from env.agents: done from here on
                    lane["active"][j] = False
                    if not (term[row, j] or trunc[row, j]):
                        term[row, j] = True
            if now - set(self.agents):
                raise EnvError(f"agents {sorted(now - set(self.agents))} are not in possible_agents: agents that "
                               "join within an episode are not supported")
            lane["over"] = not any(lane["active"])
            if not lane["over"]:
                lane["state"] = self._state(k, env, obs)
                lane["mask"] = self._masks({a: obs.get(a) for a in self.agents
                                            if lane["active"][self.agents.index(a)]}, infos or {})
            else:  # the final state (read by nobody but a transition's s'); action 0 for everyone
                if self.mode == "state":
                    try:
                        lane["state"] = self._state(k, env, obs)
                    except (NotImplementedError, AttributeError, UserError):
                        pass
                lane["mask"] = np.zeros((n, self.a_max), dtype=bool)
                lane["mask"][:, 0] = True
        return StepOut(r, term, trunc)

    # ---- the spec ----------------------------------------------------------------------------
    def check(self, spec) -> None:
        """The live env against the spec the agents' features were built from (config.toml): one line, exit 2."""
        got = {"agents": self.agents, "n_actions": self.n_actions.tolist(), "state_dim": self.state_dim}
        want = {"agents": list(spec.agents), "n_actions": list(spec.n_actions), "state_dim": spec.state_dim}
        if got["state_dim"] != want["state_dim"]:
            raise UserError(f"env: a state of {got['state_dim']} floats, but the features expect {want['state_dim']} "
                            "(the env spec in config.toml is not this env's)")
        for key in ("agents", "n_actions"):
            if got[key] != want[key]:
                raise UserError(f"env: {key} {got[key]}, but the env spec in config.toml says {want[key]}")

    @classmethod
    def for_problem(cls, problem, lanes: int | None = None) -> "PettingZooEnv":
        cfg = problem.scenario.env
        env = cls(cfg.factory, cfg.kwargs, cfg.gamma, cfg.state, max_lanes=lanes or MAX_LANES)
        env.check(cfg.spec)
        return env
