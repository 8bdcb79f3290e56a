"""Scenario configuration: pydantic models for every section of a scenario TOML file.

A file with only ``[env]`` is valid; every other section has the defaults documented here
(they are the settings that reach the learning targets of ``bench/learning.py``).
"""
from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import tomli_w
from pydantic import (BaseModel, ConfigDict, Discriminator, Field, Tag, ValidationError, field_validator,
                      model_validator)

from dnpg.errors import UserError
from dnpg.tomlfile import read_toml


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class EnvConfig(_Section):
    """The path network (the paper, Section VI-A), ``kind = "path"`` (the default). Exactly these keys."""

    kind: Literal["path"] = Field("path", description='the environment: "path" (this network) or "pettingzoo"')
    nodes: list[str] = Field(description="node names of the directed acyclic path network")
    edges: list[tuple[str, str]] = Field(
        description="directed edges [from, to]; a node's outgoing edges in this order are its actions 1..k (0 = stay)")
    destination: str = Field(description="the absorbing destination node")
    starts: list[str] = Field(description="start node of each robot; fixes N (robots are numbered 1..N)")
    gamma: float = Field(0.9, description="discount factor, in (0, 1)")
    r_cost: float = Field(0.5, description="cost of every step before the destination")
    r_collision: float = Field(0.5, description="collision penalty scale: p/N * r_collision when p >= 2 share an edge")

    @field_validator("gamma")
    @classmethod
    def _gamma(cls, v: float) -> float:
        if not 0.0 < v < 1.0:
            raise ValueError(f"gamma must be in (0, 1), got {v}")
        return v

    @model_validator(mode="after")
    def _graph(self) -> "EnvConfig":
        names = set(self.nodes)
        if len(names) != len(self.nodes):
            raise ValueError("nodes: duplicate node name")
        for a, b in self.edges:
            for n in (a, b):
                if n not in names:
                    raise ValueError(f"edges: unknown node {n!r} in edge [{a!r}, {b!r}]")
            if a == b:
                raise ValueError(f"edges: self-loop on {a!r} (staying is action 0, not an edge)")
        if len(set(self.edges)) != len(self.edges):
            raise ValueError("edges: duplicate edge")
        if self.destination not in names:
            raise ValueError(f"destination: unknown node {self.destination!r}")
        if not self.starts:
            raise ValueError("starts: need at least one robot")
        for s in self.starts:
            if s not in names:
                raise ValueError(f"starts: start node {s!r} does not exist")
        out: dict[str, list[str]] = {n: [] for n in self.nodes}
        for a, b in self.edges:
            out[a].append(b)
        if out[self.destination]:
            raise ValueError(f"edges: destination {self.destination!r} must have no outgoing edge")
        # cycle check (iterative DFS colouring)
        colour = {n: 0 for n in self.nodes}
        for root in self.nodes:
            if colour[root]:
                continue
            stack = [(root, iter(out[root]))]
            colour[root] = 1
            while stack:
                node, it = stack[-1]
                nxt = next(it, None)
                if nxt is None:
                    colour[node] = 2
                    stack.pop()
                elif colour[nxt] == 1:
                    raise ValueError(f"edges: the network has a cycle through {nxt!r}")
                elif colour[nxt] == 0:
                    colour[nxt] = 1
                    stack.append((nxt, iter(out[nxt])))
        # destination reachable from every start
        for s in set(self.starts):
            seen, todo = {s}, [s]
            while todo:
                for b in out[todo.pop()]:
                    if b not in seen:
                        seen.add(b)
                        todo.append(b)
            if self.destination not in seen:
                raise ValueError(f"destination {self.destination!r} is unreachable from start node {s!r}")
        return self

    @property
    def n_agents(self) -> int:
        return len(self.starts)


class EnvSpec(_Section):
    """What every process needs to know of a PettingZoo env without importing it: sizes and the feature scaling.
    Computed by dnpg (``dnpg.envs.probe``: a seeded probe of the env) and written into the run's config.toml."""

    agents: list[str] = Field(description="the env's possible_agents, in order: agent i is agents[i-1]")
    n_actions: list[int] = Field(description="Discrete action count of every agent")
    state_dim: int = Field(ge=1, description="length of the global state vector")
    masks: bool = Field(False, description="the env gives action masks (infos or observations 'action_mask')")
    center: list[float] = Field(description="per coordinate of the state: its mean under the probe")
    scale: list[float] = Field(description="per coordinate of the state: its spread under the probe (> 0)")
    reward_scale: float = Field(1.0, gt=0, description="max |r| seen by the probe (1 if none): rewards reach the "
                                "agents divided by it")
    probe: dict[str, int] = Field(default_factory=dict, description="how the probe ran (episodes, steps, seed)")

    @model_validator(mode="after")
    def _sizes(self) -> "EnvSpec":
        if not self.agents or len(self.n_actions) != len(self.agents):
            raise ValueError("spec: one action count per agent")
        if any(k < 1 for k in self.n_actions):
            raise ValueError("spec: every agent needs at least one action")
        if len(self.center) != self.state_dim or len(self.scale) != self.state_dim:
            raise ValueError("spec: center and scale need state_dim entries")
        if not all(v > 0 and v < float("inf") for v in self.scale):
            raise ValueError("spec: every scale must be positive and finite")
        return self


class PettingZooConfig(_Section):
    """A PettingZoo ``ParallelEnv`` with discrete actions (docs/environments.md), ``kind = "pettingzoo"``."""

    kind: Literal["pettingzoo"] = Field(description='"pettingzoo"')
    factory: str = Field(description='"module:callable" (importable from PYTHONPATH) returning a ParallelEnv')
    kwargs: dict[str, Any] = Field(default_factory=dict, description="keyword arguments of the factory")
    gamma: float = Field(0.9, description="discount factor, in (0, 1)")
    state: Literal["state", "observations"] | None = Field(
        None, description='the global state: "state" (the env\'s state(); the default where it has one) or '
                          '"observations" (the agents\' observations concatenated)')
    spec: EnvSpec | None = Field(None, description="written by dnpg (the probe's result): not for the user to set")

    @field_validator("gamma")
    @classmethod
    def _gamma(cls, v: float) -> float:
        return EnvConfig._gamma(v)

    @field_validator("factory")
    @classmethod
    def _factory(cls, v: str) -> str:
        mod, _, fn = v.partition(":")
        if not mod or not fn or not all(p.isidentifier() for p in mod.split(".") + fn.split(".")):
            raise ValueError(f'factory {v!r}: expected "module:callable", e.g. "mpe2.simple_spread_v4:parallel_env"')
        return v

    @property
    def n_agents(self) -> int:
        if self.spec is None:
            raise ValueError("the env spec is not known yet (dnpg probes the env first)")
        return len(self.spec.agents)


def _env_kind(v: Any) -> str:
    return v.get("kind", "path") if isinstance(v, dict) else getattr(v, "kind", "path")


AnyEnv = Annotated[Union[Annotated[EnvConfig, Tag("path")], Annotated[PettingZooConfig, Tag("pettingzoo")]],
                   Discriminator(_env_kind, custom_error_type="env_kind",
                                 custom_error_message='kind must be "path" or "pettingzoo"')]


class ModelConfig(_Section):
    """Critic and actor networks (Section IV-A)."""

    m: int = Field(16, ge=1, description="neurons per block (the critic has m*N, each actor m)")
    p: float = Field(0.55, description="output scale exponent, (mN)^-p, with 1/2 < p < 1")
    B: float = Field(200.0, gt=0, description="projection radius; every block stays within B/sqrt(N) of its init")
    features: str = Field("auto", description="feature map phi_i(s, a_i) (registry in dnpg.model.features); auto: "
                          "onehot-centered while the critic's W_i (N x m x d floats) fits in 1 MiB, else onehot; "
                          "vector-split for a vector state (any env but the path network)")

    @field_validator("p")
    @classmethod
    def _p(cls, v: float) -> float:
        if not 0.5 < v < 1.0:
            raise ValueError(f"p must be in (1/2, 1), got {v}")
        return v


class CriticConfig(_Section):
    """Distributed critic step (eq. 28)."""

    T_c: int = Field(100, ge=1, description="consensus TD steps per round")
    eta_c: float = Field(1.0, gt=0, description="critic step size (constant schedule) or its scale (theory schedule)")
    schedule: Literal["constant", "theory"] = Field(
        "constant", description="constant eta_c, or eta_c*(1-gamma)/(24 sqrt(t+1)) as in the paper's theorem")
    warm_start: bool = Field(True, description="round k starts from W_i(T_c) of round k-1 (false: from W'(0))")


class ActorConfig(_Section):
    """Decentralized actor step (eqs. 30, 31)."""

    eta_a: float = Field(16000.0, gt=0, description="actor step size")
    batch: int = Field(64, ge=1, description="|B|, samples from the visitation measure per round")
    warmup: int = Field(20, ge=0, description="rounds at the start with the critic step only (theta unchanged)")
    estimator: Literal["paper", "baseline", "expected"] = Field(
        "baseline", description="paper: Q_i * grad log pi_i; baseline: subtract E_{a_i'~pi_i} Q_i(s, a_i', a_-i); "
        "expected: sum over agent i's actions a of pi_i(a) (Q_i(s, a, a_-i) - V) grad log pi_i(a)")
    entropy: float = Field(0.01, ge=0, description="tau_0, initial temperature of the entropy bonus tau_k grad H(pi_i) "
                           "added to the actor gradient (0: the paper's actor step exactly; docs/learning.md)")
    entropy_anneal: float = Field(0.6, gt=0, le=1, description="K_tau as a fraction of train.rounds: tau_k anneals "
                                  "linearly from tau_0 to 0 over the first round(entropy_anneal * train.rounds) rounds")


class TopologyConfig(_Section):
    """Time-varying communication graphs (Assumption 1)."""

    kind: Literal["matchings", "ring", "complete", "file"] = Field(
        "matchings", description="alternating perfect matchings (default), ring, complete, or an explicit file")
    file: str | None = Field(None, description="topology TOML (kind = 'file'); relative to the scenario file")
    isolate: list[int] = Field(default_factory=list, description="agents (1..N) cut from every graph, whole run")
    window: int | None = Field(None, ge=1, description="D for the uniform strong connectivity check (default: period)")
    strict: bool = Field(True, description="fail (not only warn) when the schedule is not connected over D")

    @model_validator(mode="after")
    def _file(self) -> "TopologyConfig":
        if self.kind == "file" and not self.file:
            raise ValueError("kind = 'file' needs file = '...'")
        return self


class TrainConfig(_Section):
    """Rounds, seed and the evaluation cadence (docs/environments.md: the cost of a Monte Carlo J)."""

    rounds: int = Field(1000, ge=0, description="K, rounds of Algorithm 1")
    seed: int = Field(0, ge=0, description="seed of every RNG stream (init, samplers)")
    eval_every: int | None = Field(None, ge=1, description="evaluate J every this many rounds (always the first and "
                                   "the last); default: 1 where J is exact, K // 10 for a Monte Carlo J")
    grad_every: int = Field(10, ge=1, description="also compute ||grad J|| exactly every this many rounds (and the last)")
    mc_episodes: int = Field(2000, ge=2, description="Monte Carlo episodes per J estimate (worlds too large to "
                             "enumerate); with the default eval_every, the rounds between the first and the last get "
                             "a quarter of them (at least 100)")


class BaselineConfig(_Section):
    """Centralized exact tabular softmax policy gradient (Mei et al. 2020), ``dnpg baseline``."""

    eta: float = Field(200.0, gt=0, description="step size of exact gradient ascent on the tabular logits")
    rounds: int | None = Field(None, ge=0, description="iterations (default: train.rounds)")


class RuntimeConfig(_Section):
    """Distributed runtime (dnpg run); ignored by dnpg sim."""

    step_timeout_s: float = Field(10.0, gt=0, description="deadline for a neighbour's W_j(t)")
    round_timeout_s: float = Field(60.0, gt=0, description="deadline for a round's reports")
    start_timeout_s: float = Field(60.0, gt=0, description="deadline for every process to announce itself")
    lease_s: float = Field(2.0, gt=0, description="Zenoh lease: a frozen process counts as dead after this long")
    resend_s: float = Field(2.0, gt=0, description="a round with no progress for this long is re-requested (Resend)")
    dead_timeout_s: float = Field(120.0, gt=0,
                                  description="dnpg run fails when the router, coordinator or envserver stays dead this long")


PROCESS_FAULTS = ("kill", "restart", "freeze", "thaw")


class Fault(_Section):
    """One entry of ``[[faults]]``: at the start of round ``round``, do ``action`` to ``agents``.

    kill / restart / freeze / thaw act on OS processes (``dnpg run`` does them: SIGKILL, start again, SIGSTOP,
    SIGCONT; ``target`` may name the router, coordinator or envserver instead of agents); isolate / heal change the
    graph at that round boundary (the coordinator applies them). The paper's whole-run isolation is isolate at round 0.
    """

    round: int = Field(ge=0, description="round at whose start the fault happens")
    action: Literal["kill", "restart", "freeze", "thaw", "isolate", "heal"]
    agents: list[int] = Field(default_factory=list, description="agent ids (1..N)")
    target: Literal["agents", "router", "coordinator", "envserver"] = Field(
        "agents", description="kill / restart: which process (default: the listed agents)")
    until: int | None = Field(None, ge=1, description="isolate: heal again at the start of this round")
    after_s: float = Field(0.0, ge=0, le=600, description="kill / restart / freeze / thaw: this long after the run "
                           "reached the round (e.g. a router restart: its rounds stand still while it is down)")

    @model_validator(mode="after")
    def _check(self) -> "Fault":
        if self.target == "agents" and not self.agents:
            raise ValueError(f"{self.action} at round {self.round}: no agents listed")
        if self.target != "agents" and self.action not in PROCESS_FAULTS:
            raise ValueError(f"{self.action}: only kill / restart / freeze / thaw take target = {self.target!r}")
        if self.after_s and self.action not in PROCESS_FAULTS:
            raise ValueError(f"after_s: only for kill / restart / freeze / thaw, not {self.action}")
        if self.until is not None and (self.action != "isolate" or self.until <= self.round):
            raise ValueError(f"until = {self.until}: only for isolate, and after round {self.round}")
        return self


class Scenario(_Section):
    env: AnyEnv
    model: ModelConfig = Field(default_factory=ModelConfig)
    critic: CriticConfig = Field(default_factory=CriticConfig)
    actor: ActorConfig = Field(default_factory=ActorConfig)
    topology: TopologyConfig = Field(default_factory=TopologyConfig)
    train: TrainConfig = Field(default_factory=TrainConfig)
    baseline: BaselineConfig = Field(default_factory=BaselineConfig)
    runtime: RuntimeConfig = Field(default_factory=RuntimeConfig)
    faults: list[Fault] = Field(default_factory=list, description="[[faults]]: kill / restart / isolate / heal at given rounds")
    name: str = Field("scenario", description="scenario name (defaults to the file stem)")
    base_dir: str = Field(".", description="directory the scenario was loaded from (for relative paths)")

    @model_validator(mode="after")
    def _cross(self) -> "Scenario":
        if self.env.kind == "pettingzoo" and self.env.spec is None:
            return self  # N is known once the env is probed (dnpg.envs.resolve), then checked again
        n = self.env.n_agents
        for i in self.topology.isolate:
            if not 1 <= i <= n:
                raise ValueError(f"topology.isolate: unknown agent id {i} (agents are 1..{n})")
        for f in self.faults:
            for i in f.agents:
                if not 1 <= i <= n:
                    raise ValueError(f"faults: {f.action} at round {f.round}: unknown agent id {i} (agents are 1..{n})")
        return self

    @property
    def n_agents(self) -> int:
        return self.env.n_agents

    def to_toml(self) -> str:
        data = self.model_dump(mode="json", exclude_none=True)
        return tomli_w.dumps(data)


def _format_error(err: ValidationError, source: str) -> str:
    e = err.errors()[0]
    loc = [str(x) for x in e["loc"]]
    if loc[:1] == ["env"] and loc[1:2] in (["path"], ["pettingzoo"]):
        loc = loc[:1] + loc[2:]  # the env's kind is the tag of a union, not a key of the file
    loc = ".".join(loc)
    msg = e["msg"].removeprefix("Value error, ")
    return f"{source}: {loc + ': ' if loc else ''}{msg}"


def parse_override(text: str) -> tuple[list[str], Any]:
    """``section.key=value`` with the value parsed as TOML (bare words are strings)."""
    if "=" not in text:
        raise UserError(f"--set {text!r}: expected section.key=value")
    key, raw = text.split("=", 1)
    path = [p for p in key.strip().split(".") if p]
    if not path:
        raise UserError(f"--set {text!r}: empty key")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return path, value


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    for text in overrides:
        path, value = parse_override(text)
        node = data
        for p in path[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise UserError(f"--set {text!r}: {p!r} is not a section")
        node[path[-1]] = value
    return data


def scenario_from_dict(data: dict, source: str, overrides: list[str] = ()) -> Scenario:
    data = apply_overrides(dict(data), list(overrides))
    try:
        return Scenario.model_validate(data)
    except ValidationError as err:
        raise UserError(_format_error(err, source)) from None



def load_scenario(path: str | Path, overrides: list[str] = ()) -> Scenario:
    """Read and validate a scenario file; any problem is a one-line UserError."""
    path = Path(path)
    data = read_toml(path, "scenario")
    data.setdefault("name", path.stem)
    data.setdefault("base_dir", str(path.parent.resolve()))
    return scenario_from_dict(data, str(path), overrides)
