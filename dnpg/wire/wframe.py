"""The frames a sender writes its W_i(t) into (the hot path's outgoing side; the frame format: dnpg.wire.protocol)."""
from __future__ import annotations

import math
import struct
import sys
from dataclasses import dataclass

import numpy as np

from dnpg.wire.protocol import _DIMS, _W_HEAD, VERSION, W_MAGIC, Vector, WMsg


def frame_head(run: str, sender: str, shape: list[int]) -> bytes:
    """The header of every W frame ``sender`` writes in ``run`` with round, step and seq 0 (bytes 8..32 hold
    them): its fixed part, the same in all of them."""
    r, snd = run.encode(), sender.encode()
    head = _W_HEAD.pack(W_MAGIC, VERSION, len(shape), len(r), len(snd), 0, 0, 0) + _DIMS[len(shape)].pack(*shape)
    return head + r + snd + bytes(-(len(head) + len(r) + len(snd)) % 8)


def expected_frame(run: str, sender: str, shape: list[int]) -> tuple[bytes, bytes, int, int]:
    """What every W frame of ``sender`` in ``run`` looks like: (its bytes 0..8, its bytes from 32 to the data, the
    data's offset, the frame's length). A payload with exactly these bytes there is a frame ``decode`` and
    ``routes.check`` accept from ``sender`` on its keys (only round, step and seq, bytes 8..32, are left to check):
    the receiver's shortcut past decoding (agent.receive)."""
    head = frame_head(run, sender, shape)
    return head[:8], head[32:], len(head), len(head) + 8 * math.prod(shape)


def frame_matches(payload: bytes, expected: tuple[bytes, bytes, int, int]) -> bool:
    """Whether ``payload`` has the bytes of an :func:`expected_frame` (round, step and seq aside)."""
    head8, tail, start, size = expected
    return len(payload) == size and payload[:8] == head8 and payload[32:start] == tail


class WFrames:
    """The frames one sender writes its W_i(t) into, each with the W message that travels in it: the critic kernel
    writes W_i(t+1) straight into a frame's data (``take``), ``message`` stamps round, step and seq into the frame's
    header and its message -- no copy, no new object on the way out.

    A frame is taken again only once nothing but this pool refers to its bytes or its message (CPython's reference
    counts: no message on an in-memory bus or in a receiver's inbox, no payload in a resend buffer), and never the
    one the caller names as busy (the frame of its own W_i(t), which the next step reads). A numpy view of the data
    holds neither (numpy keeps the buffer alive by other means): whoever keeps such a view keeps the message too, as
    the agent's inbox does."""

    def __init__(self, run: str, sender: str, shape: list[int]):
        self.shape, self.n = list(shape), math.prod(shape)
        self.head = frame_head(run, sender, shape)
        self.run, self.sender = run, sender
        self.pool: list[Frame] = []

    def take(self, busy: "Frame | None" = None) -> "Frame":
        """A free frame (``Frame.data``: a writable float64 view of its n floats)."""
        refs = sys.getrefcount
        for f in self.pool:
            if f is not busy and refs(f.buf) <= f.free_buf and refs(f.msg) <= f.free_msg:
                return f
        f = self._new()
        f.free_buf, f.free_msg = sys.getrefcount(f.buf), sys.getrefcount(f.msg)  # what the frame alone holds
        self.pool.append(f)
        return f

    def _new(self) -> "Frame":
        buf = bytearray(len(self.head) + 8 * self.n)
        buf[:len(self.head)] = self.head
        return Frame(buf, np.frombuffer(buf, "<f8", self.n, len(self.head)),
                     WMsg(self.run, self.sender, 0, 0, Vector("<f8", self.shape, memoryview(buf)[len(self.head):]), 0,
                          frame=buf))

    @staticmethod
    def message(f: "Frame", rnd: int, step: int, seq: int) -> WMsg:
        """The W message of a taken frame, its header stamped with round, step and seq."""
        struct.pack_into("<qqq", f.buf, 8, rnd, step, seq)
        m = f.msg
        m.round, m.step, m.seq = rnd, step, seq
        return m


@dataclass(slots=True)
class Frame:
    """One outgoing W frame of a :class:`WFrames` pool: its bytes, a float64 view of its data, its message."""
    buf: bytearray
    data: np.ndarray
    msg: WMsg
    free_buf: int = 0  # the reference counts of buf and msg when only the pool holds them
    free_msg: int = 0
