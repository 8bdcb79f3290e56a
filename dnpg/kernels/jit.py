"""The one decorator of every kernel, and the array types of their signatures.

Every kernel is compiled eagerly for the signatures it is declared with (``cache=True``: once per machine, then
loaded from numba's cache), so a call with any other types is a TypeError, never a silent compilation in a forked
child. ``fastmath`` is never set (see ``dnpg.kernels``); ``error_model="numpy"`` makes x / 0 an inf or NaN as
IEEE says instead of a Python exception; ``nogil``: the GIL is released while a kernel runs (a Zenoh delivery
thread can hand over the next sample meanwhile).
"""
from __future__ import annotations

import numba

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
