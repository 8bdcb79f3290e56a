"""The route table: every key of a run, the message kind it carries, who publishes it, who reads it.

Keys live under ``dnpg/v1/<run>/``. Everything about who-talks-to-whom is derived from :data:`ROUTES`:

* :func:`check`: a received message must be of the key's kind and come from the key's publisher;
* :func:`subscriptions`: what each role subscribes to (agents, envserver, coordinator, cli, recorder);
* :func:`publications`: what each role may publish (``dnpg.net.security`` turns both into the router's ACL).

In a key pattern ``{i}`` is an agent id (1..N, canonical spelling) and ``{p}`` a phase of the topology
schedule. A reader's *scope* says which instances of a pattern it reads: ``all`` (a wildcard), ``own`` (its own
id: an agent's private reward), or ``neighbours`` (``agent/{i}/W/{p}`` for every neighbour i of the reader in
phase p of the schedule: W_i(t) travels on the key of the phase of step t, so it reaches exactly the agents that
mix it at that step).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

from dnpg.wire.protocol import VERSION, Header, ProtocolError, Reward

PREFIX = f"dnpg/v{VERSION}"
ALL, OWN, NEIGHBOURS = "all", "own", "neighbours"
ROLES = ("agent", "env", "coord", "cli", "recorder")


@dataclass(frozen=True)
class Route:
    rel: str                                  # key pattern below dnpg/v1/<run>/
    kind: str                                 # the only message kind on it
    publisher: str                            # the only role that publishes it (agent i: agent/{i}/...)
    readers: tuple[tuple[str, str], ...]      # (role, scope) of every reader


ROUTES: tuple[Route, ...] = (
    # the coordinator's clock (to every agent and the envserver)
    Route("clock/round", "round", "coord", (("agent", ALL), ("env", ALL))),
    Route("clock/live", "live", "coord", (("agent", ALL), ("env", ALL))),
    Route("clock/resend", "resend", "coord", (("agent", ALL), ("env", ALL))),
    Route("clock/stop", "stop", "coord", (("agent", ALL), ("env", ALL))),
    # the envserver's samples: transitions to every agent, each reward to its owner only, J to the coordinator
    Route("env/batch", "batch", "env", (("agent", ALL),)),
    Route("env/reward/{i}", "reward", "env", (("agent", OWN),)),
    Route("env/eval", "eval", "env", (("coord", ALL),)),
    # each agent's policy (to the envserver), critic (to its neighbours of the step), report (to the coordinator)
    Route("agent/{i}/theta", "theta", "agent", (("env", ALL),)),
    Route("agent/{i}/W/{p}", "W", "agent", (("agent", NEIGHBOURS),)),
    Route("agent/{i}/report", "report", "agent", (("coord", ALL),)),
    # the decisions timing made for the agent (mixed out, left a round, resumed), for the run's record
    Route("agent/{i}/decision", "decision", "agent", (("coord", ALL),)),
    # what an agent published as W_i(t), logged by itself for the message log (--record sample; no other reader)
    Route("agent/{i}/wlog", "wlog", "agent", ()),
    # live control: dnpg isolate / heal / stop and the coordinator's answer
    Route("control/request", "control", "cli", (("coord", ALL),)),
    Route("control/ack", "ack", "coord", (("cli", ALL),)),
)
TRUSTED_READERS = ("recorder",)  # read every key of the run (the message log); publish nothing
TOKEN = "alive/{role}/{ident}"  # every process declares its own liveliness token ...
TOKEN_WATCHERS = ("coord",)     # ... and the coordinator watches them all


def sender_name(role: str, ident: int | str = 0) -> str:
    """The ``sender`` field of a role's messages: ``agent/<i>``, ``env``, ``coord``, ``cli``."""
    return f"agent/{ident}" if role == "agent" else role


def agent_of(sender: str) -> int:
    """Agent i of a checked sender ``agent/<i>`` (check() has matched it against its key)."""
    return int(sender[6:])


class Keys:
    """Every concrete key of one run."""

    def __init__(self, run: str):
        self.run = run
        self.root = f"{PREFIX}/{run}"

    round = property(lambda self: f"{self.root}/clock/round")
    stop = property(lambda self: f"{self.root}/clock/stop")
    live = property(lambda self: f"{self.root}/clock/live")
    resend = property(lambda self: f"{self.root}/clock/resend")
    ack = property(lambda self: f"{self.root}/control/ack")
    request = property(lambda self: f"{self.root}/control/request")
    batch = property(lambda self: f"{self.root}/env/batch")
    eval = property(lambda self: f"{self.root}/env/eval")
    all = property(lambda self: f"{self.root}/**")
    alive_prefix = property(lambda self: f"{self.root}/alive/")

    def theta(self, i: int | str) -> str:
        return f"{self.root}/agent/{i}/theta"

    def W(self, i: int | str, phase: int | str) -> str:
        return f"{self.root}/agent/{i}/W/{phase}"

    def report(self, i: int | str) -> str:
        return f"{self.root}/agent/{i}/report"

    def decision(self, i: int | str) -> str:
        return f"{self.root}/agent/{i}/decision"

    def wlog(self, i: int | str) -> str:
        return f"{self.root}/agent/{i}/wlog"

    def reward(self, i: int | str) -> str:
        return f"{self.root}/env/reward/{i}"

    def alive(self, role: str, ident: int | str = 0) -> str:
        return f"{self.root}/{TOKEN.format(role=role, ident=ident)}"

    def expand(self, route: Route, i: int | str = "*", p: int | str = "*") -> str:
        return f"{self.root}/{route.rel.format(i=i, p=p)}"


# ---- received messages: the key decides kind and sender ------------------------------------------
def _canonical_id(chunk: str) -> bool:
    """1, 2, ... (not 01, +1, 1.0: another spelling of a key is another key)."""
    return chunk.isascii() and chunk.isdigit() and chunk[0] != "0"


def _match(rel: list[str], pattern: str) -> dict[str, str] | None:
    parts = pattern.split("/")
    if len(parts) != len(rel):
        return None
    got = {}
    for chunk, want in zip(rel, parts):
        if want in ("{i}", "{p}"):
            if not (_canonical_id(chunk) or (want == "{p}" and chunk == "0")):
                return None
            got[want[1]] = chunk
        elif chunk != want:
            return None
    return got


def route_of(keys: Keys, key: str) -> tuple[Route, dict[str, str]] | None:
    """The route of a concrete key and its fields ({"i": "3", "p": "0"}), None for a key of no route."""
    if not key.startswith(keys.root + "/"):
        return None
    rel = key[len(keys.root) + 1:].split("/")
    for r in ROUTES:
        got = _match(rel, r.rel)
        if got is not None:
            return r, got
    return None


def expected(keys: Keys, key: str) -> tuple[str, str] | None:
    """(kind, sender) that a message on ``key`` must have; None for a key of no route."""
    found = route_of(keys, key)
    if found is None:
        return None
    r, got = found
    return r.kind, sender_name(r.publisher, got.get("i", 0))


_EXPECTED: dict[tuple[str, str], tuple[str, str] | None] = {}  # (root, key) -> expected (a few keys per run)


def check(keys: Keys, key: str, msg: Header) -> None:
    """Reject a decoded message that does not belong to this run or to the key it came on."""
    if msg.run != keys.run:
        raise ProtocolError("run", msg.run[:40])
    ck = (keys.root, key)
    want = _EXPECTED.get(ck, ())
    if want == ():
        want = expected(keys, key)
        if len(_EXPECTED) < 8192:
            _EXPECTED[ck] = want
    if want is None or msg.sender != want[1]:
        raise ProtocolError("sender", f"{msg.sender!r} on {key}")
    if msg.kind != want[0]:
        raise ProtocolError("kind", f"{msg.kind!r} on {key}")
    if isinstance(msg, Reward) and key != keys.reward(msg.agent):
        raise ProtocolError("sender", f"reward for {msg.agent} on {key}")


# ---- who subscribes to and publishes what ----------------------------------------------------------
def subscriptions(keys: Keys, role: str, ident: int = 0,
                  neighbours: Iterable[tuple[int, int]] = ()) -> list[str]:
    """The key expressions ``role`` (agent ``ident``) subscribes to. ``neighbours``: (phase, j) for every agent j
    whose W an agent mixes in that phase of the schedule."""
    if role in TRUSTED_READERS:
        return [keys.all]
    out: list[str] = []
    for r in ROUTES:
        for who, scope in r.readers:
            if who != role:
                continue
            if scope == ALL:
                out.append(keys.expand(r))
            elif scope == OWN:
                out.append(keys.expand(r, i=ident))
            else:
                out += [keys.expand(r, i=j, p=p) for p, j in sorted(set(neighbours))]
    return out


def recorder_subscriptions(keys: Keys, record: str) -> list[str]:
    """What the recorder subscribes to: ``all``, every key of the run (the wire as it is, junk included); ``sample``,
    every route but the W stream, which its senders log (``agent/{i}/wlog``): the router never copies the bulk of
    the traffic to the recorder."""
    if record == "all":
        return [keys.all]
    return [keys.expand(r) for r in ROUTES if r.kind != "W"]


def publications(keys: Keys, role: str, ident: int = 0) -> list[str]:
    """The key expressions ``role`` (agent ``ident``) may publish on."""
    return [keys.expand(r, i=ident if role == "agent" else "*") for r in ROUTES if r.publisher == role]
