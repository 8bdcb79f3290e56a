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


def single_thread_torch() -> None:
    import torch
    torch.set_num_threads(1)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set, or inter-op work already ran in this process
        pass
