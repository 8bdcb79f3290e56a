"""What timing decided for agent i, noted as it happens (dnpg.wire.decisions), and, in a replay, forced instead.

The agent's core calls these at the few points where timing decides (agent/core.py): a critic step computed with
neighbours mixed out beyond the round's dead and isolated (``step``: only when its round has a death or a missed
deadline, one test per step otherwise), a round left before its actor step (``stop``), the first round its process
takes part in (``joined``). Each new entry goes out at once in a ``Decision`` message (before the W_i(t) it
shaped), and every unconfirmed one again with each Report and each RoundStart until the coordinator confirms it:
RoundStart(k+1).reported names the agent after its Report(k) carried them. Unconfirmed entries are kept in the
checkpoint, so a restarted agent sends them again.

In ``dnpg sim --replay`` the core gets the run's :class:`dnpg.wire.decisions.Decisions`: each round's mixed-out
neighbours per step and where it stopped are set when the round starts (``force``), and nothing else decides them
(no deadlines, no Live messages in a replay).
"""
from __future__ import annotations

from dnpg.wire.decisions import Decisions
from dnpg.wire.protocol import DECISIONS_MAX

NONE: frozenset[int] = frozenset()


class Notes:
    def __init__(self, i: int, neighbours: frozenset[int], forced: Decisions | None = None):
        self.i, self.neighbours, self.forced = i, neighbours, forced
        self.pending: list[dict] = []   # entries the coordinator has not confirmed yet
        self.reported = -2              # the round of the last Report sent (its entries went with it)
        self.fresh = True               # this process has not taken part in a round yet
        self.seen: int | None = None    # the last round whose RoundStart this process got
        self.last_out = NONE            # the mixed-out set of the round's last computed step

    def _new(self, entry: dict) -> bool:
        self.pending.append(entry)
        if len(self.pending) > DECISIONS_MAX:  # what a message can carry: the oldest went out before
            del self.pending[0]
        return True

    def round_start(self, k: int, reported: list[int]) -> bool:
        """RoundStart(k): entries up to round k-1 are confirmed once it names this agent after its Report(k-1); the
        RoundStarts this process never got (cut off, frozen past its lease: the rounds went on without it)."""
        if self.reported == k - 1 and self.i in reported:
            self.pending = [e for e in self.pending if e["round"] >= k]
        self.last_out = NONE
        prev, self.seen = self.seen, k
        return prev is not None and k > prev + 1 and self._new({"what": "skip", "round": prev + 1, "until": k})

    def joined(self, k: int, ckpt: int) -> bool:
        """The first round this process takes part in: a resume entry, unless it is round 0 of a fresh start."""
        if not self.fresh:
            return False
        self.fresh = False
        return (k > 0 or ckpt >= 0) and self._new({"what": "resume", "round": k, "ckpt": ckpt})

    def step(self, k: int, t: int, dead: frozenset[int], dead0: frozenset[int], missing: frozenset[int] | None) -> bool:
        """Critic step t of round k was computed without ``dead`` (the round's dead so far; ``dead0``: at its start)
        and ``missing`` (given up on): an ``out`` entry when the neighbours mixed out beyond ``dead0`` changed."""
        gone = (dead - dead0) | missing if missing else dead - dead0
        gone = gone & self.neighbours
        if gone == self.last_out:
            return False
        self.last_out = gone
        return self._new({"what": "out", "round": k, "step": t, "agents": sorted(gone)})

    def stop(self, k: int, s: int) -> bool:
        return self._new({"what": "stop", "round": k, "step": s})

    def report(self, k: int) -> list[dict]:
        """The entries Report(k) carries (every unconfirmed one)."""
        self.reported = k
        return list(self.pending)

    def force(self, k: int, T_c: int) -> tuple[dict[int, frozenset[int]], int]:
        """In a replay: (step -> neighbours mixed out, the step the round ends at: T_c, or where the run stopped)."""
        stop = self.forced.stop(self.i, k)
        return self.forced.missing(self.i, k), T_c if stop is None else stop

    def state(self) -> list[dict]:
        return list(self.pending)

    def restore(self, entries: list[dict]) -> None:
        self.pending = [dict(e) for e in entries]
