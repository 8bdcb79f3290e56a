"""Everything every process derives identically from a scenario: world, features, shared init."""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

from dnpg.model import networks as nw
from dnpg.model.config import Scenario
from dnpg.model.env import VectorWorld
from dnpg.model.features import AUTO, feature_dim, kind_of, names, resolve
from dnpg.errors import UserError
from dnpg.model.rng import stream
from dnpg.model.world import PathNetwork


@dataclass(frozen=True)
class Problem:
    scenario: Scenario

    @cached_property
    def world(self) -> PathNetwork | VectorWorld:
        """The path network, or an env's sizes and feature scaling (its spec: ``[env] kind = "pettingzoo"``)."""
        env = self.scenario.env
        if env.kind == "path":
            return PathNetwork(env)
        if env.spec is None:
            raise UserError("[env] kind = \"pettingzoo\": the env has not been probed (dnpg.envs.resolve)")
        return VectorWorld.of(env.spec, env.gamma)

    @property
    def n(self) -> int:
        return self.scenario.n_agents

    @cached_property
    def feature_name(self) -> str:
        """The feature map in use: ``model.features``, with ``"auto"`` resolved from the world's size."""
        name = self.scenario.model.features
        kind = kind_of(self.world)
        if name != AUTO and name not in names(kind):
            known = f"{AUTO}, {', '.join(names(kind))}"
            if name in names():
                raise UserError(f"model.features: {name!r} is not a feature map of {kind} states (known: {known})")
            raise UserError(f"model.features: unknown feature map {name!r} (known: {known})")
        return resolve(name, self.world, self.scenario.model.m)

    @cached_property
    def d(self) -> int:
        return feature_dim(self.feature_name, self.world)

    @cached_property
    def init(self) -> nw.Init:
        """b, W'(0) from the stream (seed, "init"): the same in every process."""
        m = self.scenario.model
        return nw.shared_init(self.n, m.m, self.d, m.p, m.B, stream(self.scenario.train.seed, "init"))

    @cached_property
    def schedule(self):
        from topologies.schedule import build_schedule
        return build_schedule(self.scenario.topology, self.n, self.scenario.base_dir)


def agent_neighbours(problem: Problem, i: int) -> list[int]:
    """Every agent whose W agent i mixes in some graph of the schedule (none if isolated for the whole run)."""
    cut = set(problem.scenario.topology.isolate)  # isolated for the whole run: no link at all
    if i in cut:
        return []
    return sorted({j for g in problem.schedule.graphs for j in g.neighbours(i)} - cut)


def agent_phase_neighbours(problem: Problem, i: int) -> list[tuple[int, int]]:
    """(phase p, agent j) for every j whose W agent i mixes in phase p of the schedule: what it subscribes to."""
    nbrs = set(agent_neighbours(problem, i))
    return [(p, j) for p, g in enumerate(problem.schedule.graphs) for j in sorted(set(g.neighbours(i)) & nbrs)]
