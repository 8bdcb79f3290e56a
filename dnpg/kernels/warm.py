"""Compile (first use on a machine) or load (from numba's cache) every kernel, before a process forks its roles.

Every kernel is compiled eagerly for its declared signatures when its module is imported (``dnpg.kernels.jit``),
so importing them all is the whole warm-up; ``dnpg run``'s template does it before it forks (the children inherit
the machine code), ``make venv`` once after installing (so the first run does not pay the compilation), and a
process that imports a role core does it on its own. ``python -m dnpg.kernels.warm`` prints what it loaded.
"""
from __future__ import annotations

import sys
import time


def warm() -> dict[str, int]:
    """Import every kernel module; the number of compiled signatures per kernel."""
    from dnpg.kernels import actor, critic, exact, mathlib
    out = {}
    for mod in (mathlib, critic, actor, exact):
        for name in dir(mod):
            f = getattr(mod, name)
            eager = hasattr(f, "py_func") and not getattr(f, "_can_compile", True)  # a kernel, not a device helper
            if eager and f.py_func.__module__ == mod.__name__:
                out[f"{mod.__name__.rsplit('.', 1)[1]}.{name}"] = len(f.signatures)
    return out


if __name__ == "__main__":
    t0 = time.perf_counter()
    got = warm()
    print(f"dnpg kernels: {sum(got.values())} signatures of {len(got)} kernels ready in {time.perf_counter() - t0:.1f} s")
    sys.exit(0)
