"""A seeded mutator for dnpg messages (used by tests/test_fuzz.py and tests/fuzz_inject.py).

``mutants(key, payload, rng, k)`` turns one legitimate encoded message into ``k`` hostile
payloads: raw bit flips, truncation, garbage bytes, random msgpack, field deletion, type swaps,
extra fields, wrong version / run / sender / kind, rounds and steps out of any window, NaN / inf,
wrong shapes and dtypes, out-of-range values and oversized tensors.

``definite=True`` keeps only mutations that carry a defect every receiver detects whatever its
state (no bit flips, no "plausible" rounds): a mutant of a legitimate sender's message that happens
to be valid cannot be told apart from the real thing without signatures, so the live fuzz never
sends one (see ``DEFINITE``).
"""
from __future__ import annotations

import math
import struct

import msgpack
import numpy as np

from dnpg.wire.protocol import KINDS  # the schema: which fields a message cannot do without

# The W frame (dnpg.wire.wframe), written out again here: this module is imported by a process without torch,
# and an independent codec is the better oracle. Header: magic, version, rank, len(run), len(sender), round, step,
# seq, then rank int64 dims, run, sender, zero padding to 8 bytes, float64 data.
W_MAGIC = b"\xc1W"
_HEAD = struct.Struct("<2sBBHHqqq")


def unframe(p: bytes) -> dict:
    """A W frame as the dict its msgpack form would be (v, run, sender, round, step, seq, kind, W)."""
    _, v, rank, lr, ls, rnd, step, seq = _HEAD.unpack_from(p)
    shape = list(struct.unpack_from(f"<{rank}q", p, _HEAD.size))
    off = _HEAD.size + 8 * rank
    start = off + lr + ls + (-(off + lr + ls) % 8)
    return {"v": v, "run": p[off:off + lr].decode(), "sender": p[off + lr:off + lr + ls].decode(), "round": rnd,
            "step": step, "seq": seq, "kind": "W", "W": {"dtype": "<f8", "shape": shape, "data": p[start:]}}


def frame(d: dict) -> bytes | None:
    """``d`` as a W frame, or None where the frame cannot hold it (a field missing or of another type, an extra
    field, a number out of the header's range): such a W goes out as msgpack, which receivers refuse."""
    keys = {"v", "run", "sender", "round", "step", "seq", "kind", "W"}
    t = d.get("W")
    try:
        if set(d) != keys or d["kind"] != "W" or not isinstance(t, dict) or set(t) != {"dtype", "shape", "data"} \
                or t["dtype"] != "<f8" or type(t["data"]) is not bytes or not isinstance(d["run"], str) \
                or not isinstance(d["sender"], str) or not all(type(d[k]) is int for k in ("v", "round", "step", "seq")):
            return None
        r, snd = d["run"].encode(), d["sender"].encode()
        head = _HEAD.pack(W_MAGIC, d["v"], len(t["shape"]), len(r), len(snd), d["round"], d["step"], d["seq"]) \
            + struct.pack(f"<{len(t['shape'])}q", *t["shape"])
    except (struct.error, TypeError, OverflowError):
        return None
    return head + r + snd + bytes(-(len(head) + len(r) + len(snd)) % 8) + t["data"]

SWAPS = [None, True, 0, -1, 2**63, -2**63, 1.5, math.nan, "x", "", b"\x00", [], [1, "a"], {}, {"v": 1}]
TENSOR_FIELDS = ("W", "theta", "r", "s", "a", "s2", "a2", "done", "bs", "ba", "bm")


def _tensors(d: dict) -> list[str]:
    return [f for f in TENSOR_FIELDS if isinstance(d.get(f), dict)]


def _pack(d) -> bytes:
    if isinstance(d, dict) and d.get("kind") == "W":
        f = frame(d)
        if f is not None:
            return f
    return msgpack.packb(d, use_bin_type=True)


# each op: (rng, payload bytes, decoded dict, cap) -> payload bytes; definite ops always leave a defect
def op_bitflip(rng, p, d, cap):
    b = bytearray(p)
    for _ in range(int(rng.integers(1, 9))):
        i = int(rng.integers(len(b)))
        b[i] ^= 1 << int(rng.integers(8))
    return bytes(b)


def op_truncate(rng, p, d, cap):
    return p[: int(rng.integers(0, len(p)))]


def op_garbage(rng, p, d, cap):
    return rng.bytes(int(rng.integers(0, 300)))


def op_random_msgpack(rng, p, d, cap):
    return _pack([rng.choice(["a", "b"]), int(rng.integers(-5, 5)), {"kind": d.get("kind")}, None][: int(rng.integers(0, 5))])


def op_delete(rng, p, d, cap):
    kept = ("seq", "isolated", "reason", "step", "missed", "rejected", "J_half_width", "grad_norm", "forward_prob",
            "final", "J")
    return _delete(rng, d, [k for k in d if k not in kept])


def op_delete_required(rng, p, d, cap):
    """A field the message cannot do without: one of its model's required fields, its kind, or (a W) any field,
    since a W without one is no frame. Deleting a field with a default gives a valid message (a Report without
    ``W_mixed``, say), which no receiver can tell from its sender's (tests/test_fuzz.py checks the oracle)."""
    cls = KINDS.get(d.get("kind"))
    need = set(d) if d.get("kind") == "W" or cls is None else \
        {n for n, f in cls.model_fields.items() if f.is_required()} | {"kind"}
    return _delete(rng, d, [k for k in d if k in need])


def _delete(rng, d, keys):
    d = dict(d)
    t = _tensors(d)
    if t and rng.random() < 0.4:
        f = t[int(rng.integers(len(t)))]
        d[f] = dict(d[f])
        del d[f][["dtype", "shape", "data"][int(rng.integers(3))]]
    else:
        del d[keys[int(rng.integers(len(keys)))]]
    return _pack(d)


def op_swap(rng, p, d, cap):
    d = dict(d)
    fixed = [k for k in d if k in ("v", "kind", "run", "sender", "round", "step", "seq", "live", "agent", "td_error",
                                   "theta_digest", "W_digest", "consensus_error", "critic_s")] + _tensors(d)
    k = fixed[int(rng.integers(len(fixed)))]
    old = d[k]
    # a float field takes an int (pydantic: 0 is 0.0): only swaps to another kind of value
    choices = [v for v in SWAPS if type(v) is not type(old) and not (isinstance(old, float) and type(v) is int)]
    d[k] = choices[int(rng.integers(len(choices)))]
    return _pack(d)


def op_extra(rng, p, d, cap):
    d = dict(d)
    d[f"x{int(rng.integers(100))}"] = 1
    return _pack(d)


def op_version(rng, p, d, cap):
    return _pack({**d, "v": [0, 2, "1", True, 1.0, -1, None][int(rng.integers(7))]})


def op_run(rng, p, d, cap):
    return _pack({**d, "run": ["other", "", d["run"] + "x", d["run"].upper()][int(rng.integers(4))]})


def op_sender(rng, p, d, cap):
    s = d["sender"]
    bad = [x for x in ("agent/1", "agent/2", "agent/3", "agent/01", "agent/99", "agent/0", "env", "coord", "cli", "")
           if x != s]
    return _pack({**d, "sender": bad[int(rng.integers(len(bad)))]})


def op_kind(rng, p, d, cap):
    if rng.random() < 0.5:  # a well-formed message of another kind from the key's own sender: wrong for the key
        head = {k: d[k] for k in ("v", "run", "sender", "round", "step", "seq") if k in d}
        other = {"kind": "stop", "reason": "x"} if d["kind"] != "stop" else {"kind": "eval", "consensus_error": 0.0}
        return _pack({**head, **other})
    kinds = [k for k in ("round", "stop", "theta", "batch", "reward", "W", "report", "eval", "nope") if k != d["kind"]]
    return _pack({**d, "kind": kinds[int(rng.integers(len(kinds)))]})


def op_round(rng, p, d, cap):
    which = "step" if "step" in d and rng.random() < 0.3 and d["kind"] == "W" else "round"
    if d["kind"] == "stop":  # a Stop has no round window: only a negative round is definitely wrong
        return _pack({**d, "round": -1 - int(rng.integers(10))})
    return _pack({**d, which: [d[which] + 10**6, -1, -d[which] - 5, 2**64 - 1][int(rng.integers(4))]})


def op_nonfinite(rng, p, d, cap):
    t = [f for f in _tensors(d) if d[f]["dtype"] == "<f8" and d[f]["data"]]
    if not t:
        return _pack({**d, "v": 99})
    f = t[int(rng.integers(len(t)))]
    x = np.frombuffer(d[f]["data"], "<f8").copy()
    x[int(rng.integers(x.size))] = [np.nan, np.inf, -np.inf][int(rng.integers(3))]
    return _pack({**d, f: {**d[f], "data": x.tobytes()}})


def op_shape(rng, p, d, cap):
    t = _tensors(d)
    if not t:
        return _pack({**d, "v": 98})
    f = t[int(rng.integers(len(t)))]
    shape = list(d[f]["shape"])
    kind = int(rng.integers(4))
    if kind == 0 and shape:  # one dim off, data to match: passes the codec, caught by the core's shapes
        shape[int(rng.integers(len(shape)))] += 1
        data = bytes(8 * math.prod(shape))
    elif kind == 1:  # data length does not match the shape
        data = d[f]["data"] + b"\x00" * 8
    elif kind == 2:  # rank 5
        shape = [1] * 5
        data = bytes(8)
    else:  # flattened
        shape = [math.prod(shape) + 1]
        data = bytes(8 * shape[0])
    return _pack({**d, f: {**d[f], "shape": shape, "data": data}})


def op_dtype(rng, p, d, cap):
    t = _tensors(d)
    if not t:
        return _pack({**d, "v": 97})
    f = t[int(rng.integers(len(t)))]
    dt = d[f]["dtype"]
    return _pack({**d, f: {**d[f], "dtype": [x for x in ("<f8", "<i8", "<f4", ">f8", "float64") if x != dt][int(rng.integers(4))]}})


def op_range(rng, p, d, cap):
    """Values of the right shape far out of range: W / theta off their balls, rewards > 0, states off the world."""
    t = _tensors(d)
    if not t:
        return _pack({**d, "v": 96})
    f = t[int(rng.integers(len(t)))]
    if d[f]["dtype"] == "<f8":
        x = np.frombuffer(d[f]["data"], "<f8")
        bad = x + (1e6 * (1 + rng.random()) if f != "r" else 1.5 + rng.random())
        return _pack({**d, f: {**d[f], "data": bad.tobytes()}})
    x = np.frombuffer(d[f]["data"], "<i8").copy()
    if x.size:
        x[int(rng.integers(x.size))] = [-1, 10**6, 2**62][int(rng.integers(3))]
        return _pack({**d, f: {**d[f], "data": x.tobytes()}})
    return _pack({**d, "v": 95})


def op_huge(rng, p, d, cap):
    n = cap // 8 + 1 + int(rng.integers(1000))
    f = (_tensors(d) or ["W"])[0]
    return _pack({**d, f: {"dtype": "<f8", "shape": [n], "data": bytes(8 * n)}})


OPS = [op_bitflip, op_truncate, op_garbage, op_random_msgpack, op_delete, op_swap, op_extra, op_version, op_run,
       op_sender, op_kind, op_round, op_nonfinite, op_shape, op_dtype, op_range, op_huge]
# always detectable whatever the receiver's state (op_truncate: a cut msgpack map never decodes;
# op_shape kind 0 is caught by every core's shape check)
DEFINITE = [op_truncate, op_garbage, op_random_msgpack, op_delete_required, op_swap, op_extra, op_version, op_run,
            op_sender, op_kind, op_round, op_nonfinite, op_shape, op_dtype, op_range, op_huge]


def decoded(payload: bytes) -> dict:
    """The field dict of an encoded message (msgpack map or W frame)."""
    return unframe(payload) if payload[:2] == W_MAGIC else msgpack.unpackb(payload, raw=False)


def mutants(payload: bytes, rng: np.random.Generator, k: int, cap: int, definite: bool = False) -> list[bytes]:
    d = decoded(payload)
    ops = DEFINITE if definite else OPS
    return [ops[int(rng.integers(len(ops)))](rng, payload, d, cap) for _ in range(k)]
