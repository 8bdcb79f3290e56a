"""The thin Zenoh shell around a sans-IO core: one OS process per role.

Zenoh callbacks only enqueue (key, bytes); the main thread decodes, validates against the
key, hands the message to the core and publishes what the core returns. A message that
fails decoding or validation is rejected: counted per reason, logged, dropped — the process
keeps running and the core never sees it. SIGINT/SIGTERM, a Stop message or the core's
own end close the session (a process with callback subscribers must close it to exit).

With ``replay=True`` the node remembers what it published for the last two rounds and publishes
it again when the coordinator asks (``Resend``: a process restarted, or the router came back and
puts made while it was down were lost); receivers drop duplicates. Of the W_i(t) stream it keeps
only the last ``w_keep`` messages: a neighbour stuck at step t waits for a W_i(t) that is among
them (i cannot run more than one schedule period past a step it shares with a waiting neighbour),
so a Resend costs a handful of messages, not a round's T_c vectors.
"""
from __future__ import annotations

import logging
import queue
import sys
import threading
import time
from collections import Counter, deque
from typing import Callable

import torch

from dnpg.wire import protocol as pr
from dnpg.errors import UserError
from dnpg.net.transport import Shell, client_config

log = logging.getLogger("dnpg.node")


def join(cfg, who: str, connect: list[str], user: str | None) -> Shell:
    """Open the Shell; a router that refuses us (wrong or missing credentials) or is not there is one line."""
    try:
        return Shell(cfg)
    except Exception as e:  # zenoh.ZError after connect/timeout_ms: the router never accepted the session
        why = str(e).split(" at /")[0].split(". ")[-1]
        raise UserError(f"{who}: cannot join the router at {', '.join(connect)} as "
                        f"{user or 'an unauthenticated client'} ({why}): wrong or missing --secret, "
                        f"or no router there") from None


class RejectCounter(Counter):
    """Rejections by reason; every increment is logged (the first 20 of a reason, then every 1000th).
    Cores write their misfits (shape, window, range, duplicate, ...) into the same object."""

    def __setitem__(self, reason: str, count: int) -> None:
        super().__setitem__(reason, count)
        if count <= 20 or count % 1000 == 0:
            log.warning("rejected message: %s%s (%d so far)", reason, self.__dict__.get("detail", ""), count)
        self.__dict__["detail"] = ""

    def add(self, reason: str, detail: str) -> None:
        self.__dict__["detail"] = f" ({detail})"
        self[reason] += 1


class Node:
    def __init__(self, core, role: str, ident: int | str, connect: list[str], run: str,
                 lease_ms: int | None = None, extra_json5: dict | None = None, replay: bool = False,
                 w_keep: int = 2):
        torch.set_num_threads(1)
        # Zenoh delivers on its own threads, which need the GIL to hand a sample over: a short switch
        # interval (default 5 ms) keeps that hand-over from waiting behind the main thread's compute.
        sys.setswitchinterval(0.0002)
        self.core, self.role, self.ident = core, role, ident
        self.keys = pr.Keys(run)
        self.inbox: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self.rejected: Counter[str] = RejectCounter()
        if hasattr(core, "rejected"):  # the core counts misfits (shape, window, range) in the same counter
            core.rejected = self.rejected
        self.accepted = 0
        # payload cap before decoding: the largest message this problem can need, with headroom
        self.max_bytes = pr.message_cap(core.p) if hasattr(core, "p") else pr.MAX_MESSAGE_BYTES
        self.stopped_by: str | None = None
        self.lock = threading.Lock()
        self.inline_handler: Callable[[pr.Header], list] | None = None
        self.stop_received = threading.Event()
        self.replay: list[tuple[int, str, bytes]] | None = [] if replay else None  # (round, key, payload), no W
        self.replay_W: deque[tuple[int, str, bytes]] = deque(maxlen=max(1, w_keep))  # the last W_i(t) messages
        self.resent = 0
        self.shell = join(client_config(connect, lease_ms=lease_ms, **(extra_json5 or {})), f"{role} {ident}",
                          connect, (extra_json5 or {}).get("transport/auth/usrpwd/user"))
        exprs = core.subscriptions()
        extra = [k for k in (self.keys.stop, self.keys.resend if replay else None) if k and k not in exprs]
        for expr in exprs + extra:  # every process hears Stop once
            self.shell.subscribe(expr, self._on_sample)

    def announce(self) -> None:
        """Declare the liveliness token once every subscriber is in place."""
        self.shell.token(self.keys.alive(self.role, self.ident))

    def _on_sample(self, sample) -> None:  # Zenoh thread
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        with self.lock:
            if self.inline_handler is None:  # not looping inline (yet): the main thread handles it
                self.inbox.put((key, payload))
                return
            self._deliver(key, payload)

    def _deliver(self, key: str, payload: bytes) -> None:
        """Inline mode, under the lock: validate, hand to the core, publish its answer at once."""
        msg = self._validate(key, payload)
        if msg is None:
            return
        outs = self.inline_handler(msg)
        self.publish(outs)
        if isinstance(msg, pr.Stop):
            self.stopped_by = "stop"
            self.stop_received.set()

    def publish(self, outs) -> None:
        for o in outs:
            payload = pr.encode(o.msg)
            self.shell.put(o.key, payload)
            if self.replay is not None:
                self._remember(o.msg.round, o.key, payload, o.msg.kind == "W")

    def _remember(self, k: int, key: str, payload: bytes, is_W: bool) -> None:
        if is_W:
            self.replay_W.append((k, key, payload))
            return
        if self.replay and k > self.replay[-1][0]:
            self.replay = [e for e in self.replay if e[0] >= k - 1]
        self.replay.append((k, key, payload))

    def _resend(self, msg: pr.Resend) -> None:
        entries = [e for e in [*(self.replay or []), *self.replay_W] if e[0] >= msg.round - 1]
        for _, key, payload in entries:
            self.shell.put(key, payload)
        self.resent += len(entries)
        log.info("resend for round %d: published %d messages again", msg.round, len(entries))

    def receive(self, timeout: float) -> pr.Header | None:
        """Next valid message within ``timeout`` s (None if none); rejections are counted."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            try:
                key, payload = self.inbox.get(timeout=max(left, 0.0)) if left > 0 else self.inbox.get_nowait()
            except queue.Empty:
                return None
            msg = self._validate(key, payload)
            if msg is not None:
                return msg

    def _validate(self, key: str, payload: bytes) -> pr.Header | None:
        try:
            msg = pr.decode(payload, self.max_bytes)
            pr.check(self.keys, key, msg)
        except pr.ProtocolError as e:
            self.rejected.add(e.reason, f"on {key}: {e}")
            return None
        self.accepted += 1
        if isinstance(msg, pr.Resend):  # handled here, never by the core
            if self.replay is not None:
                self._resend(msg)
            return None
        return msg

    def loop_inline(self, handle: Callable[[pr.Header], list], tick: Callable[[], list] | None = None,
                    interval: float = 0.02) -> None:
        """Like ``loop``, but messages are handled on the Zenoh thread that delivers them (one thread
        hop less per message on the critical path); the main thread only runs ``tick`` under the lock."""
        with self.lock:
            self.inline_handler = handle
            while not self.inbox.empty() and not self.stop_received.is_set():
                self._deliver(*self.inbox.get_nowait())
        while not self.shell.stop.is_set() and not self.stop_received.wait(interval):
            if tick is not None:
                with self.lock:
                    self.publish(tick())
        with self.lock:
            self.inline_handler = None
        if self.shell.stop.is_set() and self.stopped_by is None:
            self.stopped_by = "signal"

    def loop(self, handle: Callable[[pr.Header], list], tick: Callable[[], list] | None = None,
             done: Callable[[], bool] = lambda: False, interval: float = 0.05) -> None:
        """Deliver messages to ``handle`` until Stop, a signal or ``done()``; ``tick`` runs between."""
        while not self.shell.stop.is_set() and not done():
            msg = self.receive(interval)
            if msg is not None:
                if isinstance(msg, pr.Stop):
                    self.stopped_by = "stop"
                    self.publish(handle(msg))
                    return
                self.publish(handle(msg))
            if tick is not None:
                self.publish(tick())
        if self.shell.stop.is_set():
            self.stopped_by = "signal"

    def close(self) -> None:
        if sum(self.rejected.values()):
            log.info("rejected messages by reason: %s", dict(self.rejected))
        self.shell.close()
