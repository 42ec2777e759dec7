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

For numpy's default bit generator, PCG64 (O'Neill 2014: a 128-bit LCG, state' = a state + c,
output XSL-RR, a double from its top 53 bits), :func:`fill_uniform` steps the state itself
instead of calling it: the same numbers, about half the time (the call stops the loop around
it and each step waits on the last one's 128-bit multiply). It runs four steps at once, on
the states s_{k+1}..s_{k+4} advanced by four at a time (s_{k+4} = a^4 s_k + c (1 + a + a^2 +
a^3)), so the four multiplies do not wait on each other and the draws keep their order.
:func:`draw_source` checks, for each generator, that the state it will step lies where this
numpy build keeps it (the 128-bit words compared with ``bit_generator.state``), and falls back
to the call for any other bit generator or layout.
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

from qbot_runtime.algorithm.counter_stream import COUNTER_GAMMA, MIX1 as _MIX1, MIX2 as _MIX2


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


@intrinsic
def load_u64(typingctx, addr, idx):
    """The uint64 at ``addr + 8 idx``."""
    def codegen(context, builder, signature, args):
        i64 = ir.IntType(64)
        ptr = builder.inttoptr(args[0], i64.as_pointer())
        return builder.load(builder.gep(ptr, [args[1]]))
    return types.uint64(types.uint64, types.int64), codegen


@intrinsic
def store_u64(typingctx, addr, idx, value):
    """Write the uint64 ``value`` at ``addr + 8 idx``."""
    def codegen(context, builder, signature, args):
        i64 = ir.IntType(64)
        ptr = builder.inttoptr(args[0], i64.as_pointer())
        builder.store(args[2], builder.gep(ptr, [args[1]]))
        return context.get_dummy_value()
    return types.none(types.uint64, types.int64, types.uint64), codegen


@intrinsic
def muladd128(typingctx, ahi, alo, bhi, blo, chi, clo):
    """(a b + c) mod 2^128 of 128-bit numbers given as (high, low) uint64 words."""
    def codegen(context, builder, signature, args):
        i128 = ir.IntType(128)

        def join(hi, lo):
            return builder.or_(builder.shl(builder.zext(hi, i128), ir.Constant(i128, 64)), builder.zext(lo, i128))

        r = builder.add(builder.mul(join(args[0], args[1]), join(args[2], args[3])), join(args[4], args[5]))
        hi = builder.trunc(builder.lshr(r, ir.Constant(i128, 64)), ir.IntType(64))
        lo = builder.trunc(r, ir.IntType(64))
        return context.make_tuple(builder, signature.return_type, [hi, lo])
    u = types.uint64
    return types.UniTuple(u, 2)(u, u, u, u, u, u), codegen


_MASK64 = (1 << 64) - 1
_MASK128 = (1 << 128) - 1
#: PCG64's multiplier (PCG_DEFAULT_MULTIPLIER_128), a^4 and 1 + a + a^2 + a^3, mod 2^128
_PCG_A = 0x2360ED051FC65DA44385DF649FCCF645
_PCG_A4 = pow(_PCG_A, 4, 1 << 128)
_PCG_S4 = (1 + _PCG_A + _PCG_A * _PCG_A + _PCG_A * _PCG_A * _PCG_A) & _MASK128
_A_HI, _A_LO = np.uint64(_PCG_A >> 64), np.uint64(_PCG_A & _MASK64)
_A4_HI, _A4_LO = np.uint64(_PCG_A4 >> 64), np.uint64(_PCG_A4 & _MASK64)
_S4_HI, _S4_LO = np.uint64(_PCG_S4 >> 64), np.uint64(_PCG_S4 & _MASK64)
_U58, _U11, _U63, _U64 = np.uint64(58), np.uint64(11), np.uint64(63), np.uint64(64)
_U0 = np.uint64(0)


@numba.njit(inline="always")
def _pcg_double(hi, lo):
    """XSL-RR output of a PCG64 state, as numpy's next_double: (out >> 11) 2^-53."""
    x = hi ^ lo
    r = hi >> _U58
    v = (x >> r) | (x << ((_U64 - r) & _U63))
    return float(np.int64(v >> _U11)) * (1.0 / 9007199254740992.0)


@numba.njit(inline="always")
def fill_uniform(fn, state, out):
    """out[m] = the next double on [0, 1) of a generator from :func:`draw_source`.

    ``fn`` 0: ``state`` is a PCG64 state (128-bit state, then increment, low word first),
    stepped here; else ``fn(state)`` is called for every draw (:func:`next_double`).
    """
    n = out.shape[0]
    if fn != _U0:
        for m in range(n):
            out[m] = next_double(fn, state)
        return
    hi, lo = load_u64(state, 1), load_u64(state, 0)
    ihi, ilo = load_u64(state, 3), load_u64(state, 2)
    full = n - n % 4
    if full:
        ch, cl = muladd128(ihi, ilo, _S4_HI, _S4_LO, _U0, _U0)  # c (1 + a + a^2 + a^3)
        h0, l0 = muladd128(hi, lo, _A_HI, _A_LO, ihi, ilo)
        h1, l1 = muladd128(h0, l0, _A_HI, _A_LO, ihi, ilo)
        h2, l2 = muladd128(h1, l1, _A_HI, _A_LO, ihi, ilo)
        h3, l3 = muladd128(h2, l2, _A_HI, _A_LO, ihi, ilo)
        for m in range(0, full - 4, 4):
            out[m] = _pcg_double(h0, l0)
            out[m + 1] = _pcg_double(h1, l1)
            out[m + 2] = _pcg_double(h2, l2)
            out[m + 3] = _pcg_double(h3, l3)
            h0, l0 = muladd128(h0, l0, _A4_HI, _A4_LO, ch, cl)
            h1, l1 = muladd128(h1, l1, _A4_HI, _A4_LO, ch, cl)
            h2, l2 = muladd128(h2, l2, _A4_HI, _A4_LO, ch, cl)
            h3, l3 = muladd128(h3, l3, _A4_HI, _A4_LO, ch, cl)
        out[full - 4] = _pcg_double(h0, l0)
        out[full - 3] = _pcg_double(h1, l1)
        out[full - 2] = _pcg_double(h2, l2)
        out[full - 1] = _pcg_double(h3, l3)
        hi, lo = h3, l3
    for m in range(full, n):
        hi, lo = muladd128(hi, lo, _A_HI, _A_LO, ihi, ilo)
        out[m] = _pcg_double(hi, lo)
    store_u64(state, 0, lo)
    store_u64(state, 1, hi)


# -- the counter stream (particle_filter.draws: counter; qbot_runtime.algorithm.counter_stream) ---
# Draw i of a stream is a pure function of i, so a loop of draws has no chain from one draw to
# the next: it vectorises, and it fuses into the filter's weighing loop, where its integer
# multiplies run beside the floating-point divisions.
_U27, _U30, _U31, _U1 = np.uint64(27), np.uint64(30), np.uint64(31), np.uint64(1)
_HALF_PI = math.pi / 2.0
_S = tuple((-1.0) ** j / math.factorial(2 * j + 1) for j in range(8))  # sin x = x (S0 + S1 x^2 + ...)
_C = tuple((-1.0) ** j / math.factorial(2 * j) for j in range(9))  # cos x = C0 + C1 x^2 + ...
_S1, _S2, _S3, _S4, _S5, _S6, _S7 = _S[1:]
_C1, _C2, _C3, _C4, _C5, _C6, _C7, _C8 = _C[1:]


@numba.njit(inline="always")
def counter_double(key, index):
    """Draw ``index`` (uint64) of the counter stream seeded ``key`` (uint64), on [0, 1)."""
    z = key + (index + _U1) * COUNTER_GAMMA
    z = (z ^ (z >> _U30)) * _MIX1
    z = (z ^ (z >> _U27)) * _MIX2
    z = z ^ (z >> _U31)
    return float(np.int64(z >> _U11)) * (1.0 / 9007199254740992.0)


@numba.njit(inline="always")
def cos_sin_turn(u):
    """(cos 2 pi u, sin 2 pi u) for u in [0, 1), straight-line (vectorisable): the nearest
    quarter turn q exactly (4u is exact), the rest x = (4u - q) pi/2 in [-pi/4, pi/4] by the
    Taylor series (to x^15 and x^16: truncation below 1e-16), then the quarter turns."""
    t = 4.0 * u
    q = math.floor(t + 0.5)
    x = (t - q) * _HALF_PI
    z = x * x
    sp = _S7
    sp = sp * z + _S6
    sp = sp * z + _S5
    sp = sp * z + _S4
    sp = sp * z + _S3
    sp = sp * z + _S2
    sp = sp * z + _S1
    s = x + x * (z * sp)
    cp = _C8
    cp = cp * z + _C7
    cp = cp * z + _C6
    cp = cp * z + _C5
    cp = cp * z + _C4
    cp = cp * z + _C3
    cp = cp * z + _C2
    cp = cp * z + _C1
    c = 1.0 + z * cp
    odd = q == 1.0 or q == 3.0
    a = s if odd else c
    b = c if odd else s
    ca = -a if (q == 1.0 or q == 2.0) else a
    sb = -b if (q == 2.0 or q == 3.0) else b
    return ca, sb


@numba.njit(inline="always")
def counter_normals(key, start, out):
    """out[:] = standard normals by Box-Muller on the counter stream from draw ``start``:
    pair p takes draws start + 2p (u1) and start + 2p + 1 (u2), r = sqrt(-2 log(1 - u1)),
    out[2p] = r cos 2 pi u2, out[2p + 1] = r sin 2 pi u2. Uses 2 ceil(len / 2) draws."""
    n = out.shape[0]
    for p in range(n // 2):
        out[2 * p], out[2 * p + 1] = _box_muller(key, start + numba.uint64(2 * p))
    if n % 2:
        out[n - 1] = _box_muller(key, start + numba.uint64(n - 1))[0]


@numba.njit(inline="always")
def _box_muller(key, i):
    """The pair of gaussians of draws i (u1) and i + 1 (u2) of the counter stream."""
    r = math.sqrt(-2.0 * vlog(1.0 - counter_double(key, i)))
    c, s = cos_sin_turn(counter_double(key, i + _U1))
    return r * c, r * s


def _pcg64_state_address(rng: np.random.Generator) -> int:
    """Where ``rng``'s PCG64 keeps its 128-bit state and increment, or 0 if it is not a
    PCG64 or this numpy build lays them out otherwise than :func:`fill_uniform` reads them."""
    bg = rng.bit_generator
    if type(bg) is not np.random.PCG64:
        return 0
    try:
        st = bg.state["state"]
        addr = ctypes.c_uint64.from_address(int(bg.ctypes.state_address)).value  # pcg64_state.pcg_state
        words = (ctypes.c_uint64 * 4).from_address(addr)
    except (KeyError, TypeError, ValueError, AttributeError):  # pragma: no cover - other numpy
        return 0
    if (words[1] << 64 | words[0]) != st["state"] or (words[3] << 64 | words[2]) != st["inc"]:
        return 0  # pragma: no cover - a build with the emulated 128-bit type (high word first)
    return int(addr)


def draw_source(rng: np.random.Generator) -> tuple[int, int]:
    """(fn, state) for :func:`fill_uniform`: (0, the PCG64 state) where it can be stepped
    inline, else :func:`generator_addresses`. The same rules of use as the latter."""
    addr = _pcg64_state_address(rng)
    return (0, addr) if addr else generator_addresses(rng)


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
