"""Vectorisable ``log`` and ``exp`` for compiled loops, and a bit generator's draws from them.

numba compiles ``math.log`` and ``math.exp`` to calls of the C library, one element at a
time; a call in a loop also stops LLVM from vectorising the rest of the loop. The particle
filter's two transcendental functions are written here as straight-line arithmetic on the
IEEE 754 bits instead, so a loop that uses them compiles to SIMD code (four doubles a step on
these x86-64 machines) and the filter's passes fuse into a few compiled loops:

``log(x)``  x = 2^k m with m in [sqrt(1/2), sqrt(2)); log m = 2 atanh(s), s = (m - 1)/(m + 1),
            |s| < 0.1716, by its series to s^19 (truncation below 2^-54 relative);
            log x = k ln2 + log m with ln 2 split in two (Cody and Waite).
``exp_weight(v)``  exp v for the particle weights, v = log w - max log w <= 0: v = k ln2 + r,
            |r| <= ln2 / 2, exp r by its Taylor series to r^13 (truncation below 2^-55
            relative), times 2^k put into the exponent bits. Below v = -354 it returns 0:
            such a weight is under 1e-154 of the best particle's, far below the last bit of
            any sum it enters, and flushing it keeps every weight and every squared weight a
            normal number (subnormal arithmetic costs about 100 cycles an operation on x86).

Both are within 2 ulp of the correctly rounded result over their domains (a test checks
them against numpy on 10^6 points); they use no tables and need no fast-math flag beyond
fused multiply-adds, so a loop gives the same bits wherever they are inlined. ``log``'s
domain is positive, finite, normal x (the filter's squared distances are clamped to at
least d_min^2; NaN gives NaN, 0 or inf give finite nonsense); ``exp_weight`` is only
called with a finite peak subtracted (it gives 0 for NaN).

Draws: :func:`next_double` calls a numpy bit generator's own ``next_double`` through the
addresses of its public ``ctypes`` interface, so a compiled loop draws exactly the numbers
``Generator.random`` would have drawn, in the same order, from the same state (which it
advances): no per-call overhead, and rows of many generators in one kernel.
"""

from __future__ import annotations

import ctypes
import math
from decimal import Decimal, getcontext

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic


@intrinsic
def f64_bits(typingctx, x):
    """The bits of a float64 as an int64 (a bit cast, no conversion)."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))
    return types.int64(types.float64), codegen


@intrinsic
def bits_f64(typingctx, b):
    """The float64 whose bits are the int64 ``b``."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())
    return types.float64(types.int64), codegen


@intrinsic
def next_double(typingctx, fn, state):
    """``fn(state)`` for a bit generator's ``ctypes.next_double`` and ``ctypes.state`` addresses."""
    def codegen(context, builder, signature, args):
        voidp = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.DoubleType(), [voidp])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        s = builder.inttoptr(args[1], voidp)
        return builder.call(f, [s])
    return types.float64(types.uint64, types.uint64), codegen


def generator_addresses(rng: np.random.Generator) -> tuple[int, int]:
    """(next_double, state) addresses of ``rng``'s bit generator for :func:`next_double`.

    The caller keeps ``rng`` alive while the addresses are in use, and uses the generator
    from one thread at a time (as numpy itself requires).
    """
    c = rng.bit_generator.ctypes
    return int(ctypes.cast(c.next_double, ctypes.c_void_p).value), int(c.state_address)


# -- constants, derived here -------------------------------------------------------------------
def _split_ln2() -> tuple[float, float]:
    """ln 2 = hi + lo with hi's low 32 bits zero (k hi exact for |k| < 2^21)."""
    getcontext().prec = 50
    ln2 = Decimal(2).ln()
    hi = float(ln2)
    hi = np.array([hi]).view(np.int64)[0] & ~np.int64(0xFFFFFFFF)
    hi = float(np.array([hi]).view(np.float64)[0])
    lo = float(ln2 - Decimal(hi))
    return hi, lo


LN2_HI, LN2_LO = _split_ln2()
INV_LN2 = 1.0 / math.log(2.0)
_EXP_FLOOR = -354.0  #: exp below it is 0: squares of weights stay normal
_SHIFTER = 1.5 * 2.0 ** 52  #: adding it rounds to an integer held in the low bits
_SHIFTER_BITS = int(np.array([_SHIFTER]).view(np.int64)[0])
_SQRT_HALF_BITS = int(np.array([math.sqrt(0.5)]).view(np.int64)[0])
# series coefficients: 1/(2j + 1) for atanh, 1/j! for exp
_A3, _A5, _A7, _A9, _A11, _A13, _A15, _A17, _A19 = (1.0 / (2 * j + 1) for j in range(1, 10))
_E = tuple(1.0 / math.factorial(j) for j in range(14))
_E2, _E3, _E4, _E5, _E6, _E7, _E8, _E9, _E10, _E11, _E12, _E13 = _E[2:]


@numba.njit(inline="always")
def vlog(x):
    """log x for positive, finite, normal x (see the module docstring)."""
    b = f64_bits(x)
    k = (b - _SQRT_HALF_BITS) >> 52
    m = bits_f64(b - (k << 52))
    f = m - 1.0
    s = f / (2.0 + f)
    z = s * s
    p = _A19
    p = p * z + _A17
    p = p * z + _A15
    p = p * z + _A13
    p = p * z + _A11
    p = p * z + _A9
    p = p * z + _A7
    p = p * z + _A5
    p = p * z + _A3
    s2 = s + s
    kf = float(k)
    res = kf * LN2_HI + ((s2 * (z * p) + kf * LN2_LO) + s2)
    return res if x == x else x  # NaN stays NaN


@numba.njit(inline="always")
def exp_weight(v):
    """exp v for v <= 0, and exactly 0 for v <= -354 (see the module docstring)."""
    y = v if v > _EXP_FLOOR else _EXP_FLOOR
    # k = round(y / ln2) by the 1.5 * 2^52 shifter: its low bits are k, no float -> int
    t = y * INV_LN2 + _SHIFTER
    kf = t - _SHIFTER
    k = f64_bits(t) - _SHIFTER_BITS
    r = (y - kf * LN2_HI) - kf * LN2_LO
    p = _E13
    p = p * r + _E12
    p = p * r + _E11
    p = p * r + _E10
    p = p * r + _E9
    p = p * r + _E8
    p = p * r + _E7
    p = p * r + _E6
    p = p * r + _E5
    p = p * r + _E4
    p = p * r + _E3
    p = p * r + _E2
    p = p * r + 1.0
    p = p * r + 1.0
    e = bits_f64(f64_bits(p) + (k << 52))  # p 2^k: -511 <= k <= 0 keeps it normal
    return e if v > _EXP_FLOOR else 0.0
