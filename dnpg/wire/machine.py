"""The interface of every sans-IO core: events in, instructions out (dask's worker state machine is the model).

A core does no I/O and reads no clock. ``core.handle(event, now)`` takes one event with the caller's time (seconds
on a monotonic clock) and returns the instructions the shell carries out, in order:

=====================================  ==========================================================================
``Publish(key, msg)``                  put ``msg`` on ``key``
``Checkpoint(state)``                  persist ``state`` now; a restarted process resumes from the last one
``Rejected(reason, detail)``           a received message was dropped (already counted by the core): log it
``Rows(rows)``                         append these rows to metrics.jsonl (the coordinator)
``Status(status)``                     the run's live status, for ``dnpg status`` (the coordinator)
``Notice(text)``                       something worth a line in the process's log (a deadline passed, ...)
``Defer(event)``                       hand the core ``event`` as soon as the instructions before it are carried out
                                       (work that must not hold back what was just published)
``Decided(entries)``                   append these decisions to decisions.jsonl (the coordinator: dnpg.wire.decisions)
``Finished(reason, code, result)``     done: carry out the instructions after it, then stop with exit ``code``
=====================================  ==========================================================================

Events are the protocol messages (``dnpg.wire.protocol``, already checked against their key) and:

* ``Tick()``: time passes (deadlines, re-requests); shells tick every fraction of a second, serial mode never;
* ``Malformed(key, reason, detail)``: a payload the shell could not decode or check, for the core to count;
* ``Token(name, present)``: a liveliness token (``agent/3``, ``env/0``) came or went;
* ``Link(up)``: the router link went down or came back.

``dnpg sim`` (``dnpg.run.serial``) and the Zenoh shell (``dnpg.net.node``) feed the same cores the same events.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Protocol, Union

from dnpg.wire import protocol as pr
from dnpg.wire import routes
from dnpg.wire.routes import Keys, sender_name


# ---- instructions ------------------------------------------------------------------------------
@dataclass(slots=True)  # not frozen, like every instruction in spirit: a frozen dataclass costs 1 us to make
class Publish:
    key: str
    msg: pr.Header


@dataclass(frozen=True, slots=True)
class Checkpoint:
    state: dict


@dataclass(frozen=True, slots=True)
class Rejected:
    reason: str
    detail: str = ""


@dataclass(frozen=True, slots=True)
class Rows:
    rows: list[dict]


@dataclass(frozen=True, slots=True)
class Status:
    status: dict


@dataclass(frozen=True, slots=True)
class Notice:
    text: str


@dataclass(frozen=True, slots=True)
class Defer:
    event: Any


@dataclass(frozen=True, slots=True)
class Decided:
    entries: list[dict]


@dataclass(frozen=True, slots=True)
class Finished:
    reason: str                 # "done", "stop", "stalled", "not announced", ...
    code: int = 0               # the process's exit code
    result: dict = field(default_factory=dict)  # the coordinator: what summary.json is made of


Instruction = Union[Publish, Checkpoint, Rejected, Rows, Status, Notice, Defer, Decided, Finished]


# ---- events besides the protocol messages --------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Tick:
    pass


@dataclass(frozen=True, slots=True)
class Malformed:
    key: str
    reason: str
    detail: str = ""


@dataclass(frozen=True, slots=True)
class Token:
    name: str        # "<role>/<id>" below alive/
    present: bool


@dataclass(frozen=True, slots=True)
class Link:
    up: bool


Event = Union[pr.Header, Tick, Malformed, Token, Link]


class Core(Protocol):
    role: str
    ident: int
    rejected: dict[str, int]
    W_range_checked: bool

    def subscriptions(self) -> list[str]: ...

    def handle(self, event: Event, now: float) -> list[Instruction]: ...


class CoreBase:
    """What the three cores share: run id, sender and sequence numbers of their messages, the rejection counter,
    and dispatch per message kind: a message must pass ``self.checks[kind]`` (a pure test of whether it fits this
    run and the core's state: None, or the rejection reason) before ``self.on_message[kind]`` applies it; another
    event goes to ``self.on_event[type]``. A kind or type without a handler is ignored (the route table never
    delivers it).

    Messages a core builds are trusted and not re-validated here (``model_construct``); every receiving shell (and
    serial mode with ``wire=True``) decodes and checks them.
    """

    role: str
    ident: int
    W_range_checked = False  # True: the core range-checks every W it reads (the shell may skip the finite pass)

    def __init__(self, run: str, role: str, ident: int = 0):
        self.role, self.ident = role, ident
        self.keys = Keys(run)
        self.sender = sender_name(role, ident)
        self.seq = 0
        self.rejected: dict[str, int] = {}
        self.on_message: dict[str, Callable[[Any, float], list]] = {}
        self.checks: dict[str, Callable[[Any], str | None]] = {}
        self.on_event: dict[type, Callable[[Any, float], list]] = {Malformed: self._on_malformed}
        self.on_message["stop"] = self._on_stop  # the coordinator's Stop ends every process that reads it

    def handle(self, event: Event, now: float) -> list[Instruction]:
        kind = getattr(event, "kind", None)
        if kind is None:
            h = self.on_event.get(type(event))
            return h(event, now) if h is not None else []
        h = self.on_message.get(kind)
        if h is None:
            return []
        reason = self.fits(event)
        if reason is not None:
            return self._reject(reason, f"{kind} from {event.sender}, round {event.round} step {event.step}")
        return h(event, now)

    def fits(self, msg: pr.Header) -> str | None:
        """None if ``msg`` fits this run and the core's state, else why not (no state changes)."""
        check = self.checks.get(msg.kind)
        return None if check is None else check(msg)

    def _on_stop(self, msg: pr.Stop, now: float) -> list[Instruction]:
        return [Finished("stop")]

    def _on_malformed(self, ev: Malformed, now: float) -> list[Instruction]:
        return self._reject(ev.reason, f"on {ev.key}: {ev.detail}")

    def _reject(self, reason: str, detail: str = "") -> list[Instruction]:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        return [Rejected(reason, detail)]

    def _publish(self, key: str, cls: type[pr.Header], **fields) -> Publish:
        self.seq += 1
        return Publish(key, cls.model_construct(run=self.keys.run, sender=self.sender, seq=self.seq, **fields))


def received(core: "Core", keys: Keys, key: str, payload: bytes, max_bytes: int, now: float,
             on_frame: Callable | None = None) -> "list[Instruction] | Event":
    """What a shell makes of a payload off the wire: the instructions of the core's own door for W frames
    (``on_frame``: the agent's ``on_W_frame``, which settles the W_j(t) its current step waits for) when that takes
    it; else the message, decoded and checked against its key, for ``core.handle``; else a Malformed event."""
    if on_frame is not None and payload[:2] == pr.W_MAGIC:
        out = on_frame(key, payload, now)
        if out is not None:
            return out
    try:
        msg = pr.decode(payload, max_bytes, finite_W=not core.W_range_checked)
        routes.check(keys, key, msg)
    except pr.ProtocolError as e:
        return Malformed(key, e.reason, str(e))
    return msg
