"""The W frame: the wire form of a W_i(t) message (the hot path), its encoder and its checked decoder, and the frames a
sender writes its W_i(t) into (the outgoing side). Every other message is msgpack: ``dnpg.wire.protocol``."""
from __future__ import annotations

import math
import struct
import sys
from dataclasses import dataclass, field

import numpy as np

from dnpg.wire.common import VERSION, ProtocolError


@dataclass(slots=True)
class Vector:
    """The float64 tensor of a W message: the fields and methods of ``protocol.Tensor`` (which takes ``numpy`` from
    here), no pydantic. ``data`` is a read-only view into the message's frame."""
    dtype: str
    shape: list[int]
    data: bytes | memoryview

    def numpy(self) -> np.ndarray:
        """The array (a copy)."""
        return np.frombuffer(self.data, self.dtype).reshape(self.shape).copy()


@dataclass(slots=True)
class WMsg:
    """agent i -> neighbours of step t: W_i(t) of round k (step = t), a record of the :class:`WSchema` fields and
    its encoded frame (``frame``: what travels; its W is a view into it). Never changed once made (not a frozen
    dataclass only because that costs a microsecond per message on the hot path)."""
    run: str
    sender: str
    round: int
    step: int
    W: Vector
    seq: int = 0
    v: int = VERSION
    kind: str = "W"
    frame: bytes | None = field(default=None, compare=False, repr=False)


# ---- the W frame: the hot path's wire form ------------------------------------------------------
# Not msgpack: a fixed little-endian header, the run id and the sender (UTF-8), zero padding to a multiple of 8, then
# the raw float64 data. The receiver reads W_j(t) in place (a view into the payload, no copy); the sender writes it
# with one copy. The first byte, 0xc1, is one msgpack never uses: no frame is msgpack and no msgpack is a frame.
W_MAGIC = b"\xc1W"
_W_HEAD = struct.Struct("<2sBBHHqqq")  # magic, version, rank, len(run), len(sender), round, step, seq (32 bytes)
_DIMS = [struct.Struct(f"<{r}q") for r in range(5)]


def encode_frame(run: str, sender: str, rnd: int, step: int, seq: int, shape: list[int], data,
                 dtype: str = "<f8") -> bytes:
    """W_i(t) of round ``rnd`` in a new frame: the header (``_W_HEAD``, the shape, run id and sender, zeros to a
    multiple of 8 bytes), then ``data``, in one join (one copy of the data)."""
    if dtype != "<f8":
        raise ValueError("a W frame carries float64 data")
    r, snd = run.encode(), sender.encode()
    head = _W_HEAD.pack(W_MAGIC, VERSION, len(shape), len(r), len(snd), rnd, step, seq) + _DIMS[len(shape)].pack(*shape)
    return b"".join((head, r, snd, bytes(-(len(head) + len(r) + len(snd)) % 8), data))


def w_message(run: str, sender: str, rnd: int, step: int, seq: int, data, shape: list[int]) -> WMsg:
    """A W message and its frame (one copy of ``data``: bytes, or any C-contiguous float64 buffer)."""
    frame = encode_frame(run, sender, rnd, step, seq, shape, data)
    return WMsg(run, sender, rnd, step, Vector("<f8", list(shape), memoryview(frame)[len(frame) - math.prod(shape) * 8:]),
                seq, frame=frame)


# the fixed part of a W frame (its bytes after the header) -> ((rank, len(run), len(sender)), shape, run, sender, data bytes)
_W_HEADS: dict[bytes, tuple] = {}
_W_HEADS_MAX = 4096  # senders x shapes a receiver remembers (hostile headers beyond that are checked every time)


def _W_fixed(payload, rank: int, lr: int, ls: int, off: int, start: int) -> tuple[list[int], str, str, int]:
    """The fixed part of a W frame (shape, run id, sender, padding), checked: what does not change between the
    frames of one sender (the cache key of ``decode_frame``)."""
    if rank > 4:
        raise ProtocolError("shape", "W frame: tensor rank > 4")
    shape = list(_DIMS[rank].unpack_from(payload, _W_HEAD.size))
    try:
        run, sender = bytes(payload[off:off + lr]).decode(), bytes(payload[off + lr:off + lr + ls]).decode()
    except UnicodeDecodeError:
        raise ProtocolError("schema", "W frame: run or sender is not UTF-8") from None
    if len(run) > 128 or len(sender) > 64:
        raise ProtocolError("schema", "W frame: a run / sender too long")
    if min(shape, default=0) < 0 or bytes(payload[off + lr + ls:start]).strip(b"\0"):
        raise ProtocolError("shape", f"W frame: shape {shape} or its padding")
    return shape, run, sender, math.prod(shape) * 8


def decode_frame(payload: bytes, finite: bool) -> WMsg:
    """A W frame, checked as WSchema would check its fields (``finite``: also every value; a receiver that range-checks
    W itself skips this pass). The fixed part of a sender's frames is checked once and remembered."""
    if len(payload) < _W_HEAD.size:
        raise ProtocolError("schema", "W frame: truncated header")
    magic, v, rank, lr, ls, rnd, step, seq = _W_HEAD.unpack_from(payload)
    if v != VERSION:
        raise ProtocolError("version", repr(v))
    off = _W_HEAD.size + 8 * rank
    start = off + lr + ls + (-(off + lr + ls) % 8)
    if len(payload) < start:
        raise ProtocolError("schema", "W frame: truncated")
    key = bytes(payload[_W_HEAD.size:start])
    fixed = _W_HEADS.get(key)
    if fixed is None or fixed[0] != (rank, lr, ls):
        fixed = ((rank, lr, ls), *_W_fixed(payload, rank, lr, ls, off, start))
        if len(_W_HEADS) < _W_HEADS_MAX:
            _W_HEADS[key] = fixed
    _, shape, run, sender, nbytes = fixed
    if rnd < 0 or step < 0 or seq < 0:
        raise ProtocolError("schema", "W frame: a negative round, step or seq")
    if len(payload) - start != nbytes:
        raise ProtocolError("shape", f"W frame: {len(payload) - start} data bytes for shape {shape}")
    data = memoryview(payload)[start:]
    if finite and not np.isfinite(np.frombuffer(data, "<f8")).all():
        raise ProtocolError("nonfinite", "W frame: non-finite value")
    return WMsg(run, sender, rnd, step, Vector("<f8", shape, data), seq, frame=payload)


def frame_head(run: str, sender: str, shape: list[int]) -> bytes:
    """The header of every W frame ``sender`` writes in ``run`` with round, step and seq 0 (bytes 8..32 hold
    them): its fixed part, the same in all of them."""
    return encode_frame(run, sender, 0, 0, 0, shape, b"")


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
