"""exp, log and pow from correctly rounded operations only: the same bits on every CPU.

glibc's exp, log and pow have variants compiled for FMA that it picks at load time, and their last bits can
differ from the plain ones; numpy and torch call them (torch also has its own vectorised Sleef versions per
instruction set). These are short, textbook versions: Cody-Waite range reduction and a Taylor / atanh series in
Horner form, every operation an IEEE +, -, *, / or an exact scaling by a power of two. Accuracy: within 2 ulp
(tests/test_kernels.py measures it against math.exp / math.log over the range the kernels use).
"""
from __future__ import annotations

import math

from dnpg.kernels.jit import device, f8, kernel

LN2_HI = 6.93147180369123816490e-01  # ln 2 with its low 32 bits zero: k * LN2_HI is exact for |k| < 2^20
LN2_LO = 1.90821492927058770002e-10  # ln 2 - LN2_HI
INV_LN2 = 1.44269504088896338700e+00
EXP_MAX = 709.782712893383973096  # exp(x) overflows above
EXP_MIN = -745.133219101941108420  # and is 0 below
SQRT_HALF = 0.70710678118654752440


@device
def exp(x):
    """e^x: x = k ln2 + r, |r| <= ln2 / 2, e^r by its Taylor series to r^13 (truncation < 1e-17), times 2^k."""
    if x != x:
        return x
    if x > EXP_MAX:
        return math.inf
    if x < EXP_MIN:
        return 0.0
    k = math.floor(x * INV_LN2 + 0.5)
    r = (x - k * LN2_HI) - k * LN2_LO
    p = 1.0 / 6227020800.0
    p = p * r + 1.0 / 479001600.0
    p = p * r + 1.0 / 39916800.0
    p = p * r + 1.0 / 3628800.0
    p = p * r + 1.0 / 362880.0
    p = p * r + 1.0 / 40320.0
    p = p * r + 1.0 / 5040.0
    p = p * r + 1.0 / 720.0
    p = p * r + 1.0 / 120.0
    p = p * r + 1.0 / 24.0
    p = p * r + 1.0 / 6.0
    p = p * r + 0.5
    p = p * r + 1.0
    p = p * r + 1.0
    return math.ldexp(p, int(k))  # exact (a power of two), correctly rounded into the subnormals


@device
def log(x):
    """ln x: x = 2^e f with f in [sqrt(1/2), sqrt(2)), ln f = 2 atanh(s), s = (f-1)/(f+1), |s| < 0.172, by its
    series to s^23 (truncation < 1e-19)."""
    if x != x or x < 0.0:
        return math.nan
    if x == 0.0:
        return -math.inf
    if x == math.inf:
        return x
    f, e = math.frexp(x)  # exact: x = f 2^e, f in [0.5, 1)
    if f < SQRT_HALF:
        f *= 2.0
        e -= 1
    s = (f - 1.0) / (f + 1.0)
    z = s * s
    p = 1.0 / 23.0
    p = p * z + 1.0 / 21.0
    p = p * z + 1.0 / 19.0
    p = p * z + 1.0 / 17.0
    p = p * z + 1.0 / 15.0
    p = p * z + 1.0 / 13.0
    p = p * z + 1.0 / 11.0
    p = p * z + 1.0 / 9.0
    p = p * z + 1.0 / 7.0
    p = p * z + 1.0 / 5.0
    p = p * z + 1.0 / 3.0
    p = p * z
    lnf = 2.0 * s + 2.0 * s * p  # 2 s (1 + z/3 + z^2/5 + ...), the leading term kept apart
    return e * LN2_LO + lnf + e * LN2_HI


@device
def pow_(x, y):
    """x^y for x > 0 as exp(y ln x) (the kernels need it for the (mN)^-p scale only)."""
    return exp(y * log(x))


@kernel(f8(f8))
def exp_(x):
    """exp, callable from Python (tests, the scale of the networks)."""
    return exp(x)


@kernel(f8(f8))
def log_(x):
    return log(x)


@kernel(f8(f8, f8))
def power(x, y):
    """x^y = exp(y ln x), x > 0: the networks' scale (mN)^-p, the same bits on every CPU."""
    return pow_(x, y)
