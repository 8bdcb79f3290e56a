"""One compute thread per process: dnpg's tensors are small, and N processes share 2 cores.

``limit_env`` sets the thread-count variables of OpenMP (torch's intra-op pool, libgomp), MKL,
OpenBLAS (numpy) and numexpr to 1 unless the user set them; it must run before numpy or torch
is imported (``dnpg.cli.main`` calls it first, and children inherit the environment). The roles never import
torch (their numerics are dnpg.kernels); the centralized baseline, which does, sets torch's own pool.
"""
from __future__ import annotations

import os

THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
              "NUMEXPR_NUM_THREADS": "1", "VECLIB_MAXIMUM_THREADS": "1"}


def limit_env(env: dict | None = None) -> dict:
    """Set every THREAD_ENV variable that is not already set, in ``env`` (default os.environ)."""
    env = os.environ if env is None else env
    for k, v in THREAD_ENV.items():
        env.setdefault(k, v)
    return env


# glibc malloc for the processes of a run with a large W_i: a fixed mmap threshold (glibc raises it to the size of
# every large block freed, after which blocks of W_i's size stay in the heap and are never given back: 1.8 MB per
# W_i at N = 48) and two arenas (one per thread by default: the Zenoh callback thread and the main thread each kept
# their own). bench/scale.py at N = 48: agent USS 181 -> 84 MB (median), every process's PSS 10.5 -> 4.9 GB.
# Below COMPACT_MALLOC_MIN_BYTES glibc's defaults stay: the same settings cost 3-8% of the round time of the
# shipped 3-2-1 (W_i 46 KB; bench/modes.py, interleaved A/B), where they save nothing that matters.
MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": "131072", "MALLOC_ARENA_MAX": "2"}
COMPACT_MALLOC_MIN_BYTES = 256 << 10
_M_MMAP_THRESHOLD, _M_ARENA_MAX = -3, -8  # mallopt parameters (malloc.h)


def compact_malloc_wanted(W_bytes: int) -> bool:
    """The rule: compact malloc when W_i has at least COMPACT_MALLOC_MIN_BYTES; DNPG_MALLOC=0 / 1 decides instead."""
    forced = os.environ.get("DNPG_MALLOC")
    return forced == "1" if forced in ("0", "1") else W_bytes >= COMPACT_MALLOC_MIN_BYTES


def compact_malloc(W_bytes: int) -> bool:
    """Apply the rule to this process (mallopt, now: the template that run processes are forked from) and to the
    children it spawns (MALLOC_ENV in os.environ: glibc reads it at their start). Returns whether it applied."""
    if not compact_malloc_wanted(W_bytes):
        return False
    for k, v in MALLOC_ENV.items():
        os.environ.setdefault(k, v)
    import ctypes
    import ctypes.util
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc: the environment variables are harmless
        return True
    for param, name in ((_M_MMAP_THRESHOLD, "MALLOC_MMAP_THRESHOLD_"), (_M_ARENA_MAX, "MALLOC_ARENA_MAX")):
        value = os.environ[name]
        if value.isdigit():  # a user's own value that glibc would ignore is left to glibc
            mallopt(param, int(value))
    return True


# Linux's SCHED_BATCH for every process of a run (the router, envserver, coordinator, agents, recorder): the
# scheduler treats them as throughput work and a wake-up of one does not preempt another that is running. On 2 cores
# with 10 processes, each woken once or twice per consensus step, that preemption cost every process its caches
# mid-step: with SCHED_BATCH the ring-6 of bench/consensus.py ran 13-18% more steps/s (agents -13%, router -25% CPU
# per step; interleaved A/B, 2 pairs), the raw Zenoh ring 20-24% (its workers get the same policy in the bench), the
# shipped 3-2-1 3-12%. Any user may set it for their own processes; DNPG_SCHED_BATCH=0 leaves the default policy.
def batch_scheduling() -> bool:
    """SCHED_BATCH for this process's threads from now on (threads started later inherit it): before Zenoh opens."""
    if os.environ.get("DNPG_SCHED_BATCH", "1") == "0" or not hasattr(os, "SCHED_BATCH"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except OSError:  # not allowed here (a container's seccomp profile): the default policy
        return False
    return True
