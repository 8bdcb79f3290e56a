"""Time-varying undirected communication graphs and their mixing weights (Assumption 1).

Agents are numbered 1..N. A :class:`Schedule` is a periodic sequence of :class:`Graph` s:
consensus step ``tau`` (0, 1, 2, ...) uses ``graphs[tau % len(graphs)]``. The weights are
Metropolis-Hastings, ``a_ij = 1/(1+max(deg_i, deg_j))`` on edges and ``a_ii = 1 - sum_j a_ij``,
which makes every matrix symmetric and doubly stochastic with every nonzero weight
``>= 1/(1+max degree)`` (the paper's alpha).

Run-time changes, both keeping W symmetric and doubly stochastic: *isolated* agents lose every
edge before the weights are computed (they keep ``a_ii = 1``); *missing* edges (a failed message)
are removed after, their weight moved to both endpoints' diagonals (other agents are unaffected).
The default (``matchings``) alternates two matchings whose union is the ring.

Topology files (TOML)::

    kind = "explicit"        # or "matchings" | "ring" | "complete" (then N is the scenario's)
    [[graphs]]               # graphs[0] is step 0 of the period, graphs[1] step 1, ...
    edges = [[1, 2], [3, 4], [5, 6]]
    [[graphs]]
    edges = [[2, 3], [4, 5], [6, 1]]

Every problem in a file is a one-line :class:`~dnpg.errors.UserError` naming the file and field.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Iterable, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, StrictInt, ValidationError, ValidationInfo, field_validator, \
    model_validator

from dnpg.errors import UserError
from dnpg.tomlfile import read_toml
from topologies.assumption import AssumptionReport, check_assumption  # noqa: F401 (AssumptionReport re-exported)

__all__ = ["Graph", "Schedule", "AssumptionReport", "TopologyWarning", "metropolis", "matchings", "ring",
           "complete", "from_file", "build_schedule", "check_assumption"]


class TopologyWarning(UserWarning):
    """The schedule violates Assumption 1 but ``topology.strict = false`` lets the run go on."""


# ---- graphs and schedules ------------------------------------------------------------

@dataclass(frozen=True)
class Graph:
    """One undirected graph on agents 1..n; ``edges`` holds pairs ``(i, j)`` with ``1 <= i < j <= n``."""

    n: int
    edges: frozenset[tuple[int, int]]

    def __post_init__(self) -> None:
        if not isinstance(self.n, int) or self.n < 1:
            raise ValueError(f"Graph: n must be an int >= 1, got {self.n!r}")
        edges = frozenset((int(i), int(j)) for i, j in self.edges)
        for i, j in edges:
            if not 1 <= i < j <= self.n:
                raise ValueError(f"Graph: edge ({i}, {j}) is not a pair 1 <= i < j <= {self.n}")
        object.__setattr__(self, "edges", edges)

    @classmethod
    def from_pairs(cls, n: int, pairs: Iterable[tuple[int, int]]) -> "Graph":
        """Graph from unordered pairs (``(6, 1)`` is stored as ``(1, 6)``)."""
        return cls(n, frozenset((min(i, j), max(i, j)) for i, j in pairs))

    def neighbours(self, i: int) -> tuple[int, ...]:
        """Neighbours of agent ``i``, sorted."""
        return tuple(sorted([b for a, b in self.edges if a == i] + [a for a, b in self.edges if b == i]))

    def degree(self, i: int) -> int:
        """Number of neighbours of agent ``i``."""
        return sum(1 for a, b in self.edges if i in (a, b))

    def without(self, agents: Iterable[int]) -> "Graph":
        """The same graph with every edge touching ``agents`` removed (isolation)."""
        cut = frozenset(agents)
        if not cut:
            return self
        return Graph(self.n, frozenset(e for e in self.edges if e[0] not in cut and e[1] not in cut))


@dataclass(frozen=True)
class Schedule:
    """A periodic sequence of graphs on agents 1..n: step ``tau`` uses ``graphs[tau % len(graphs)]``."""

    n: int
    graphs: tuple[Graph, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "graphs", tuple(self.graphs))
        if not self.graphs:
            raise ValueError("Schedule: needs at least one graph")
        for k, g in enumerate(self.graphs):
            if g.n != self.n:
                raise ValueError(f"Schedule: graphs[{k}] has n={g.n}, schedule has n={self.n}")

    @property
    def period(self) -> int:
        return len(self.graphs)

    def graph_at(self, tau: int, isolated: Iterable[int] = frozenset()) -> Graph:
        """The graph of consensus step ``tau`` with every edge of the ``isolated`` agents removed."""
        if tau < 0:
            raise ValueError(f"Schedule: step tau must be >= 0, got {tau}")
        return self.graphs[tau % len(self.graphs)].without(isolated)

    def weights_at(self, tau: int, isolated: Iterable[int] = frozenset(),
                   missing: Iterable[tuple[int, int]] = frozenset()) -> np.ndarray:
        """(n, n) float64 weights of step ``tau``; row/column 0 is agent 1.

        ``W = metropolis(graph_at(tau, isolated))``, then for every failed edge ``(i, j)`` in
        ``missing`` (sorted order): ``W[i,i] += W[i,j]; W[j,j] += W[j,i]; W[i,j] = W[j,i] = 0``.
        This is *not* Metropolis on the reduced graph: untouched agents keep their weights.
        A missing pair that is not an edge of this step changes nothing.
        """
        W = metropolis(self.graph_at(tau, isolated))
        pairs = sorted({(min(i, j), max(i, j)) for i, j in missing})
        for i, j in pairs:
            if not 1 <= i < j <= self.n:
                raise ValueError(f"Schedule: missing edge ({i}, {j}) is not a pair of agents 1..{self.n}")
            a, b = i - 1, j - 1
            W[a, a] += W[a, b]
            W[b, b] += W[b, a]
            W[a, b] = W[b, a] = 0.0
        return W

    def mixing_row(self, i: int, tau: int, isolated: Iterable[int] = frozenset(),
                   missing: Iterable[tuple[int, int]] = frozenset()) -> list[tuple[int, float]]:
        """``[(j, a_ij)]`` for ``j`` in ``sorted(N_i(tau) | {i})`` with ``a_ij > 0``.

        This is the exact order in which agent ``i`` sums ``sum_j a_ij W_j``; the values are the
        entries of row ``i`` of :meth:`weights_at`.
        """
        if not 1 <= i <= self.n:
            raise ValueError(f"Schedule: agent {i} does not exist (agents are 1..{self.n})")
        g = self.graph_at(tau, isolated)
        row = self.weights_at(tau, isolated, missing)[i - 1]
        return [(j, float(row[j - 1])) for j in sorted(set(g.neighbours(i)) | {i}) if row[j - 1] > 0.0]


@lru_cache(maxsize=256)
def _metropolis_cached(graph: Graph) -> np.ndarray:
    n = graph.n
    deg = [0] * (n + 1)
    for i, j in graph.edges:
        deg[i] += 1
        deg[j] += 1
    W = np.zeros((n, n), dtype=np.float64)
    for i, j in graph.edges:
        W[i - 1, j - 1] = W[j - 1, i - 1] = 1.0 / (1 + max(deg[i], deg[j]))
    for i in range(n):
        off = 0.0
        for j in range(n):  # increasing j: the same float result on every machine
            if j != i:
                off += float(W[i, j])
        W[i, i] = 1.0 - off
    W.setflags(write=False)
    return W


def metropolis(graph: Graph) -> np.ndarray:
    """Metropolis-Hastings weights of ``graph`` (a fresh, writable (n, n) float64 array).

    ``a_ij = 1/(1+max(deg_i, deg_j))`` for every edge, ``a_ii = 1 - sum_{j != i} a_ij`` with the
    off-diagonal entries of row i summed in increasing j order, all other entries 0.
    """
    return _metropolis_cached(graph).copy()


# ---- built-in schedules --------------------------------------------------------------

def _check_n(n: int) -> None:
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise UserError(f"topology: the number of agents must be >= 1, got {n!r}")


def _ring_edges(n: int) -> set[tuple[int, int]]:
    if n == 1:
        return set()
    if n == 2:
        return {(1, 2)}
    return {(i, i + 1) for i in range(1, n)} | {(1, n)}


def matchings(n: int) -> Schedule:
    """The paper's default: two graphs alternating step by step, whose union is the ring (D = 2).

    * even n: ``{1-2, 3-4, ..., (n-1)-n}`` then ``{2-3, 4-5, ..., (n-2)-(n-1), n-1}``
      (both perfect matchings; n = 6: ``{1-2, 3-4, 5-6}`` / ``{2-3, 4-5, 1-6}``);
    * odd n >= 3: ``{1-2, 3-4, ..., (n-2)-(n-1)}`` (agent n idle) then
      ``{2-3, 4-5, ..., (n-1)-n, n-1}``; an odd cycle has no 2-colouring of its edges, so agent
      n has degree 2 in the second graph (a matching plus the wrap edge). n = 3: ``{1-2}`` / ``{2-3, 1-3}``;
    * n = 2: both graphs are ``{1-2}``; n = 1: a single empty graph.
    """
    _check_n(n)
    if n == 1:
        return Schedule(1, (Graph(1, frozenset()),))
    if n == 2:
        g = Graph(2, frozenset({(1, 2)}))
        return Schedule(2, (g, g))
    first = {(i, i + 1) for i in range(1, n, 2)}  # odd n: the last pair is (n-2, n-1)
    second = {(i, i + 1) for i in range(2, n, 2)} | {(1, n)}
    assert first | second == _ring_edges(n) and not first & second
    return Schedule(n, (Graph(n, frozenset(first)), Graph(n, frozenset(second))))


def ring(n: int) -> Schedule:
    """One graph, the ring ``1-2-...-n-1`` (n = 2: the single edge 1-2; n = 1: empty)."""
    _check_n(n)
    return Schedule(n, (Graph(n, frozenset(_ring_edges(n))),))


def complete(n: int) -> Schedule:
    """One graph, the complete graph on 1..n."""
    _check_n(n)
    return Schedule(n, (Graph(n, frozenset((i, j) for i in range(1, n + 1) for j in range(i + 1, n + 1))),))


_BUILTIN = {"matchings": matchings, "ring": ring, "complete": complete}


# ---- topology files ------------------------------------------------------------------

class _GraphSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    edges: list[tuple[StrictInt, StrictInt]]

    @field_validator("edges")
    @classmethod
    def _edges(cls, v: list[tuple[int, int]], info: ValidationInfo) -> list[tuple[int, int]]:
        n = (info.context or {})["n"]
        seen: set[tuple[int, int]] = set()
        for i, j in v:
            for a in (i, j):
                if not 1 <= a <= n:
                    raise ValueError(f"agent {a} does not exist (agents are 1..{n})")
            if i == j:
                raise ValueError(f"self-loop [{i}, {j}] (the self-weight a_ii is implicit)")
            e = (min(i, j), max(i, j))
            if e in seen:
                raise ValueError(f"duplicate edge {e[0]}-{e[1]}")
            seen.add(e)
        return v


class _TopologyFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: Literal["explicit", "matchings", "ring", "complete"] = "explicit"
    graphs: list[_GraphSpec] | None = None

    @model_validator(mode="after")
    def _graphs(self) -> "_TopologyFile":
        if self.kind == "explicit" and not self.graphs:
            raise ValueError("graphs: an explicit topology needs at least one [[graphs]] entry")
        if self.kind != "explicit" and self.graphs is not None:
            raise ValueError(f"graphs: only allowed with kind = 'explicit' (kind is {self.kind!r})")
        return self


def _loc(loc: tuple) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _format_validation(err: ValidationError) -> str:
    e = err.errors()[0]
    loc = _loc(tuple(e["loc"]))
    if e["type"] == "extra_forbidden":
        msg = "unknown key (allowed: kind, graphs; graphs entries: edges)"
    elif e["type"] == "missing":
        msg = "required key is missing"
    else:
        msg = e["msg"].removeprefix("Value error, ")
    return _one_line(f"{loc}: {msg}" if loc else msg)


def from_file(path: str | Path, n: int) -> Schedule:
    """Read a topology TOML file for ``n`` agents; any problem is a one-line UserError."""
    _check_n(n)
    path = Path(path)
    data = read_toml(path, "topology")
    try:
        spec = _TopologyFile.model_validate(data, context={"n": n})
    except ValidationError as err:
        raise UserError(f"{path}: {_format_validation(err)}") from None
    if spec.kind != "explicit":
        return _BUILTIN[spec.kind](n)
    return Schedule(n, tuple(Graph.from_pairs(n, g.edges) for g in spec.graphs or ()))


def build_schedule(cfg, n: int, base_dir: str | Path = ".") -> Schedule:
    """The schedule of a scenario's ``[topology]`` section (``cfg``: a dnpg.model.config.TopologyConfig) for ``n`` agents.

    ``cfg.isolate`` is *not* applied here (the runtime passes isolated sets to ``graph_at`` /
    ``weights_at``). The schedule is checked against Assumption 1 over ``D = cfg.window`` (default:
    its period); a failure is a UserError if ``cfg.strict`` and a :class:`TopologyWarning` otherwise.
    """
    if cfg.kind == "file":
        if not cfg.file:
            raise UserError("topology.file: kind = 'file' needs file = '...'")
        path = Path(cfg.file)
        if not path.is_absolute():
            path = Path(base_dir) / path
        schedule = from_file(path, n)
        source = str(path)
    elif cfg.kind in _BUILTIN:
        schedule = _BUILTIN[cfg.kind](n)
        source = f"topology ({cfg.kind}, {n} agents)"
    else:
        raise UserError(f"topology.kind: unknown kind {cfg.kind!r}")
    window = cfg.window or schedule.period
    report = check_assumption(schedule, window=window)
    if report.reason is not None:
        msg = f"{source}: violates Assumption 1: {report.reason}"
        if cfg.strict:
            raise UserError(msg + " (set topology.strict = false to run anyway)")
        warnings.warn(msg, TopologyWarning, stacklevel=2)
    return schedule
