"""The sender's half of the message log's W stream: an agent logs the W_i(t) it publishes (``WLog`` messages).

With ``--record sample`` the recorder subscribes to every route but the W stream (``routes.recorder_subscriptions``):
the per-step W_i(t), T_c per agent per round and almost all the bytes of a run, would otherwise be copied by the
router to one more subscriber and decoded by one more process (measured in bench/recording.py: a subscriber that
drops every sample already costs about 5% of the run's CPU). Instead each agent's node keeps, for every W message
it puts, its key's phase, round, step, seq, wire size and the wall clock of the put, and at the end of the round
(when it publishes anything but a W: its theta or report) computes each message's xxh3-128 and norm -- while it
waits for the next round anyway -- and sends them as one :class:`dnpg.wire.protocol.WLog` on ``agent/<i>/wlog``.
The recorder writes one W record per entry, as it would have for the message itself.

Only while a subscriber matches ``agent/<i>/wlog`` (Zenoh's matching status: the recorder of ``dnpg run`` or a
``dnpg recorder`` attached later); without one nothing is kept. Frames are kept by reference (no copy) up to
:attr:`WLogTap.KEEP_BYTES`; past that the entries go out at once.
"""
from __future__ import annotations

import math
import time

import numpy as np
from xxhash import xxh3_128_hexdigest

from dnpg.wire import protocol as pr
from dnpg.wire.routes import Keys


class WLogTap:
    KEEP_BYTES = 8 << 20  # W frames held for the next WLog before it is sent anyway

    def __init__(self, shell, keys: Keys, ident: int, shape: list[int]):
        self.shell, self.key = shell, keys.wlog(ident)
        self.pub = shell.publisher(self.key)  # declared now: its matching status is known before round 0
        self.run, self.sender, self.shape = keys.run, f"agent/{ident}", list(shape)
        self.kept: list[tuple[int, pr.WMsg, int, int]] = []  # (phase, message, wire bytes, put time ns)
        self.bytes = 0
        self.active = False  # a subscriber matched at the last look
        self.seq = self.sent = self.entries = 0

    def matched(self) -> bool:
        try:
            return bool(self.pub.matching_status.matching)
        except Exception:  # a closing session
            return False

    def add(self, key: str, msg: pr.WMsg, size: int) -> None:
        """A W message just put on ``key``."""
        if not self.active:
            self.active = self.matched()
            if not self.active:
                return
        self.kept.append((int(key.rsplit("/", 1)[1]), msg, size, time.time_ns()))
        self.bytes += size
        if self.bytes >= self.KEEP_BYTES:
            self.flush()

    def flush(self) -> None:
        """Digest what is kept and send it (if a subscriber still matches; else drop it)."""
        kept, self.kept, self.bytes = self.kept, [], 0
        self.active = self.matched()
        if not kept or not self.active:
            return
        for at in range(0, len(kept), pr.WLOG_MAX):
            self._send(kept[at:at + pr.WLOG_MAX])

    def _send(self, part: list[tuple[int, pr.WMsg, int, int]]) -> None:
        norms, digests = [], []
        for _, m, _, _ in part:
            arr = np.frombuffer(m.W.data, "<f8")
            norms.append(math.sqrt(float(arr.dot(arr))))
            digests.append(xxh3_128_hexdigest(m.W.data))
        self.seq += 1
        msg = pr.WLog.model_construct(
            run=self.run, sender=self.sender, round=part[0][1].round, step=0, seq=self.seq, shape=self.shape,
            rounds=[m.round for _, m, _, _ in part], steps=[m.step for _, m, _, _ in part],
            phases=[p for p, _, _, _ in part], seqs=[m.seq for _, m, _, _ in part],
            wire_bytes=[s for _, _, s, _ in part], pub_ns=[t for _, _, _, t in part], norms=norms, digests=digests)
        self.shell.put(self.key, pr.encode(msg))
        self.sent += 1
        self.entries += len(part)
