"""What a compiled frame door would make of the agent-step: a prototype of a design, measured beside the real core.

    python bench/compiled_door.py [--scenario scenarios/path-3-2-1.toml] [--rounds 6]

The agent's frame door (agent/receive.py, ``on_W_frame``) settles the common W_j(t) in Python: two byte
comparisons, round / step / seq, the range check, then the critic kernel, the counters, the next frame and its
``Publish``. Here one compiled call does what that path does for a step whose row has one neighbour and nobody
dead or given up on (3-2-1's matchings): the frame's fixed bytes against that neighbour's, round / step / seq, the
range check (``ball_distance``), the critic step (``critic_step``, the same kernel), the counters, round / step /
seq stamped into the outgoing frame's header. What it leaves out, and a product version would still have to do:
the frame pool's reference counts (two frames alternate here), the ``Publish`` instruction and the W message's
fields, the inbox of rows with more neighbours, the mixes of a step someone is missing from, a replay's forced
decisions. So it is a lower bound of that design's step, not a second implementation.

Per round: the prototype's step and ``AgentCore``'s (bench/step_parts.py's ``core_steps``: the same payloads,
the same shell work) alternately, ``--rounds`` times in this process; first both run one round on the same payloads
and must end with the same W_i and W_i,out accumulator, bit for bit. Prints JSON (median microseconds per step).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import numba  # noqa: E402
from numba import types  # noqa: E402

from _host import host  # noqa: E402
from step_parts import RUN, _round_start, _W_payloads, core_round, core_steps  # noqa: E402
from agent.core import AgentCore  # noqa: E402
from dnpg.kernels import critic as kc  # noqa: E402
from dnpg.kernels.jit import F1, F2, F3, I1, R1, R2, entry, f8, i8  # noqa: E402
from dnpg.model.config import load_scenario  # noqa: E402
from dnpg.model.problem import Problem  # noqa: E402
from dnpg.wire import protocol as pr  # noqa: E402
from dnpg.wire import routes  # noqa: E402
from dnpg.wire.machine import Publish  # noqa: E402
from dnpg.wire.wframe import frame_head  # noqa: E402

U8 = types.Array(types.uint8, 1, "C")
U82 = types.Array(types.uint8, 2, "C")
BYTES = types.Bytes(types.uint8, 1, "C", readonly=True)
_critic_step, _ball_distance = kc.critic_step, kc.ball_distance
K, T, END, T_C, PERIOD, SEQ, RECEIVED = range(7)  # the door's int64 state
ETA_SUM, TD_ABS, DIST = range(3)  # its float64 state


@numba.njit(i8(BYTES, R1, U82, i8, I1, I1, F1, F1, U8, F1, R1, F3, F3, F1, F1, F1, F1, F2, I1, F1, F1, F1, F1, F1,
               R1, R2, f8, f8, f8, f8, i8), nogil=True, error_model="numpy", boundscheck=False)
def door(p, w, heads, hlen, nbr, st, fs, out, outbuf, acc, own, X, X2, R, ETA, GN, XMAX, weights, own_pos,
         W0, sb, coef, pre, pre2, none1, none2, gamma, radius, radius_ok, step_bound, n_blocks):
    """1 if ``p`` (its data ``w``) is the W_j(t) step st[T] waits for and the step is made into ``out``; else 0
    (nothing changed: the Python door decides)."""
    k, t, end, T_c, period = st[K], st[T], st[END], st[T_C], st[PERIOD]
    if t < 0 or t >= end:
        return 0
    phase = (k * T_c + t) % period
    if nbr[phase] < 0 or len(p) != hlen + 8 * w.size:
        return 0
    h = heads[phase]
    for b in range(8):
        if p[b] != h[b]:
            return 0
    for b in range(32, hlen):
        if p[b] != h[b]:
            return 0
    rnd = np.int64(0)
    stp = np.int64(0)
    seq = np.int64(0)
    for b in range(8):
        rnd |= np.int64(p[8 + b]) << (8 * b)
        stp |= np.int64(p[16 + b]) << (8 * b)
        seq |= np.int64(p[24 + b]) << (8 * b)
    if rnd != k or stp != t or seq < 0:
        return 0
    far = _ball_distance(w, W0, n_blocks)
    if not far <= radius_ok:
        return 0
    dist = fs[DIST]
    delta, fs[DIST], _ = _critic_step(out, acc, own, w, none1, none1, none2, weights[phase], own_pos[phase], X[t],
                                      X2[t], pre, pre2, W0, sb, coef, R[t], ETA[t], gamma, GN[t], radius, ETA[t],
                                      far if far > dist else dist, step_bound * XMAX[t])
    fs[ETA_SUM] += ETA[t]
    fs[TD_ABS] += abs(delta)
    st[T] = t + 1
    st[SEQ] += 1
    st[RECEIVED] += 1
    s, t1 = st[SEQ], t + 1
    for b in range(8):
        outbuf[8 + b] = (k >> (8 * b)) & 0xFF
        outbuf[16 + b] = (t1 >> (8 * b)) & 0xFF
        outbuf[24 + b] = (s >> (8 * b)) & 0xFF
    return 1


class Prototype:
    """Agent ``i``'s round 0 (every state the start state, as bench/step_parts.py sets it up) on the door."""

    def __init__(self, problem: Problem, i: int):
        core = AgentCore(problem, i, RUN)
        for msg in _round_start(problem, i):
            core.handle(msg, 0.0)
        self.p, self.core, self.i = problem, core, i
        steps = core.r.critic.steps  # (x, x2, r, eta, gamma_next, x_max) per step, from the same batch
        self.X, self.X2 = np.stack([s[0] for s in steps]), np.stack([s[1] for s in steps])
        self.R, self.ETA, self.GN, self.XMAX = (np.array([s[c] for s in steps]) for c in (2, 3, 4, 5))
        heads, nbr, weights, own_pos = [], [], [], []
        for phase, mix in enumerate(core.r.plain):
            one = len(mix.nbrs) == 1
            nbr.append(mix.nbrs[0] if one else -1)
            heads.append(np.frombuffer(frame_head(RUN, f"agent/{mix.nbrs[0] if one else i}", core._W_shape), np.uint8))
            weights.append(mix.weights)
            own_pos.append(mix.own_pos)
        self.heads, self.hlen = np.stack(heads), len(heads[0])
        self.nbr, self.weights, self.own_pos = np.array(nbr), np.stack(weights), np.array(own_pos)
        self.n = core.ws.size
        self.bufs = [bytearray(frame_head(RUN, f"agent/{i}", core._W_shape)) + bytearray(8 * self.n) for _ in range(2)]
        self.datas = [np.frombuffer(b, "<f8", self.n, self.hlen) for b in self.bufs]
        self.u8 = [np.frombuffer(b, np.uint8) for b in self.bufs]
        self.call = entry(door)

    def round(self, bookkeeping: bool = False) -> tuple[float, np.ndarray, np.ndarray]:
        """Median us per step over one round, W_i(T_c - 1), the accumulator. ``bookkeeping``: around the call, the
        Python the core's path does besides its kernels, on stand-ins of its objects (``_keep``)."""
        core, ws, T_c = self.core, self.core.ws, self.p.scenario.critic.T_c
        st = np.array([0, 0, T_c, T_c, core.period, 0, 0], dtype=np.int64)
        fs, acc, cur, per = np.zeros(3), np.zeros(self.n), 0, []
        self.datas[0][:] = self.p.init.W0_flat
        keys, F8, call = routes.Keys(RUN), np.dtype("<f8"), self.call
        for t in range(T_c - 1):
            payloads = _W_payloads(self.p, core, keys, t)  # the same frames core_steps hands the real core
            t0 = time.perf_counter()
            for key, payload in payloads:
                if bookkeeping and not self._before(key, payload):
                    continue
                o = 1 - cur
                if bookkeeping:  # the core's frames: W_i(t+1) into a free one of its pool, W_i(t) read from its own;
                    frame = core.frames.take(self.frame)  # its header stamped by frames.message (a uint8 view of
                    out, out8, own = frame.data, self.scratch8, self.W  # the frame would keep it from the pool)
                else:
                    out, out8, own = self.datas[o], self.u8[o], self.datas[cur]
                w = np.frombuffer(payload, F8, self.n, self.hlen)
                if call(payload, w, self.heads, self.hlen, self.nbr, st, fs, out, out8, acc, own, self.X, self.X2,
                        self.R, self.ETA, self.GN, self.XMAX, self.weights, self.own_pos, ws.W0, ws.sb, ws.coef,
                        ws.pre, ws.pre2, ws.none, ws.none2, core.gamma, ws.radius, core._radius_ok, ws.step_bound,
                        ws.n_blocks):
                    cur = o
                    if bookkeeping:
                        self._keep(st, fs, frame)
            per.append((time.perf_counter() - t0) * 1e6)
        if st[T] != T_c - 1:
            raise RuntimeError(f"the door made {st[T]} of {T_c - 1} steps (a row it does not take?)")
        return statistics.median(per), (self.W if bookkeeping else self.datas[cur]).copy(), acc

    def _before(self, key: str, payload: bytes) -> bool:
        """The core's Python before its kernels (machine.received, on_W_frame): the magic, the key's entry, the
        step's inbox and row. Stand-ins: ``self.rs``, ``self.inbox``."""
        core, rs = self.core, self.rs
        if payload[:2] != pr.W_MAGIC:
            return False
        e = core._frame_of.get(key)
        if e is None or (rs.k, rs.t) in self.inbox:
            return False
        return core.r.plain[e[1]].nbrs == (e[0],)

    def _keep(self, st: np.ndarray, fs: np.ndarray, frame) -> None:
        """The core's Python after its kernels (the counters, the critic's sums, W_i's frame, the round's step, the
        next row, ``_publish_W``'s frame stamp and ``Publish``, what the shell encodes) on stand-ins of its state: the
        same operations on the same kinds of objects; the sums' values are not the core's (the kernel keeps its own)."""
        core, rs, c, stats = self.core, self.rs, self.c, self.stats
        t = rs.t
        stats["W_received"] += 1
        stats["W_mixed"] += 1
        c.eta_sum += self.ETA[t]
        c.td_abs += fs[TD_ABS]
        core.ws.dist = fs[DIST]
        self.frame, self.W = frame, frame.data
        rs.t, rs.waiting_since = t + 1, 0.0
        rs.mix_next = core.r.plain[(t + 1) % core.period]
        stats["W_sent"] += 1
        out = [Publish(core._W_keys[(t + 1) % core.period], core.frames.message(frame, rs.k, t + 1, int(st[SEQ])))]
        if t + 1 < rs.end and rs.mix_next.nbrs and (rs.k, t + 1) not in self.inbox:
            for o in out:
                pr.encode(o.msg)

    def stand_ins(self) -> None:
        """Fresh stand-ins of the core's round state for a ``bookkeeping`` round."""
        self.rs = SimpleNamespace(k=0, t=0, end=self.p.scenario.critic.T_c, waiting_since=0.0, mix_next=None)
        self.c = SimpleNamespace(eta_sum=0.0, td_abs=0.0)
        self.stats = {"W_received": 0, "W_mixed": 0, "W_sent": 0}
        self.inbox: dict = {}
        self.frame = self.core.frames.take(None)
        self.W = self.frame.data
        self.W[:] = self.p.init.W0_flat
        self.scratch8 = np.zeros(self.hlen, np.uint8)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="scenarios/path-3-2-1.toml")
    ap.add_argument("--rounds", type=int, default=6)
    a = ap.parse_args()
    problem = Problem(load_scenario(a.scenario, ["critic.T_c=400"]))
    proto = Prototype(problem, 1)
    _, W_door, acc_door = proto.round()
    core, _ = core_round(problem, 1)  # the real core on the same payloads
    W_core, acc_core = core.W, core.r.critic.acc
    same = bool(np.array_equal(W_door, W_core) and np.array_equal(acc_door, acc_core))
    if not same:
        print(json.dumps({"same_bits": False}))
        return 1
    door_us, kept_us, core_us = [], [], []
    for _ in range(a.rounds):
        door_us.append(proto.round()[0])
        proto.stand_ins()
        kept_us.append(proto.round(bookkeeping=True)[0])
        core_us.append(core_steps(problem, 1, 0))
    ratios = [d / c for d, c in zip(door_us, core_us)]
    kept_ratios = [d / c for d, c in zip(kept_us, core_us)]
    print(json.dumps({"scenario": a.scenario, "host": host(), "same_bits": same, "door_us": door_us,
                      "door_with_bookkeeping_us": kept_us, "core_us": core_us, "door_over_core": ratios,
                      "door_with_bookkeeping_over_core": kept_ratios, "median_door_us": statistics.median(door_us),
                      "median_door_with_bookkeeping_us": statistics.median(kept_us),
                      "median_core_us": statistics.median(core_us), "median_door_over_core": statistics.median(ratios),
                      "median_door_with_bookkeeping_over_core": statistics.median(kept_ratios)}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
