"""The sender's half of the message log's W stream: an agent logs the W_i(t) it publishes (``WLog`` messages).

With ``--record sample`` the recorder subscribes to every route but the W stream (``routes.recorder_subscriptions``):
the per-step W_i(t), T_c per agent per round and almost all the bytes of a run, would otherwise be copied by the
router to one more subscriber and decoded by one more process (bench/recording.py: a subscriber that only drops
every sample costs 11-15% of the run's CPU). Instead each agent's node notes, for every W message it puts, its
round, step, key's phase, seq, wire size, the wall clock of the put, and the xxh3-128 and L2 norm of its float64
bytes (about 2 us, while the frame it just wrote is in the cache: no frame is kept), and at the end of the round
(when it publishes anything but a W: its theta or report) sends them as one :class:`dnpg.wire.protocol.WLog` on
``agent/<i>/wlog``. The recorder writes one W record per entry, as it would have for the message itself.

Only while a subscriber matches ``agent/<i>/wlog`` (Zenoh's matching status, kept by a matching listener): the
recorder of ``dnpg run`` or a ``dnpg recorder`` attached later; without one nothing is computed or kept. At most
:attr:`WLogTap.KEEP` entries wait for the round's end; past that they go out at once.
"""
from __future__ import annotations

import time

from dnpg.wire import protocol as pr
from dnpg.wire.routes import Keys


class WLogTap:
    KEEP = 4096  # entries held for the next WLog before it is sent anyway (one WLog holds at most WLOG_MAX)

    def __init__(self, shell, keys: Keys, ident: int, shape: list[int]):
        self.shell, self.key = shell, keys.wlog(ident)
        self.pub = shell.publisher(self.key)  # declared now: its matching status is known before round 0
        self.run, self.sender, self.shape = keys.run, f"agent/{ident}", list(shape)
        self.kept: list[tuple] = []  # (round, step, phase, seq, wire bytes, put time ns, norm, xxh3-128)
        # whether a subscriber matches: told by Zenoh when it changes (a query per W put costs 1.5 us), and looked
        # at again at every flush
        self.listener = self.pub.declare_matching_listener(self._on_matching)
        self.active = self.matched()
        self.seq = self.sent = self.entries = 0

    def _on_matching(self, status) -> None:  # a Zenoh thread
        self.active = bool(status.matching)

    def matched(self) -> bool:
        try:
            return bool(self.pub.matching_status.matching)
        except Exception:  # a closing session
            return False

    def add(self, key: str, msg: pr.WMsg, size: int) -> None:
        """A W message just put on ``key``: its entry, digest and norm taken while its frame is in the cache."""
        if not self.active:
            return
        self.kept.append((msg.round, msg.step, int(key.rsplit("/", 1)[1]), msg.seq, size, time.time_ns(),
                          *pr.W_summary(msg.W.data)))
        if len(self.kept) >= self.KEEP:
            self.flush()

    def flush(self) -> None:
        """Send what is kept (if a subscriber still matches; else drop it)."""
        kept, self.kept = self.kept, []
        self.active = self.matched()
        if not kept or not self.active:
            return
        for at in range(0, len(kept), pr.WLOG_MAX):
            part = kept[at:at + pr.WLOG_MAX]
            rounds, steps, phases, seqs, sizes, times, norms, digests = (list(c) for c in zip(*part))
            self.seq += 1
            msg = pr.WLog.model_construct(
                run=self.run, sender=self.sender, round=rounds[0], step=0, seq=self.seq, shape=self.shape,
                rounds=rounds, steps=steps, phases=phases, seqs=seqs, wire_bytes=sizes, pub_ns=times, norms=norms,
                digests=digests)
            self.shell.put(self.key, pr.encode(msg))
            self.sent += 1
            self.entries += len(part)
