"""The compact-malloc rule of dnpg.threads: glibc's defaults for small W_i, a fixed mmap threshold and two arenas
for large ones (N = 48: W_i 1.8 MB), DNPG_MALLOC=0/1 to decide by hand; and that the settings reach a child. And
the run's scheduling policy (SCHED_BATCH for every process of a run)."""
from __future__ import annotations

import os
import subprocess
import sys

from dnpg import threads


def test_rule_follows_the_size_of_W(monkeypatch):
    monkeypatch.delenv("DNPG_MALLOC", raising=False)
    assert not threads.compact_malloc_wanted(46080)  # the shipped 3-2-1: W_i 46 KB
    assert not threads.compact_malloc_wanted(threads.COMPACT_MALLOC_MIN_BYTES - 8)
    assert threads.compact_malloc_wanted(threads.COMPACT_MALLOC_MIN_BYTES)
    assert threads.compact_malloc_wanted(1787904)  # N = 48
    monkeypatch.setenv("DNPG_MALLOC", "0")
    assert not threads.compact_malloc_wanted(1787904)
    monkeypatch.setenv("DNPG_MALLOC", "1")
    assert threads.compact_malloc_wanted(8)


def test_applied_settings_reach_spawned_children(monkeypatch):
    monkeypatch.delenv("DNPG_MALLOC", raising=False)
    for k in threads.MALLOC_ENV:
        monkeypatch.delenv(k, raising=False)
    assert not threads.compact_malloc(46080) and not any(k in os.environ for k in threads.MALLOC_ENV)
    assert threads.compact_malloc(1787904)  # mallopt in this process, the variables for its children
    out = subprocess.run([sys.executable, "-c", "import os; print(os.environ['MALLOC_MMAP_THRESHOLD_'], "
                          "os.environ['MALLOC_ARENA_MAX'])"], capture_output=True, text=True, check=True).stdout
    assert out.split() == [threads.MALLOC_ENV["MALLOC_MMAP_THRESHOLD_"], threads.MALLOC_ENV["MALLOC_ARENA_MAX"]]


def test_batch_scheduling_for_the_process_and_its_later_threads():
    """dnpg.threads.batch_scheduling: SCHED_BATCH for the calling thread and every thread started after it (Zenoh's
    are), the default policy with DNPG_SCHED_BATCH=0."""
    code = ("import os, threading; from dnpg.threads import batch_scheduling; ok = batch_scheduling(); got = [];"
            "t = threading.Thread(target=lambda: got.append(os.sched_getscheduler(threading.get_native_id())));"
            "t.start(); t.join(); print(ok, os.sched_getscheduler(0), got[0])")
    for env, want in (({}, os.SCHED_BATCH), ({"DNPG_SCHED_BATCH": "0"}, os.SCHED_OTHER)):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                             env={**os.environ, "DNPG_SCHED_BATCH": "1", **env}).stdout.split()
        assert out == [str(want == os.SCHED_BATCH), str(want), str(want)]


def test_every_process_of_a_run_is_batch_scheduled(tmp_path):
    """A real dnpg run: the router, envserver, coordinator, recorder and each agent, every thread of each (Zenoh's
    included)."""
    import json
    from tests.e2e import kill_all, metrics_rows, start, wait_for
    run_dir = tmp_path / "run"
    proc = start("run", "scenarios/path-1-1.toml", "--out", str(run_dir), "--set", "train.rounds=100000", "--quiet")
    try:
        wait_for(lambda: metrics_rows(run_dir) >= 1 and (run_dir / "processes.json").exists(), 120, "a first round")
        procs = json.loads((run_dir / "processes.json").read_text())
        assert {p["role"] for p in procs} == {"router", "envserver", "coordinator", "recorder", "agent"}
        for p in procs:  # Zenoh's shared-memory watchdog threads make themselves real-time (SCHED_FIFO): theirs
            tids = [t for t in os.listdir(f"/proc/{p['pid']}/task")
                    if not open(f"/proc/{p['pid']}/task/{t}/comm").read().startswith("Watchdog")]
            assert len(tids) >= 3 and {os.sched_getscheduler(int(t)) for t in tids} == {os.SCHED_BATCH}, p["role"]
    finally:
        kill_all(run_dir, proc)
