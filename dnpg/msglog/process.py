"""The recorder process of ``dnpg run``: a trusted Zenoh client writing RUN_DIR/messages.mcap.

The file format and the writer (:class:`~dnpg.msglog.recorder.McapLog`) are in :mod:`dnpg.msglog.recorder`.
"""
from __future__ import annotations

import gc
import logging
import os
import resource
import sys
import threading
import time
from collections import deque
from pathlib import Path

from dnpg.wire import protocol as pr

from dnpg.wire import routes
from dnpg.msglog.recorder import DRAIN_S, LOG_NAME, STOP_MAX_S, STOP_QUIET_S, SWITCH_INTERVAL_S, McapLog, _ntp_ns, \
    check_record_options

log = logging.getLogger("dnpg.recorder")
# --record all: uncompressed chunks (LZ4 of float64 parameter vectors saves little space and costs the recorder's
# CPU on every vector: measured in bench/recording.py, about a third of the recorder's time). --record sample
# stores few vectors: LZ4 shrinks its JSON documents ~8x for ~1 us a message (bench/recording.py).
COMPRESSION = {"all": "none", "sample": "lz4"}
# The writer (main) thread runs at a lower priority while its backlog is small, so that decoding, hashing and
# writing take the CPU the run leaves idle instead of the agents' (Zenoh's intake threads keep theirs: the router
# is never held back). Above BACKLOG_HIGH bytes queued it gets its own priority back until the backlog is under
# BACKLOG_LOW: memory stays bounded and nothing is dropped.
BACKGROUND_NICE = 10
BACKLOG_HIGH, BACKLOG_LOW = 256 << 20, 32 << 20


# ---- the recorder process -------------------------------------------------------------------
def recorder_main(run_dir: Path, connect: list[str], run: str | None = None, record: str = "sample",
                  every: int = 10, ready_file: str | None = None, out: Path | None = None,
                  secret: Path | None = None) -> int:
    """``dnpg recorder``: subscribe to ``dnpg/v1/<run>/**`` and write RUN_DIR/messages.mcap until a
    valid Stop (plus a quiet period) or SIGINT/SIGTERM; always finishes the file."""
    from dnpg.net.process import load_run, setup_logging
    from dnpg.net.router import write_ready_file
    from dnpg.net.transport import client_config
    check_record_options(record, every)
    if record == "off":
        return 0
    from dnpg.net.node import check_connect, join
    from dnpg.net.security import client_auth
    problem, run = load_run(run_dir, run)
    auth = client_auth(secret)
    check_connect(connect, auth, "recorder")
    setup_logging("recorder", 0)
    # Zenoh's thread must get the GIL at once to enqueue a sample: while it waits, the router's queue towards
    # this client fills and (CongestionControl.BLOCK) holds back the run's own messages. Short GIL slices.
    # (Not niced either: a starved recorder slows the router the same way; measured in bench/recording.py.)
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    # what start-up made (the Problem, torch's modules) out of the collector's way: the queued samples are tuples,
    # and full collections over a heap of torch objects were ~5% of the writer's time (py-spy, live)
    gc.collect()
    gc.freeze()
    keys = routes.Keys(run)
    mlog = McapLog(out or Path(run_dir) / LOG_NAME, run=run, mode="distributed", record=record, every=every,
                   rounds=problem.scenario.train.rounds, compression=COMPRESSION[record],
                   publish_time="zenoh sample timestamp (router HLC at ingress unless the publisher stamps "
                                "its own); log_time if absent" + ("; W messages (logged by their sender): log_time = "
                                "publish_time = the sender's clock at its put" if record == "sample" else ""))
    untimed = 0

    def write(item) -> pr.Header | None:
        nonlocal untimed
        key, payload, log_ns, ts = item
        pub_ns = _ntp_ns(ts)
        if pub_ns is None:
            untimed += 1
        return mlog.add_payload(key, payload, log_ns, pub_ns)

    shell, intake, prio, stopped_by = None, None, None, "error"
    try:
        # No shared memory for this session: a sample queued in the FIFO channel would keep a reference into the
        # publisher's pool; with it on, ~0.25% of the queued W frames were overwritten before they were read
        # (rejected as "msgpack"; seen in a 135-round 3-2-1 run, never in the agents, which copy at once).
        no_shm = {"transport/shared_memory/enabled": False}
        shell = join(client_config(connect, **auth, **no_shm), "recorder", connect, auth.get("transport/auth/usrpwd/user"))
        exprs = routes.recorder_subscriptions(keys, record)  # sample: not the W stream (its senders log it)
        intake = _Intake(shell, exprs, DRAIN_S[record])
        prio = Background(threading.get_native_id())  # after the session opened: its threads keep their priority
        shell.token(keys.alive("recorder", 0))
        if ready_file:
            write_ready_file(ready_file, {"pid": os.getpid(), "run": run, "file": str(mlog.path)})
        log.info("recording %s to %s (record %s, every %d)", ", ".join(exprs), mlog.path, record, every)
        stop_seen = quiet_since = None
        while not shell.stop.is_set():
            prio.update(intake.backlog())
            item = intake.get(0.05)
            if item is None:
                now = time.monotonic()
                if stop_seen is not None and (now - quiet_since > STOP_QUIET_S or now - stop_seen > STOP_MAX_S):
                    break
                continue
            msg = write(item)
            if stop_seen is not None:
                quiet_since = time.monotonic()
            elif isinstance(msg, pr.Stop):
                stop_seen = quiet_since = time.monotonic()
        stopped_by = "signal" if shell.stop.is_set() else "stop"
    finally:
        try:
            if prio is not None:
                prio.restore()  # the final drain at full speed
            if intake is not None:
                for item in intake.close():  # what arrived before the subscriber went away
                    write(item)
            if shell is not None:
                shell.close()
        finally:
            path = mlog.close()  # whatever happened: a complete file with its summary section
    cpu = time.process_time()
    log.info("stopped (%s); %d messages (%d rejected, %d without a timestamp) in %s, %.1f MiB; cpu %.2f s "
             "(%.0f us/message); backlog max %.1f MiB, writer at nice +%d %s", stopped_by, mlog.count,
             sum(t["rejected"] for t in mlog.totals.values()), untimed, path, path.stat().st_size / 2**20, cpu,
             1e6 * cpu / max(mlog.count, 1), (intake.max_backlog if intake else 0) / 2**20, BACKGROUND_NICE,
             f"{prio.lowered_s:.1f} s, restored {prio.restores} times" if prio and prio.ok else "never (not allowed)")
    return 0


class Background:
    """One thread's priority: BACKGROUND_NICE below its own while the backlog is under BACKLOG_LOW, its own again
    above BACKLOG_HIGH. Only if this process may raise it back (root, or RLIMIT_NICE): otherwise never lowered."""

    def __init__(self, tid: int, setprio=os.setpriority, getprio=os.getpriority, may_raise: bool | None = None):
        self.tid, self._set = tid, setprio
        self.base = getprio(os.PRIO_PROCESS, tid)
        self.ok = _may_raise_to(self.base) if may_raise is None else may_raise
        self.low, self.since, self.lowered_s, self.restores = False, 0.0, 0.0, 0

    def update(self, backlog: int) -> None:
        if not self.ok:
            return
        if not self.low and backlog < BACKLOG_LOW:
            self._to(self.base + BACKGROUND_NICE)
            self.low, self.since = True, time.monotonic()
        elif self.low and backlog > BACKLOG_HIGH:
            self.restore()
            self.restores += 1

    def restore(self) -> None:
        if self.low:
            self._to(self.base)
            self.low = False
            self.lowered_s += time.monotonic() - self.since

    def _to(self, nice: int) -> None:
        try:
            self._set(os.PRIO_PROCESS, self.tid, nice)
        except OSError as e:  # cannot happen after _may_raise_to; never worth a crash of the recorder
            log.warning("priority of the writer thread: %s", e)
            self.ok = False


def _may_raise_to(nice: int) -> bool:
    """May this process set a thread's nice value back to ``nice`` once it raised it? (root, or RLIMIT_NICE)"""
    if os.geteuid() == 0:
        return True
    soft, _ = resource.getrlimit(resource.RLIMIT_NICE)  # the lowest nice value allowed is 20 - soft
    return soft == resource.RLIM_INFINITY or 20 - soft <= nice


class _Intake:
    """Samples through a Zenoh FIFO channel: Zenoh's thread queues them on the Rust side without taking the GIL
    (a Python callback per sample cost the GIL hand-off of every message of the run); the main thread drains the
    channels in batches, every ``drain_s`` when idle (DRAIN_S, by record mode). log_time is when the writer took the
    sample (publish_time, the router's timestamp, is exact). A full channel holds Zenoh's thread: nothing is dropped,
    memory stays bounded."""

    CAPACITY = 4096  # samples

    def __init__(self, shell, exprs: list[str], drain_s: float):
        import zenoh
        self.drain_s = drain_s
        self.batch: deque = deque()
        self.added = self.taken = self.max_backlog = 0  # payload bytes (the writer thread counts both)
        self.subs = [shell.session.declare_subscriber(e, zenoh.handlers.FifoChannel(self.CAPACITY)) for e in exprs]

    def _drain(self) -> None:
        now = time.time_ns()
        for sub in self.subs:
            while True:
                sample = sub.try_recv()
                if sample is None:
                    break
                payload = sample.payload.to_bytes()
                self.batch.append((str(sample.key_expr), payload, now, sample.timestamp))
                self.added += len(payload)

    def backlog(self) -> int:
        """Payload bytes received and not yet taken by the writer."""
        b = self.added - self.taken
        self.max_backlog = max(self.max_backlog, b)
        return b

    def get(self, timeout: float):
        """The next sample, or None after ``timeout`` s without one."""
        deadline = time.monotonic() + timeout
        while not self.batch:
            self._drain()
            if self.batch:
                break
            if time.monotonic() >= deadline:
                return None
            time.sleep(self.drain_s)
        item = self.batch.popleft()
        self.taken += len(item[1])
        return item

    def close(self) -> list:
        self._drain()  # what arrived before the subscribers go away
        for sub in self.subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        out = list(self.batch)
        self.batch.clear()
        return out
