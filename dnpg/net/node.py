"""The shell of every role: one core behind one Zenoh session, and the one loop that runs it.

Zenoh delivers each sample on one of its own threads. The node decodes and checks it there (``dnpg.wire.protocol``,
``dnpg.wire.routes.check``), hands the message -- or, if it was malformed, a ``Malformed`` event -- to the core under
a lock, and carries out the core's instructions at once: no queue, no hand-over to another thread on the critical
path. A W frame goes to the core's own door first (the agent's ``on_W_frame``); the lone W_i(t) a step answers
with is put at once (``_put_W``), before the general instruction loop. The main thread only ticks the core
(deadlines, re-requests) and watches for SIGINT/SIGTERM.

Instructions (``dnpg.wire.machine``): Publish is encoded and put here, and kept for a Resend; Rejected is logged
(the first 20 of a reason, then every 1000th); Defer hands its event to the core right away (after what came
before it); Checkpoint, Rows, Status and Finished go to the role's handlers (``on``), and after a Finished the
loop ends. A Resend from the coordinator is answered here, never by a core:
every message published for rounds >= k - 1 is put again, of the W_i(t) stream only the last ``w_keep`` -- what a
stuck neighbour can be waiting for -- not a round's T_c vectors.
"""
from __future__ import annotations

import logging
import sys
import threading
import time
from collections import deque
from types import SimpleNamespace
from typing import Callable

from dnpg.errors import UserError
from dnpg.net.transport import Shell, client_config, shm_pool_bytes
from dnpg.net.wlog import WLogTap
from dnpg.wire import protocol as pr
from dnpg.wire import routes
from dnpg.wire.machine import (Checkpoint, Core, Defer, Finished, Instruction, Link, Notice, Publish, Rejected, Tick,
                               Token, received)


log = logging.getLogger("dnpg.node")


def join(cfg, who: str, connect: list[str], user: str | None) -> Shell:
    """Open the Shell; a router that refuses us (wrong or missing credentials, over TLS also a CA or a
    certificate that is not the run's) or is not there is one line."""
    try:
        return Shell(cfg)
    except Exception as e:  # zenoh.ZError after connect/timeout_ms: the router never accepted the session
        why = str(e).split(" at /")[0].split(". ")[-1]
        tls = any(ep.startswith("tls/") for ep in connect)
        raise UserError(f"{who}: cannot join the router at {', '.join(connect)} as "
                        f"{user or 'an unauthenticated client'} ({why}): wrong or missing --secret"
                        f"{' (a CA or certificate not of this run, or a router name its certificate lacks)' if tls else ''}, "
                        f"or no router there") from None


USERS = {"agent": "agent-{}", "env": "envserver", "coord": "coordinator", "recorder": "recorder"}


def check_connect(connect: list[str], auth: dict, role: str | None = None, ident: int | str = 0) -> None:
    """Before joining (one line, exit 2 each): the --secret is this process's own (agent 1 with agent 2's
    file would be refused every key by the router's ACL, silently); with a --tls secret every --connect
    endpoint is tls/, without one none is."""
    from dnpg.net.tls import TLS_KEY, check_endpoints
    user, expected = auth.get("transport/auth/usrpwd/user"), USERS.get(role or "", "").format(ident)
    if user is not None and expected and user != expected:
        raise UserError(f"--secret: the file is {user}'s, not {expected}'s: every process needs its own secret file")
    check_endpoints(connect, any(k.startswith(TLS_KEY) for k in auth), "--connect")


class Node:
    def __init__(self, core: Core, connect: list[str], run: str, *, max_bytes: int = pr.MAX_MESSAGE_BYTES,
                 lease_ms: int | None = None, extra_json5: dict | None = None,
                 on: dict[type, Callable] | None = None, resend: bool = False, w_keep: int = 2, write_ahead: bool = False,
                 watch_tokens: bool = False, tick_s: float = 0.1,
                 w_log: list[int] | None = None):
        # Zenoh delivers on its own threads, which need the GIL to hand a sample over: a short switch
        # interval (default 5 ms) keeps that hand-over from waiting behind another thread's compute.
        sys.setswitchinterval(0.0002)
        self._state(core, run, max_bytes, on, resend, w_keep, write_ahead, tick_s)
        user = (extra_json5 or {}).get("transport/auth/usrpwd/user")
        check_connect(connect, extra_json5 or {}, core.role, core.ident)
        self.shell = join(client_config(connect, lease_ms=lease_ms, shm_pool=shm_pool_bytes(max_bytes),
                                        **(extra_json5 or {})),
                          f"{core.role} {core.ident}", connect, user)
        for expr in core.subscriptions():
            self.shell.subscribe(expr, self._on_sample)
        # an agent logs the W_i(t) it puts for the message log (w_log: W's shape; dnpg.net.wlog)
        self.wlog = WLogTap(self.shell, self.keys, core.ident, w_log) if w_log is not None else None
        if watch_tokens:
            prefix = self.keys.alive_prefix
            self.shell.watch_liveliness(f"{prefix}**", lambda k: self._event(Token(k.removeprefix(prefix), True)),
                                        lambda k: self._event(Token(k.removeprefix(prefix), False)))

    def _state(self, core: Core, run: str, max_bytes: int, on: dict[type, Callable] | None, resend: bool, w_keep: int,
               write_ahead: bool, tick_s: float) -> None:
        self.core, self.keys, self.max_bytes = core, routes.Keys(run), max_bytes
        self.on_frame = getattr(core, "on_W_frame", None)  # a core's door for raw W frames (the agent's hot path)
        self.on = on or {}
        self.tick_s, self.t0 = tick_s, time.monotonic()
        self.lock = threading.Lock()
        self.serving = self.served = False
        self.pending: list = []  # samples (key, payload) and events that came before serve()
        self.finished: Finished | None = None
        self.done = threading.Event()
        # the resend buffer (what a Resend puts again): (round, key, payload) of rounds >= k - 1, no W; the last W_i(t)
        self.sent: list[tuple[int, str, bytes]] | None = [] if resend else None
        self.sent_W: deque[tuple[int, str, bytes]] = deque(maxlen=max(1, w_keep))
        self.write_ahead = write_ahead
        self.resent = 0
        self.link_up: bool | None = None

    @classmethod
    def detached(cls, core: Core, run: str, put: Callable[[str, bytes], None], *, max_bytes: int = pr.MAX_MESSAGE_BYTES,
                 resend: bool = False, w_keep: int = 2) -> "Node":
        """A serving node without a Zenoh session (tests, benches): samples go in through ``_on_sample`` as a Zenoh
        thread would deliver them, and what it puts goes to ``put(key, payload)``; no W log, no handlers."""
        self = cls.__new__(cls)
        self._state(core, run, max_bytes, None, resend, w_keep, False, 0.1)
        self.shell, self.wlog, self.serving = SimpleNamespace(put=put), None, True
        return self

    def now(self) -> float:
        return time.monotonic() - self.t0

    # ---- delivery (Zenoh threads) ------------------------------------------------------------
    def _on_sample(self, sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        with self.lock:
            if self.serving:
                self._deliver(key, payload)
            elif not self.served:
                self.pending.append((key, payload))

    def _deliver(self, key: str, payload: bytes) -> None:
        """Under the lock: decode, check, hand to the core, carry out what it says (``machine.received``: a W frame
        the current step waits for goes through the agent's own door, undecoded)."""
        got = received(self.core, self.keys, key, payload, self.max_bytes, self.now(), self.on_frame)
        if type(got) is list:
            self._run(got)
            return
        if getattr(got, "kind", None) == "resend":  # answered here, never by a core
            if self.sent is not None:
                self._resend(got)
            return
        self._run(self.core.handle(got, self.now()))

    def _event(self, ev) -> None:
        with self.lock:
            if self.serving:
                self._run(self.core.handle(ev, self.now()))
            elif not self.served:
                self.pending.append(ev)

    def _put_W(self, key: str, msg: pr.WMsg) -> None:
        """A W_i(t) put now: remembered for a Resend, put, noted in the W log."""
        payload = pr.encode(msg)
        if self.sent is not None:
            self._remember(msg.round, key, payload, True)
        self.shell.put(key, payload)
        if self.wlog is not None:
            self.wlog.add(key, msg, len(payload))

    def _run(self, instructions: list[Instruction]) -> None:
        if len(instructions) < 2:  # the consensus loop's answers: nothing, or the next W_i(t)
            if not instructions:
                return
            ins = instructions[0]
            if type(ins) is Publish and type(ins.msg) is pr.WMsg:
                self._put_W(ins.key, ins.msg)
                return
        # write-ahead (a role whose checkpoint keeps its resend buffer): what comes before a Checkpoint is remembered, the
        # checkpoint written, and only then put: a process killed in between resumes with it and resends it
        last_ckpt = max((n for n, i in enumerate(instructions) if type(i) is Checkpoint), default=-1) \
            if self.write_ahead else -1
        held: list[tuple[str, bytes]] = []
        round_out = False  # a message other than W_i(t) went out: the round's W log follows it
        for idx, ins in enumerate(instructions):
            if type(ins) is Publish:
                is_W = type(ins.msg) is pr.WMsg
                if is_W and idx >= last_ckpt:
                    self._put_W(ins.key, ins.msg)
                    continue
                payload = pr.encode(ins.msg)
                if self.sent is not None:
                    self._remember(ins.msg.round, ins.key, payload, is_W)
                if idx < last_ckpt:
                    held.append((ins.key, payload))
                else:
                    self.shell.put(ins.key, payload)
                if self.wlog is not None:
                    if is_W:
                        self.wlog.add(ins.key, ins.msg, len(payload))
                    else:
                        round_out = True
            elif type(ins) is Checkpoint and held:
                handler = self.on.get(Checkpoint)
                if handler is not None:
                    handler(ins)
                for key, payload in held:
                    self.shell.put(key, payload)
                held.clear()
            elif type(ins) is Rejected:
                n = self.core.rejected.get(ins.reason, 0)
                if n <= 20 or n % 1000 == 0:
                    log.warning("rejected message: %s (%s) (%d so far)", ins.reason, ins.detail, n)
            elif type(ins) is Notice:
                log.warning("%s", ins.text)
            elif type(ins) is Defer:  # what came before it is out: now the deferred work
                self._run(self.core.handle(ins.event, self.now()))
            else:
                handler = self.on.get(type(ins))
                if handler is not None:
                    handler(ins)
                if type(ins) is Finished:
                    self.finished = ins
                    self.done.set()
        if round_out and self.wlog.kept:
            self.wlog.flush()

    # ---- resend ----------------------------------------------------------------------------
    def _remember(self, k: int, key: str, payload: bytes, is_W: bool) -> None:
        if is_W:
            self.sent_W.append((k, key, payload))
            return
        if self.sent and k > self.sent[-1][0]:
            self.sent = [e for e in self.sent if e[0] >= k - 1]
        self.sent.append((k, key, payload))

    def _resend(self, msg: pr.Resend) -> None:
        entries = [e for e in [*(self.sent or []), *self.sent_W] if e[0] >= msg.round - 1]
        for _, key, payload in entries:
            self.shell.put(key, payload)
        self.resent += len(entries)
        log.info("resend for round %d: published %d messages again", msg.round, len(entries))

    # ---- the loop ----------------------------------------------------------------------------
    def serve(self, first: list[Instruction] = ()) -> Finished | None:
        """Declare the liveliness token, carry out ``first``, then deliver and tick until Finished (returned) or a
        signal (None)."""
        self.shell.token(self.keys.alive(self.core.role, self.core.ident))
        with self.lock:
            self.serving = True
            self._run(list(first))
            for item in self.pending:
                if self.finished:
                    break
                if isinstance(item, tuple):
                    self._deliver(*item)
                else:
                    self._run(self.core.handle(item, self.now()))
            self.pending.clear()
        while not self.finished and not self.shell.stop.is_set():
            self.done.wait(self.tick_s)
            up = bool(list(self.shell.session.info.routers_zid()))
            with self.lock:
                if self.finished:
                    break
                if up != self.link_up:
                    self.link_up = up
                    self._run(self.core.handle(Link(up), self.now()))
                self._run(self.core.handle(Tick(), self.now()))
        with self.lock:
            self.serving, self.served = False, True  # late samples are dropped from here on
        return self.finished

    def close(self) -> None:
        if sum(self.core.rejected.values()):
            log.info("rejected messages by reason: %s", dict(self.core.rejected))
        if self.wlog is not None and self.lock.acquire(timeout=2.0):  # a delivery thread may still hold it
            try:
                self.wlog.flush()  # the last round's W log, if it is still owed
            finally:
                self.lock.release()
        self.shell.close()
