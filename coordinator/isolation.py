"""Which agents are isolated in round k: ``topology.isolate`` (whole run), ``[[faults]]`` isolate /
heal entries and live ``dnpg isolate`` / ``dnpg heal`` requests, as per-agent round intervals.

An isolated agent keeps training on its own samples with no consensus link (the paper's
isolation experiment): the coordinator names it in RoundStart.isolated and every agent drops
its edges for that round.
"""
from __future__ import annotations

import math


class IsolationPlan:
    def __init__(self, static: list[int] = (), faults=()):
        self.static = frozenset(static)
        self.spans: dict[int, list[list[float]]] = {}  # agent -> [[first, last)] rounds, last may be inf
        for f in sorted(faults, key=lambda f: f.round):
            if f.action == "isolate":
                self.isolate(f.agents, f.round, f.until)
            elif f.action == "heal":
                self.heal(f.agents, f.round)

    def isolate(self, agents, first: int, last: int | None = None) -> None:
        for i in agents:
            self.spans.setdefault(int(i), []).append([first, math.inf if last is None else last])

    def heal(self, agents, first: int) -> None:
        """From round ``first`` on, the agents are linked again (a whole-run ``topology.isolate`` stays)."""
        for i in agents:
            self.spans[int(i)] = [[a, min(b, first)] for a, b in self.spans.get(int(i), []) if a < first]

    def at(self, k: int) -> frozenset[int]:
        return self.static | frozenset(i for i, spans in self.spans.items() if any(a <= k < b for a, b in spans))

    def state(self) -> dict:
        return {str(i): [[a, None if b == math.inf else b] for a, b in s] for i, s in self.spans.items()}

    def restore(self, state: dict) -> None:
        self.spans = {int(i): [[a, math.inf if b is None else b] for a, b in s] for i, s in state.items()}
