"""One compute thread per process: dnpg's tensors are small, and N processes share 2 cores.

``limit_env`` sets the thread-count variables of OpenMP (torch's intra-op pool, libgomp), MKL,
OpenBLAS (numpy) and numexpr to 1 unless the user set them; it must run before numpy or torch
is imported (``dnpg.cli.main`` calls it first, and children inherit the environment).
``single_thread_torch`` then pins torch's intra- and inter-op pools to one thread before any
torch work (the inter-op pool can only be sized before it starts).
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


# glibc malloc for the processes of a dnpg run: a fixed mmap threshold (glibc raises it to the size of every large
# block freed, after which blocks of W_i's size stay in the heap and are never given back: 1.8 MB per W_i at N = 48)
# and two arenas (one per thread by default: the Zenoh callback thread and the main thread each kept their own).
# bench/scale.py at N = 48: agent USS 181 -> 75 MB (median), every process's PSS 10.5 -> 4.7 GB.
MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": "131072", "MALLOC_ARENA_MAX": "2"}
_M_MMAP_THRESHOLD, _M_ARENA_MAX = -3, -8  # mallopt parameters (malloc.h)


def malloc_env(env: dict) -> dict:
    """Set every MALLOC_ENV variable that is not already set in ``env`` (a child's environment: glibc reads it at
    start-up)."""
    for k, v in MALLOC_ENV.items():
        env.setdefault(k, v)
    return env


def compact_malloc() -> None:
    """The same settings for this process, now (mallopt): the template that run processes are forked from."""
    import ctypes
    import ctypes.util
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc: nothing to tune
        return
    mallopt(_M_MMAP_THRESHOLD, int(os.environ.get("MALLOC_MMAP_THRESHOLD_", MALLOC_ENV["MALLOC_MMAP_THRESHOLD_"])))
    mallopt(_M_ARENA_MAX, int(os.environ.get("MALLOC_ARENA_MAX", MALLOC_ENV["MALLOC_ARENA_MAX"])))


def single_thread_torch() -> None:
    import torch
    torch.set_num_threads(1)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set, or inter-op work already ran in this process
        pass
