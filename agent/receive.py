"""The agent core's receiving side of the critic: every W_j(t), T_c per neighbour and round, the hot path.

Two doors, one verdict. ``on_W`` takes a decoded message (``dnpg sim``'s in-memory bus; any W the shell decoded
and checked with ``dnpg.wire.protocol.decode`` and ``routes.check``); ``on_W_frame`` takes the bytes of a W frame
as they came off the wire, with the key they came on, and settles the common case itself: the W_j(t) the current
step of the current round waits for, from a neighbour of that step's phase, on that phase's key, in a frame whose
every byte but round, step and seq is the one that neighbour's frames have (``dnpg.wire.wframe.expected_frame``: run
id, sender, shape, version, padding). Those bytes are exactly the frames ``decode`` + ``routes.check`` accept from
that sender, so the verdict needs nothing but two byte comparisons, the 24 bytes of round, step and seq, and the
range check. Everything else (another step, another round, a resend, a duplicate, anything malformed or out of
range) returns None: the shell then decodes it and hands it to ``on_W``, which decides as before. Either door ends
in the same inbox entry and the same ``_advance``: the bits and the counters do not depend on the door
(``tests/test_receive.py`` feeds both the same frames, hostile ones included).
"""
from __future__ import annotations

import struct

import numpy as np

from dnpg.wire import protocol as pr
from dnpg.wire.machine import Instruction
from dnpg.wire.wframe import expected_frame, frame_matches

_RSQ = struct.Struct("<qqq")  # round, step, seq: bytes 8..32 of a W frame
_view, _F8 = np.frombuffer, np.dtype("<f8")


class Receive:
    """The mixin of ``agent.core.AgentCore`` that receives W_j(t) (its state: ``inbox``, ``r``, ``ws``, ...)."""

    def _frames_expected(self) -> None:
        """key of (j, phase) -> (j, phase, what j's frames look like: ``wframe.expected_frame``), for every neighbour
        j of every phase."""
        self._frame_of: dict[str, tuple] = {}
        for phase, nbrs in enumerate(self.phase_nbrs):
            for j in nbrs:
                self._frame_of[self.keys.W(j, phase)] = (j, phase, expected_frame(self.keys.run, f"agent/{j}",
                                                                                   self._W_shape))

    def on_W_frame(self, key: str, payload: bytes, now: float) -> list[Instruction] | None:
        """A W frame off the wire: the instructions, if it is the W_j(t) the current step waits for (it then
        counts exactly as ``on_W`` would count it); None for anything else: decode it, check it, ``handle`` it."""
        e = self._frame_of.get(key)
        if e is None or not frame_matches(payload, e[2]):
            return None
        j, phase, frame = e
        rnd, step, seq = _RSQ.unpack_from(payload, 8)
        rs = self.r
        if (rnd != rs.k or step != rs.t or seq < 0 or not 0 <= step < rs.end
                or (rnd * self.T_c + step) % self.period != phase):
            return None
        inbox = self.inbox
        box = inbox.get((rnd, step))
        if box is not None and j in box:
            return None  # a duplicate: on_W counts it
        w = _view(payload, _F8, self.ws.size, frame[2])  # the data, read in place at its offset
        far = self.ws.distance(w)
        if not far <= self._radius_ok:
            return None  # out of range or not finite: on_W rejects it
        self.stats["W_received"] += 1
        mix = self._mix(step)
        nbrs = mix.nbrs
        if box is None:
            if nbrs == (j,):  # the step needs this W only: mixed at once, past the inbox
                return self._mix_now(step, mix, [w], far, now)
            inbox[(rnd, step)] = box = {j: (w, far, None)}
        else:
            box[j] = (w, far, None)
        if not nbrs:
            return self._advance(now)
        Ws, far = [], 0.0  # the row's W_j(t) in its order, and their largest distance from W(0) (each finite, >= 0)
        for k in nbrs:
            got = box.get(k)
            if got is None:
                return []  # the step still waits for W_k(t) (where _advance would stop, with nothing to do)
            Ws.append(got[0])
            if got[1] > far:
                far = got[1]
        del inbox[(rnd, step)]  # the step's last W_j(t): mixed at once, as _advance would mix it
        return self._mix_now(step, mix, Ws, far, now)

    def _mix_now(self, step: int, mix, Ws: list, far: float, now: float) -> list[Instruction]:
        """Critic step ``step`` with its neighbours' W_j(t) ``Ws`` (all in), then what ``_advance`` would do next."""
        out = self._critic_step(step, mix, Ws, far, now)
        rs = self.r
        t = rs.t
        if t < rs.end and rs.mix_next.nbrs and (rs.k, t) not in self.inbox:
            return out  # the next step waits for its W_j(t + 1): nothing else to do (what _advance would find)
        return out + self._advance(now)

    def on_W(self, msg: pr.WMsg, now: float) -> list[Instruction]:
        """A decoded W_j(t)."""
        v = self._W_verdict(msg)
        if type(v) is not tuple:
            return [] if v is None else self._reject(v, f"W from {msg.sender}, round {msg.round} step {msg.step}")
        self.stats["W_received"] += 1
        rs = self.r
        return self._advance(now) if msg.step == rs.t and msg.round == rs.k else []

    def check_W(self, msg: pr.WMsg) -> str | None:
        v = self._W_verdict(msg, keep=False)
        return v if isinstance(v, str) else None

    def _W_verdict(self, msg: pr.WMsg, keep: bool = True) -> str | None | tuple[np.ndarray, float]:
        """A W_j(t): the rejection reason; None to drop it unread (stale: a resend, or a step already mixed without
        it); or, to keep it, (W_j(t), its distance from W(0)) -- put in the inbox with ``keep`` (without it,
        ``check_W``: a pure test, nothing changes). The range check comes first: it is also the finite check (the
        shell skips that pass), so a malformed W is counted even when it is stale."""
        W = msg.W
        if W.shape != self._W_shape or W.dtype != "<f8":
            return "shape"
        j = self._sender_ids.get(msg.sender)
        if j is None:
            return "sender"
        got = self.ws.receive(W.data)  # (a read-only view of W_j(t), its distance from W(0)): one pass
        if not got[1] <= self._radius_ok:  # every W_j(t) a peer sends is projected onto S_B^W
            return "range" if np.isfinite(got[0]).all() else "nonfinite"
        rnd, step, rs = msg.round, msg.step, self.r
        if rnd < rs.k or (rnd == rs.k and step < rs.t):
            return None  # stale
        if rnd > rs.k + 1 or step >= self.T_c:
            return "window"
        if j not in self.phase_nbrs[(rnd * self.T_c + step) % self.period]:
            return "phase"  # published on the key of a phase in which j is our neighbour, for a step of another
        box = self.inbox.get((rnd, step))
        if box is not None and j in box:
            return "duplicate"  # the first W_j(t) counts; a second one cannot replace it
        if keep:  # the message is kept with its view: in dnpg sim it is the sender's frame, which it must not reuse
            entry = (got[0], got[1], msg)
            if box is None:
                self.inbox[(rnd, step)] = {j: entry}
            else:
                box[j] = entry
        return got
