"""Assumption 1 of the paper for a :class:`~topologies.schedule.Schedule`: every weight matrix symmetric and
doubly stochastic with minimum nonzero weight alpha, and uniform strong connectivity over a window of D steps."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np

TOL = 1e-12  # tolerance of the doubly-stochastic check


@dataclass(frozen=True)
class AssumptionReport:
    """Result of :func:`check_assumption`; ``reason`` is None iff everything holds."""

    doubly_stochastic: bool
    symmetric: bool
    alpha: float  # min nonzero weight over the period
    window: int
    connected_over_window: bool
    reason: str | None

    @property
    def ok(self) -> bool:
        return self.reason is None


def _components(agents: Iterable[int], edges: Iterable[tuple[int, int]]) -> list[list[int]]:
    """Connected components (each sorted, listed by smallest member) of ``edges`` on ``agents``."""
    root = {a: a for a in agents}

    def find(a: int) -> int:
        while root[a] != a:
            a = root[a]
        return a

    for i, j in edges:
        if i in root and j in root:
            ri, rj = find(i), find(j)
            root[max(ri, rj)] = min(ri, rj)
    comps: dict[int, list[int]] = {}
    for a in sorted(root):
        comps.setdefault(find(a), []).append(a)
    return list(comps.values())


def _fmt_comps(comps: list[list[int]]) -> str:
    return " | ".join("{" + ", ".join(map(str, c)) + "}" for c in comps)


def check_assumption(s, window: int, isolated: Iterable[int] = frozenset()) -> AssumptionReport:
    """Check Assumption 1 over one period of ``s``.

    * every weight matrix is symmetric, nonnegative and doubly stochastic (rows and columns sum
      to 1 within 1e-12); ``alpha`` is the smallest nonzero weight over the period;
    * uniform strong connectivity over ``window`` = D steps: for EVERY start offset in one period,
      the union of the graphs of steps start..start+D-1 connects all agents (all non-isolated
      agents when ``isolated`` is given; the isolated ones are cut by design).
    """
    if not isinstance(window, int) or window < 1:
        raise ValueError(f"check_assumption: window must be an int >= 1, got {window!r}")
    cut = frozenset(isolated)
    P = s.period
    reasons: list[str] = []

    sym = ds = True
    alpha = np.inf
    for k in range(P):
        W = s.weights_at(k, cut)
        if not np.array_equal(W, W.T):
            sym = False
            reasons.append(f"graphs[{k}]: weight matrix is not symmetric")
        err = max(np.abs(W.sum(axis=1) - 1.0).max(), np.abs(W.sum(axis=0) - 1.0).max())
        if err > TOL or (W < 0).any():
            ds = False
            reasons.append(f"graphs[{k}]: weight matrix is not doubly stochastic (error {err:.3g})")
        nz = W[W > 0]
        if nz.size:
            alpha = min(alpha, float(nz.min()))

    active = [a for a in range(1, s.n + 1) if a not in cut]
    connected = True
    for start in range(P):
        steps = [(start + d) % P for d in range(window)]
        union = set().union(*(s.graphs[k].without(cut).edges for k in steps))
        comps = _components(active, union)
        if len(comps) <= 1:
            continue
        connected = False
        where = f"steps {start}..{start + window - 1}" if window > 1 else f"step {start}"
        if cut and len(_components(range(1, s.n + 1), set().union(*(s.graphs[k].edges for k in steps)))) <= 1:
            why = (f"isolating agents {', '.join(map(str, sorted(cut)))} disconnects the others "
                   f"over {where}: {_fmt_comps(comps)}")
        else:
            scope = "the non-isolated agents" if cut else "the agents"
            why = f"not connected over D={window}: the union of {where} splits {scope} into {_fmt_comps(comps)}"
        reasons.append(why)
        break

    return AssumptionReport(doubly_stochastic=ds, symmetric=sym, alpha=float(alpha), window=window,
                            connected_over_window=connected, reason="; ".join(reasons) if reasons else None)
