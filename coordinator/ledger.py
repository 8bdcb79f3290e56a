"""The coordinator's ledger of what timing decided (dnpg.wire.decisions): its own live, isolated and reported sets per
round (only where they deviate from the schedule), the agents' entries (Decision messages and Reports), the
envserver's stale thetas (Eval), ``dnpg stop``, and its fault events. The core hands what is new to its shell as
one ``Decided`` instruction, ahead of its checkpoint and of the messages that follow from it; the shell appends it
to RUN_DIR/decisions.jsonl.
"""
from __future__ import annotations

import json


class Ledger:
    def __init__(self, n: int, plan):
        self.all = list(range(1, n + 1))
        self.plan = plan        # the scenario's IsolationPlan (live requests deviate from it)
        self.seen: set[str] = set()  # agent entries already written (a process sends each until it is confirmed)
        self.new: list[dict] = []

    def take(self) -> list[dict]:
        out, self.new = self.new, []
        return out

    def round_start(self, k: int, live: list[int], isolated: list[int]) -> None:
        if live != self.all or isolated != sorted(self.plan.at(k)):
            self.new.append({"who": "coord", "what": "round", "round": k, "live": live, "isolated": isolated})

    def round_end(self, k: int, start: list[int], live: list[int], reported: list[int]) -> None:
        if live != start or reported != start:
            self.new.append({"who": "coord", "what": "end", "round": k, "live": live, "reported": reported})

    def rounds(self, k: int, K: int) -> None:
        self.new.append({"who": "coord", "what": "rounds", "round": k, "rounds": K})

    def stale(self, k: int, stale: dict[str, int]) -> None:
        if stale:
            self.new.append({"who": "env", "what": "stale", "round": k, "stale": dict(stale)})

    def event(self, e: dict) -> None:
        self.new.append({"who": "coord", "what": "event", **e})

    def agent(self, i: int, entries: list[dict]) -> None:
        for e in entries:
            line = {"who": f"agent/{i}", **e}
            key = json.dumps(line, sort_keys=True)
            if key not in self.seen:
                self.seen.add(key)
                self.new.append(line)
