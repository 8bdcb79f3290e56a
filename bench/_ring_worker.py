"""One worker of the raw Zenoh ring benchmark (started by ``bench/raw_ring.py``).

Worker i of n holds a float64 vector x_i (initially all i). Each step t it publishes
``<step t as int64 LE><x_i as float64 LE>`` on ``bench/<run>/ring/<i>`` (BLOCK), waits
for both ring neighbours' step-t vectors and sets x_i = (x_{i-1} + x_i + x_{i+1}) / 3.
A neighbour can be at most one step ahead, so incoming vectors are buffered per step.

Start barrier: the data subscriber is declared *before* the liveliness token
``bench/<run>/alive/<i>``, so a worker that sees all n tokens knows every subscription
has reached the router. End barrier: token ``bench/<run>/done/<i>``; a worker closes its
session only after both neighbours are done (they have received its last vector).

If a neighbour is silent for RESEND_S, the worker re-puts its current step (receivers
drop duplicates by step); the steps at which that happened are in the result. With BLOCK
nothing is lost; on a loaded machine step-0 vectors have been seen to arrive ~2 s late.

With ``--scenario`` (the floor ring of ``bench/_ring_floor.py``) the vectors are dnpg W messages on dnpg's
W keys, decoded, checked and range-checked on arrival, and the averaging is the agent's critic step (in
the main thread, where the raw ring averages).

Timing starts when step 0 is complete (the first ring-wide sync point) and covers steps
1..S-1. The result JSON goes to ``--out`` (atomically).
"""
from __future__ import annotations

import argparse
import json
import os
import struct
import sys
import threading
import time

import numpy as np
import psutil

from dnpg.net.transport import Shell, client_config
from dnpg.threads import batch_scheduling

_HDR = struct.Struct("<q")
RESEND_S = 0.5  # republish the current step if a neighbour is silent this long


class Ring:
    """Per-step buffers of the two neighbours' values (raw vectors; the floor ring's checked W_j(t)), guarded by
    one Condition."""

    def __init__(self, left: int, right: int) -> None:
        self.left, self.right = left, right
        self.cond = threading.Condition()
        self.buf: dict[int, dict[int, object]] = {}
        self.done_step = -1  # steps <= this are consumed; late duplicates are ignored

    def on_sample(self, j: int, data: bytes) -> None:
        (step,) = _HDR.unpack_from(data)
        self.keep(step, j, np.frombuffer(data, dtype="<f8", offset=_HDR.size))

    def keep(self, step: int, j: int, value) -> None:
        with self.cond:
            if step > self.done_step:
                self.buf.setdefault(step, {})[j] = value
                self.cond.notify_all()
        if self.arrived is not None:
            self.arrived()

    arrived = None  # --drive callback: what the receiving thread does next (Callback.arrived)

    def ready(self, step: int) -> dict[int, object] | None:
        """Both neighbours' step values, taken, if both are in (no waiting)."""
        with self.cond:
            if len(self.buf.get(step, ())) != (1 if self.left == self.right else 2):
                return None
            self.done_step = step
            return self.buf.pop(step)

    def take(self, step: int, timeout: float) -> dict[int, object] | None:
        """Both neighbours' step values by neighbour, or None if not both within ``timeout`` s."""
        with self.cond:
            ok = self.cond.wait_for(
                lambda: len(self.buf.get(step, ())) == (1 if self.left == self.right else 2),
                timeout)
            if not ok:
                return None
            got = self.buf.pop(step)
            self.done_step = step
            return got


class Callback:
    """``--drive callback``: each step is made by the Zenoh thread whose sample completes it, which then puts the next
    message itself, as a dnpg agent's node does (dnpg.net.node: the core runs in the receiving thread); the main
    thread only starts, re-puts on silence and waits. ``--drive main`` hands every step to the main thread instead."""

    def __init__(self, ring: Ring, floor, x: np.ndarray, pub, steps: int, me) -> None:
        self.ring, self.floor, self.x, self.pub, self.steps, self.me = ring, floor, x, pub, steps, me
        self.lock, self.done = threading.Lock(), threading.Event()
        self.t = 0
        self.t0 = self.end = time.perf_counter()
        self.cpu0 = self.cpu_end = 0.0

    def message(self, t: int) -> bytes:
        return _HDR.pack(t) + self.x.tobytes() if self.floor is None else self.floor.message(t)

    def arrived(self) -> None:
        with self.lock:
            while self.t < self.steps:
                got = self.ring.ready(self.t)
                if got is None:
                    return
                if self.floor is None:
                    self.x = (got[self.ring.left] + self.x + got[self.ring.right]) / 3.0
                else:
                    self.floor.step(got)
                self.t += 1
                if self.t == 1:  # timing starts when step 0 is complete
                    self.t0, self.cpu0 = time.perf_counter(), sum(self.me.cpu_times()[:2])
                if self.t < self.steps:
                    self.pub.put(self.message(self.t))
            self.end, self.cpu_end = time.perf_counter(), sum(self.me.cpu_times()[:2])
            self.done.set()


class Members:
    """Liveliness set of ``bench/<run>/<kind>/<i>`` tokens."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.ids: set[int] = set()

    def put(self, key: str) -> None:
        with self.cond:
            self.ids.add(int(key.rsplit("/", 1)[1]))
            self.cond.notify_all()

    def delete(self, key: str) -> None:
        with self.cond:
            self.ids.discard(int(key.rsplit("/", 1)[1]))
            self.cond.notify_all()

    def wait_for(self, want: set[int], deadline: float, stop: threading.Event) -> bool:
        with self.cond:
            while not want <= self.ids:
                left = deadline - time.monotonic()
                if left <= 0 or stop.is_set():
                    return False
                self.cond.wait(min(left, 0.2))
            return True


def run(i: int, n: int, steps: int, payload: int, connect: str, run_id: str,
        timeout: float, scenario: str | None = None, parts: tuple[str, ...] | None = None,
        drive: str = "main") -> dict:
    """The ring; with ``scenario``, each step does a dnpg agent's unavoidable work (``_ring_floor``)."""
    deadline = time.monotonic() + timeout
    batch_scheduling()  # the same scheduling policy as dnpg's processes (dnpg.threads; DNPG_SCHED_BATCH=0: off)
    left, right = (i - 1) % n, (i + 1) % n
    prefix = f"bench/{run_id}"
    ring, floor = Ring(left, right), None
    if scenario is not None:
        from _ring_floor import PARTS, FloorRing
        floor = FloorRing(scenario, i, n, run_id, ring, parts or PARTS)
    alive, done = Members(), Members()
    with Shell(client_config([connect])) as sh:  # BLOCK, express
        for j in {left, right}:
            if floor is None:
                sh.subscribe(f"{prefix}/ring/{j}", lambda s, j=j: ring.on_sample(j, s.payload.to_bytes()))
            else:
                sh.subscribe(floor.key(j), lambda s, j=j: floor.on_sample(j, str(s.key_expr), s.payload.to_bytes()))
        pub = sh.publisher(f"{prefix}/ring/{i}" if floor is None else floor.key(i))
        sh.watch_liveliness(f"{prefix}/alive/*", alive.put, alive.delete)
        sh.watch_liveliness(f"{prefix}/done/*", done.put)  # sticky: a done worker may exit
        sh.token(f"{prefix}/alive/{i}")
        if not alive.wait_for(set(range(n)), deadline, sh.stop):
            raise TimeoutError(f"worker {i}: not all {n} workers alive ({sorted(alive.ids)})")

        x = np.full(payload, float(i), dtype="<f8")
        resends: list[int] = []  # steps at which we re-put (should stay empty)
        t0, me = time.perf_counter(), psutil.Process()
        cpu0 = sum(me.cpu_times()[:2])
        if drive == "callback":
            cb = Callback(ring, floor, x, pub, steps, me)
            ring.arrived = cb.arrived
            pub.put(cb.message(0))
            while not cb.done.wait(RESEND_S):
                if sh.stop.is_set() or time.monotonic() > deadline:
                    raise TimeoutError(f"worker {i}: stuck at step {cb.t}")
                with cb.lock:
                    if cb.t < steps:
                        pub.put(cb.message(cb.t))  # insurance against a lost message; receivers dedupe by step
                        resends.append(cb.t)
            t0, cpu0, x, elapsed_at, cpu_at = cb.t0, cb.cpu0, cb.x, cb.end, cb.cpu_end
        for t in range(steps if drive == "main" else 0):
            msg = _HDR.pack(t) + x.tobytes() if floor is None else floor.message(t)
            pub.put(msg)
            while True:
                got = ring.take(t, RESEND_S)
                if got is not None:
                    break
                if sh.stop.is_set() or time.monotonic() > deadline:
                    raise TimeoutError(f"worker {i}: stuck at step {t}")
                pub.put(msg)  # insurance against a lost message; receivers dedupe by step
                resends.append(t)
            if floor is None:
                x = (got[left] + x + got[right]) / 3.0
            else:
                floor.step(got)
            if sh.stop.is_set() or time.monotonic() > deadline:
                raise TimeoutError(f"worker {i}: out of time at step {t}")
            if t == 0:
                t0, cpu0 = time.perf_counter(), sum(me.cpu_times()[:2])
        if drive == "main":
            elapsed_at, cpu_at = time.perf_counter(), sum(me.cpu_times()[:2])
        elapsed, cpu = elapsed_at - t0, cpu_at - cpu0
        rss = psutil.Process().memory_info().rss

        sh.token(f"{prefix}/done/{i}")
        if not done.wait_for({left, right}, deadline, sh.stop):
            raise TimeoutError(f"worker {i}: neighbours not done")

    timed = max(steps - 1, 0)
    return {"i": i, "steps": steps, "timed_steps": timed, "elapsed_s": elapsed, "cpu_s": cpu,
            "steps_per_s": timed / elapsed if elapsed > 0 else 0.0,
            "rss_mb": rss / 2**20, "resends": resends,
            "x_mean": float(x.mean()), "x_spread": float(x.max() - x.min()),
            "rejected": floor.rejected if floor is not None else 0,
            "W_sha256": floor.digest() if floor is not None else None}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--i", type=int, required=True)
    ap.add_argument("--n", type=int, required=True)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--payload", type=int, default=3744, help="float64 elements")
    ap.add_argument("--connect", required=True)
    ap.add_argument("--run", required=True)
    ap.add_argument("--timeout", type=float, default=120.0)
    ap.add_argument("--out", required=True)
    ap.add_argument("--scenario", default=None, help="the dnpg floor: decode, check, range check, critic step")
    ap.add_argument("--parts", nargs="+", default=None,
                    help="with --scenario: which of the agent's work to do (codec, step; default both)")
    ap.add_argument("--drive", choices=["main", "callback"], default="main",
                    help="who makes each step: the main thread (handed over by the receiving thread), or the receiving "
                         "thread itself, as a dnpg agent does")
    a = ap.parse_args()
    res = run(a.i, a.n, a.steps, a.payload, a.connect, a.run, a.timeout, a.scenario,
              tuple(a.parts) if a.parts else None, a.drive)
    tmp = a.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(res, f)
    os.replace(tmp, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
