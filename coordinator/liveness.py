"""Who is alive, from liveliness tokens and the router link: the coordinator's rule, pure (times from the caller).

* A token that disappears while the router link is up means that agent is dead (SIGKILL: within milliseconds;
  frozen: after its lease) -- once it has stayed gone ``DOWN_AFTER_S``.
* When the router itself goes away every token disappears at once: the link is down, so nothing is concluded;
  after the link is back, tokens that have not returned within ``REJOIN_GRACE_S`` are dead.
* A token that comes (back) means that agent is up. One that went away and came back while the link stayed up is
  a new process (a quick restart): that agent died and came back, even within ``DOWN_AFTER_S`` -- a restarted
  agent never takes part in the round its former process was in.
* A restarted coordinator (``restarted``) has seen no token yet: an agent whose token does not come within
  ``REJOIN_GRACE_S`` of its link being up is dead.
"""
from __future__ import annotations

DOWN_AFTER_S = 0.25
REJOIN_GRACE_S = 1.5


class Liveness:
    def __init__(self, n: int):
        self.n = n
        self.tokens: dict[str, float | None] = {}  # "agent/3", "env/0" -> None (present) or when it went away
        self.connected_since: float | None = None   # the router link is up since (None: down, or not known yet)
        self.flapped: set[str] = set()  # tokens that went and came back while the link was up (not yet concluded)

    def token(self, name: str, present: bool, now: float) -> None:
        gone = self.tokens.get(name)
        if present and gone is not None and self.connected_since is not None and gone >= self.connected_since:
            self.flapped.add(name)
        self.tokens[name] = None if present else now

    def restarted(self, now: float) -> None:
        """A restarted coordinator: every agent counts as gone since ``now`` until its token comes."""
        for i in range(1, self.n + 1):
            self.tokens.setdefault(f"agent/{i}", now)

    def link(self, up: bool, now: float) -> None:
        if not up:
            self.connected_since = None
        elif self.connected_since is None:
            self.connected_since = now

    def present(self, name: str) -> bool:
        return name in self.tokens and self.tokens[name] is None

    def changes(self, alive: set[int], now: float) -> tuple[list[int], list[int]]:
        """(agents now up that ``alive`` lacks, agents of ``alive`` now dead); nothing while the link is down."""
        if self.connected_since is None:
            return [], []
        up, down = [], []
        for i in range(1, self.n + 1):
            gone = self.tokens.get(f"agent/{i}", now)  # never seen: not concluded dead
            if f"agent/{i}" in self.flapped:
                self.flapped.discard(f"agent/{i}")
                if i in alive:  # its new process is up: dead now, up at the next look
                    down.append(i)
                    continue
            if gone is None:
                if i not in alive:
                    up.append(i)
            elif i in alive:
                wait = DOWN_AFTER_S if gone >= self.connected_since else REJOIN_GRACE_S
                if now - max(gone, self.connected_since) >= wait:
                    down.append(i)
        return up, down
