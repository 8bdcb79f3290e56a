"""The recorder process of ``dnpg run``: a trusted Zenoh client writing RUN_DIR/messages.mcap.

The file format and the writer (:class:`~dnpg.recorder.McapLog`) are in :mod:`dnpg.recorder`.
"""
from __future__ import annotations

import logging
import os
import queue
import sys
import time
from collections import deque
from pathlib import Path

from dnpg import protocol as pr
from dnpg.recorder import DRAIN_S, LOG_NAME, STOP_MAX_S, STOP_QUIET_S, SWITCH_INTERVAL_S, McapLog, _ntp_ns, \
    check_record_options

log = logging.getLogger("dnpg.recorder")
# Uncompressed chunks: LZ4 of float64 parameter vectors saves little space and costs the recorder's CPU on every
# vector (measured in bench/recording.py: with --record all about a third of the recorder's time), which it
# takes from the agents on a small machine.
COMPRESSION = "none"


# ---- the recorder process -------------------------------------------------------------------
def recorder_main(run_dir: Path, connect: list[str], run: str | None = None, record: str = "sample",
                  every: int = 10, ready_file: str | None = None, out: Path | None = None,
                  secret: Path | None = None) -> int:
    """``dnpg recorder``: subscribe to ``dnpg/v1/<run>/**`` and write RUN_DIR/messages.mcap until a
    valid Stop (plus a quiet period) or SIGINT/SIGTERM; always finishes the file."""
    from dnpg.roles import load_run, setup_logging
    from dnpg.router import write_ready_file
    from dnpg.transport import client_config
    check_record_options(record, every)
    if record == "off":
        return 0
    from dnpg.node import join
    from dnpg.security import client_auth
    problem, run = load_run(run_dir, run)
    auth = client_auth(secret)
    setup_logging("recorder", 0)
    # Zenoh's thread must get the GIL at once to enqueue a sample: while it waits, the router's queue towards
    # this client fills and (CongestionControl.BLOCK) holds back the run's own messages. Short GIL slices.
    # (Not niced either: a starved recorder slows the router the same way; measured in bench/recording.py.)
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    keys = pr.Keys(run)
    mlog = McapLog(out or Path(run_dir) / LOG_NAME, run=run, mode="distributed", record=record, every=every,
                   rounds=problem.scenario.train.rounds, compression=COMPRESSION,
                   publish_time="zenoh sample timestamp (router HLC at ingress unless the publisher stamps "
                                "its own); log_time if absent")
    untimed = 0

    def write(item) -> pr.Header | None:
        nonlocal untimed
        key, payload, log_ns, ts = item
        pub_ns = _ntp_ns(ts)
        if pub_ns is None:
            untimed += 1
        return mlog.add_payload(key, payload, log_ns, pub_ns)

    shell, intake, stopped_by = None, None, "error"
    try:
        shell = join(client_config(connect, **auth), "recorder", connect, auth.get("transport/auth/usrpwd/user"))
        intake = _Intake(shell, keys.all)
        shell.token(keys.alive("recorder", 0))
        if ready_file:
            write_ready_file(ready_file, {"pid": os.getpid(), "run": run, "file": str(mlog.path)})
        log.info("recording %s to %s (record %s, every %d)", keys.all, mlog.path, record, every)
        stop_seen = quiet_since = None
        while not shell.stop.is_set():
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
            if intake is not None:
                for item in intake.close():  # what arrived before the subscriber went away
                    write(item)
            if shell is not None:
                shell.close()
        finally:
            path = mlog.close()  # whatever happened: a complete file with its summary section
    cpu = time.process_time()
    log.info("stopped (%s); %d messages (%d rejected, %d without a timestamp) in %s, %.1f MiB; cpu %.2f s "
             "(%.0f us/message)", stopped_by, mlog.count, sum(t["rejected"] for t in mlog.totals.values()), untimed,
             path, path.stat().st_size / 2**20, cpu, 1e6 * cpu / max(mlog.count, 1))
    return 0


class _Intake:
    """Samples via a Python callback on Zenoh's thread (log_time = arrival) into a queue; the main
    thread takes them in batches, every DRAIN_S when idle (one wake-up per batch, not per message:
    measured ~20% less CPU than a blocking get per message)."""

    def __init__(self, shell, expr: str):
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.batch: deque = deque()
        self.sub = shell.session.declare_subscriber(expr, self._on_sample)

    def _on_sample(self, sample) -> None:  # Zenoh thread: enqueue only
        self.q.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns(), sample.timestamp))

    def get(self, timeout: float):
        """The next sample, or None after ``timeout`` s without one."""
        deadline = time.monotonic() + timeout
        while not self.batch:
            try:
                while True:
                    self.batch.append(self.q.get_nowait())
            except queue.Empty:
                pass
            if self.batch:
                break
            if time.monotonic() >= deadline:
                return None
            time.sleep(DRAIN_S)
        return self.batch.popleft()

    def close(self) -> list:
        try:
            self.sub.undeclare()
        except Exception:
            pass
        out = list(self.batch)
        while True:
            try:
                out.append(self.q.get_nowait())
            except queue.Empty:
                return out

