"""The one decorator of every kernel, and the array types of their signatures.

Every kernel is compiled eagerly for the signatures it is declared with (``cache=True``: once per machine, then
loaded from numba's cache), so a call with any other types is a TypeError, never a silent compilation in a forked
child. ``fastmath`` is never set (see ``dnpg.kernels``); ``error_model="numpy"`` makes x / 0 an inf or NaN as
IEEE says instead of a Python exception; ``nogil``: the GIL is released while a kernel runs (a Zenoh delivery
thread can hand over the next sample meanwhile).

The cache is keyed by the kernels' sources. numba checks a cached kernel against its own file only (a hash of
its bytes), while a kernel inlines helpers of other files (``lanes`` in ``critic``, ``mathlib`` in ``actor``):
a change to one of those alone would leave the old machine code in use, other bits than the code says. So the
cache lives in a directory named after a hash of every ``dnpg/kernels/*.py`` (under ``NUMBA_CACHE_DIR`` when that
is set, else in this package's ``__pycache__``, else, in an installation the user cannot write, in
``~/.cache/dnpg``): other sources, another directory, a fresh compilation.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numba


def cache_dir(here: Path) -> str:
    """numba's cache directory for the kernels whose sources are the ``*.py`` of ``here``."""
    h = hashlib.sha256()
    for src in sorted(here.glob("*.py")):
        h.update(src.name.encode() + b"\0" + src.read_bytes() + b"\0")
    base = os.environ.get("NUMBA_CACHE_DIR")
    if not base:
        tree = here / "__pycache__"
        writable = os.access(tree if tree.is_dir() else here, os.W_OK)
        base = str(tree) if writable else os.path.join(os.environ.get("XDG_CACHE_HOME") or
                                                       os.path.expanduser("~/.cache"), "dnpg")
    return os.path.join(base, f"dnpg-kernels-{h.hexdigest()[:16]}")


# read by numba when a kernel is compiled or loaded (not when numba is imported)
numba.config.CACHE_DIR = cache_dir(Path(__file__).resolve().parent)
numba.config.SLP_VECTORIZE = 1  # the superword vectoriser (off in numba by default): lanes of one op, the same bits
from numba import types

f8 = types.float64
i8 = types.int64
b1 = types.boolean
F1 = types.Array(f8, 1, "C")
F2 = types.Array(f8, 2, "C")
F3 = types.Array(f8, 3, "C")
F4 = types.Array(f8, 4, "C")
R1 = types.Array(f8, 1, "C", readonly=True)  # a view of received bytes (np.frombuffer of a message)
R2 = types.Array(f8, 2, "C", readonly=True)
I1 = types.Array(i8, 1, "C")
I2 = types.Array(i8, 2, "C")
B2 = types.Array(b1, 2, "C")
B3 = types.Array(b1, 3, "C")


def kernel(*signatures, inline: str = "never"):
    """numba.njit, eager (``signatures``), cached, IEEE-exact (no fastmath)."""
    return numba.njit(list(signatures) if signatures else None, cache=True, nogil=True, error_model="numpy",
                      boundscheck=False, fastmath=False, inline=inline)


def device(fn):
    """A helper of the kernels (compiled with them for the types they call it with; LLVM inlines it)."""
    return numba.njit(cache=True, nogil=True, error_model="numpy", boundscheck=False, fastmath=False)(fn)


def entry(kernel_fn):
    """The machine code of a kernel's one signature, called without numba's dispatch (which looks up the types of
    every argument on every call: a microsecond for the critic step's 24). For the hot path only, whose arguments
    are its own buffers of exactly the declared types: a call with other types is not caught here."""
    (sig,) = kernel_fn.signatures
    return kernel_fn.overloads[sig].entry_point
