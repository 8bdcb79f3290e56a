"""The decisions timing made in a run, as recorded (RUN_DIR/decisions.jsonl) and as a replay forces them on the cores.

A run's cores are deterministic but for what timing decides (docs/robustness.md, "Replay"). Each decision is one JSON
line, written only where the run deviated from its schedule:

* ``{"who": "agent/i", "what": "out", "round": k, "step": t, "agents": [j, ...]}``: from critic step t of round k on
  (until its next ``out`` of the round; ``[]`` ends it) agent i mixed these neighbours out, beyond the round's dead
  and isolated agents: they died during the round (``Live``) or their W_j(t) missed the step deadline;
* ``{"who": "agent/i", "what": "stop", "round": k, "step": s}``: agent i left round k at step s with W_i(s), no actor
  step (counted out mid-round: frozen past its lease, cut off; -1: before its critic started);
* ``{"who": "agent/i", "what": "skip", "round": k, "until": m}``: the RoundStarts of rounds k..m-1 never reached agent
  i (cut off, frozen past its lease): it took no part in them, as if it had stopped at step -1;
* ``{"who": "agent/i", "what": "resume", "round": k, "ckpt": c}``: agent i's process started (restarted) and first took
  part in round k, resumed from its checkpoint of round c (-1: none);
* ``{"who": "coord", "what": "round", "round": k, "live": [...], "isolated": [...]}``: round k started with this live
  set (default: every agent) and isolated set (default: the scenario's plan);
* ``{"who": "coord", "what": "end", "round": k, "live": [...], "reported": [...]}``: round k ended with this live set
  (after deaths in it) and took the reports of these agents (default: the live set at its start);
* ``{"who": "coord", "what": "rounds", "round": k, "rounds": K}``: ``dnpg stop`` made K the number of rounds;
* ``{"who": "env", "what": "stale", "round": k, "stale": {"i": r}}``: the envserver sampled and evaluated round k
  with agent i's theta_i(r) instead of theta_i(k) (a dead agent's last published; -1: theta_i(0));
* ``{"who": "coord", "what": "event", ...}``: the coordinator's fault events (dead, rejoins, resend, ...), for
  reading only.

Kills, restarts and resends change no bit by themselves: they act through the decisions above. An entry may be
written more than once (a process resent it, a restarted coordinator wrote it again); the last one counts.
:class:`Decisions` is what the cores of ``dnpg sim --replay`` read them from.
"""
from __future__ import annotations

import json

FORCING = {"out", "stop", "skip", "resume", "round", "end", "rounds", "stale"}


def entry_key(e: dict) -> tuple:
    """What an entry decides (a later entry with the same key replaces it)."""
    what = e.get("what")
    return (e.get("who"), what, e.get("round"), e.get("step") if what == "out" else None)


class Decisions:
    """The decisions of a run, by role: the coordinator's live, isolated and reported sets per round, the envserver's
    stale thetas, each agent's mixed-out neighbours per step, stops and resumes."""

    def __init__(self, entries: list[dict], n: int, T_c: int, rounds: int):
        self.n, self.T_c = n, T_c
        last: dict[tuple, dict] = {}
        for e in entries:
            if e.get("what") in FORCING:
                last[entry_key(e)] = e
        self.entries = list(last.values())
        self.rounds = rounds
        self._round: dict[int, dict] = {}
        self._end: dict[int, dict] = {}
        self._stale: dict[int, dict[int, int]] = {}
        self._out: dict[tuple[int, int], list[tuple[int, frozenset]]] = {}
        self._stop: dict[tuple[int, int], int] = {}
        self._resume: dict[tuple[int, int], int] = {}
        self._skip: dict[int, list[tuple[int, int]]] = {}
        for e in self.entries:
            who, what, k = e["who"], e["what"], int(e["round"])
            if what == "round":
                self._round[k] = e
            elif what == "end":
                self._end[k] = e
            elif what == "rounds":
                self.rounds = int(e["rounds"])
            elif what == "stale":
                self._stale[k] = {int(i): int(r) for i, r in e["stale"].items()}
            else:
                i = int(who.split("/")[1])
                if what == "out":
                    self._out.setdefault((i, k), []).append((int(e["step"]), frozenset(e.get("agents", []))))
                elif what == "stop":
                    self._stop[(i, k)] = int(e["step"])
                elif what == "skip":
                    self._skip.setdefault(i, []).append((k, int(e["until"])))
                else:
                    self._resume[(i, k)] = int(e.get("ckpt", -1))

    @classmethod
    def parse(cls, text: str, n: int, T_c: int, rounds: int) -> "Decisions":
        """From the lines of decisions.jsonl (ValueError on a line that is not a JSON object)."""
        entries = []
        for no, line in enumerate(text.splitlines(), 1):
            if line.strip():
                e = json.loads(line)
                if not isinstance(e, dict) or "who" not in e or "round" not in e:
                    raise ValueError(f"line {no} is not a decision")
                entries.append(e)
        return cls(entries, n, T_c, rounds)

    # ---- the coordinator -------------------------------------------------------------------------
    def live(self, k: int) -> list[int]:
        e = self._round.get(k)
        return list(e["live"]) if e is not None else list(range(1, self.n + 1))

    def isolated(self, k: int, default: list[int]) -> list[int]:
        e = self._round.get(k)
        return list(e.get("isolated", default)) if e is not None else list(default)

    def live_end(self, k: int) -> list[int]:
        e = self._end.get(k)
        return list(e["live"]) if e is not None else self.live(k)

    def reported(self, k: int) -> list[int]:
        e = self._end.get(k)
        return list(e["reported"]) if e is not None else self.live(k)

    # ---- the envserver ---------------------------------------------------------------------------
    def stale(self, k: int) -> dict[int, int]:
        return self._stale.get(k, {})

    def thetas_needed(self) -> set[tuple[int, int]]:
        """(agent, round) of every stale theta a round used."""
        return {(i, r) for st in self._stale.values() for i, r in st.items() if r >= 0}

    # ---- the agents ------------------------------------------------------------------------------
    def missing(self, i: int, k: int) -> dict[int, frozenset[int]]:
        """Step -> the neighbours agent i mixed out at that step of round k (beyond the round's dead and isolated)."""
        changes = sorted(self._out.get((i, k), []), key=lambda c: c[0])
        out: dict[int, frozenset[int]] = {}
        for n, (t, gone) in enumerate(changes):
            end = changes[n + 1][0] if n + 1 < len(changes) else self.T_c
            for s in range(max(t, 0), min(end, self.T_c)):
                if gone:
                    out[s] = gone
        return out

    def stop(self, i: int, k: int) -> int | None:
        """Where agent i left round k (-1: before its critic started, or its RoundStart never came), or None."""
        s = self._stop.get((i, k))
        if s is None and any(a <= k < b for a, b in self._skip.get(i, ())):
            return -1
        return s

    def resume(self, i: int, k: int) -> int | None:
        return self._resume.get((i, k))

    def checkpoints_needed(self) -> set[tuple[int, int]]:
        """(agent, round) of every checkpoint an agent resumed from."""
        return {(i, c) for (i, _), c in self._resume.items() if c >= 0}

    def count(self) -> dict[str, int]:
        """How many entries of each kind (``agent out``, ``coord round``, ...)."""
        out: dict[str, int] = {}
        for e in self.entries:
            name = f"{e['who'].split('/')[0]} {e['what']}"
            out[name] = out.get(name, 0) + 1
        return out
