"""Fused kernels of one particle-filter update, eqs. (11)-(14), in a few passes over the data.

Per particle m, with the noise draws u_m of (11) already in a buffer::

    d2_m   = ||p_m - x_i||^2                                   squared distance, no root
    o_m    = c - (s/2) log(max(d2_m, d_min^2)) + sqrt(R) u_m  (11), log d = log(d^2) / 2
    lw_m  += -(o_r - o_m)^2 / (2R)                             (12) in log space, accumulated
    peak   = max_m lw_m

then::

    w_m = exp(lw_m - peak);  S = sum w_m;  Q = sum w_m^2;  E = sum w_m p_m
    (13) w'_m = w_m / S,  ESS = S^2 / Q,  estimate (14) in expectation = E / S

Both forms take preallocated arrays and allocate nothing on the large arrays. ``numba``
compiles the loops when it is installed (x86-64 and ARM): the noise draws straight from the
generator's state, then one vectorised loop for the distances, (11) and (12) with
:func:`qbot_runtime.algorithm.vmath.vlog`, the peak, and one for the shift and
:func:`~qbot_runtime.algorithm.vmath.exp_weight` followed by the sums. Without numba the numpy form
runs, with the same results to floating-point tolerance (a test checks both against the
literal transcription of (11)-(14), and against each other).

numba caches compiled kernels per source file, and a kernel that inlines code from another
module would not be recompiled when only that module changes: :mod:`qbot_runtime.algorithm.jit_cache`
binds this module's cached kernels to :mod:`qbot_runtime.algorithm.vmath`'s source (and the batch
world's to this module's).
"""

from __future__ import annotations

import math

import numpy as np

from pathlib import Path

from qbot_runtime.algorithm.jit_cache import bind_to_inlined

try:  # pragma: no cover - exercised by whichever is installed
    import numba

    _jit = numba.njit(cache=True, fastmath=False, nogil=True)
    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False

    def _jit(f):
        return f


# The fused form: the noise draws, then two compiled loops over the particles with the
# vectorisable log and exp of .vmath (numba's math.log / math.exp are scalar libm calls that
# also keep the loop around them scalar), so nothing else passes over the data. The same
# inlined code weighs one robot's filter (ParticleFilter) and every row of the batch world
# (sim_backend.batch.batch_kernels), compiled with the same flags, so both give the same bits.
# ``contract`` lets LLVM fuse a * b + c into one FMA (x86-64 since 2013, every ARMv8).
_FUSED = dict(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})

if HAVE_NUMBA:
    from qbot_runtime.algorithm.vmath import counter_double, counter_normals, exp_weight, fill_uniform, vlog

    @numba.njit(inline="always")
    def draw_uniform(fn, state, out):
        """out[m] = the bit generator's next double on [0, 1) (``Generator.random``'s draws),
        from :func:`qbot_runtime.algorithm.vmath.draw_source`'s (fn, state)."""
        fill_uniform(fn, state, out)

    @numba.njit(inline="always")
    def weigh_row(px, py, x, y, noise, scale, reading, offset, half_slope, min_d2, inv2r, log_w, weights):
        """(11), (12) in log space and the sums of (13), (14) for one filter, in place.

        Returns (peak, S, Q, Ex, Ey, Er): the peak of the accumulated log-weights (non-finite:
        degenerate, nothing else is computed), and with ``log_w`` shifted to a maximum of 0
        and ``weights`` = exp(log_w), the sums of w, w^2, w x, w y and w (x^2 + y^2) (four
        interleaved partial sums each, added in a fixed order).
        """
        for m in range(log_w.shape[0]):  # squared distance, (11), (12): one vectorised loop
            dx = px[m] - x
            dy = py[m] - y
            d2 = dx * dx + dy * dy
            d2 = min_d2 if d2 < min_d2 else d2  # a NaN particle stays NaN: degenerate, as numpy's
            r = reading - (offset - half_slope * vlog(d2) + noise[m] * scale)
            log_w[m] = log_w[m] - r * r * inv2r
        return shift_and_sum(px, py, log_w, weights)

    @numba.njit(inline="always")
    def weigh_row_counter(px, py, x, y, key, base, scale, reading, offset, half_slope, min_d2, inv2r, log_w,
                          weights):
        """:func:`weigh_row` with the rand term of (11) ``scale *`` draw ``base + m`` of the counter
        stream ``key`` (``particle_filter.draws: counter``), computed in the loop itself: no pass
        of its own, and no chain from one draw to the next."""
        for m in range(log_w.shape[0]):
            dx = px[m] - x
            dy = py[m] - y
            d2 = dx * dx + dy * dy
            d2 = min_d2 if d2 < min_d2 else d2
            u = counter_double(key, base + numba.uint64(m))
            r = reading - (offset - half_slope * vlog(d2) + u * scale)
            log_w[m] = log_w[m] - r * r * inv2r
        return shift_and_sum(px, py, log_w, weights)

    @numba.njit(inline="always")
    def shift_and_sum(px, py, log_w, weights):
        """The rest of :func:`weigh_row` after (11), (12): the peak, the shift, exp, the sums."""
        N = log_w.shape[0]
        full = N - N % 4
        p0 = p1 = p2 = p3 = -math.inf  # the peak in four lanes; a NaN sticks
        for m in range(0, full, 4):
            v = log_w[m]
            p0 = v if (v > p0 or v != v) else p0
            v = log_w[m + 1]
            p1 = v if (v > p1 or v != v) else p1
            v = log_w[m + 2]
            p2 = v if (v > p2 or v != v) else p2
            v = log_w[m + 3]
            p3 = v if (v > p3 or v != v) else p3
        for m in range(full, N):
            v = log_w[m]
            p0 = v if (v > p0 or v != v) else p0
        peak = p0
        for v in (p1, p2, p3):
            peak = v if (v > peak or v != v) else peak
        if not math.isfinite(peak):
            return peak, 0.0, 0.0, 0.0, 0.0, 0.0
        for m in range(N):  # shift, exp: one vectorised loop
            v = log_w[m] - peak
            log_w[m] = v
            weights[m] = exp_weight(v)
        s0 = s1 = s2 = s3 = q0 = q1 = q2 = q3 = 0.0
        x0 = x1 = x2 = x3 = y0 = y1 = y2 = y3 = 0.0
        r0 = r1 = r2 = r3 = 0.0
        for m in range(0, full, 4):
            w0 = weights[m]
            w1 = weights[m + 1]
            w2 = weights[m + 2]
            w3 = weights[m + 3]
            r0 += w0 * (px[m] * px[m] + py[m] * py[m])
            r1 += w1 * (px[m + 1] * px[m + 1] + py[m + 1] * py[m + 1])
            r2 += w2 * (px[m + 2] * px[m + 2] + py[m + 2] * py[m + 2])
            r3 += w3 * (px[m + 3] * px[m + 3] + py[m + 3] * py[m + 3])
            s0 += w0
            s1 += w1
            s2 += w2
            s3 += w3
            q0 += w0 * w0
            q1 += w1 * w1
            q2 += w2 * w2
            q3 += w3 * w3
            x0 += w0 * px[m]
            x1 += w1 * px[m + 1]
            x2 += w2 * px[m + 2]
            x3 += w3 * px[m + 3]
            y0 += w0 * py[m]
            y1 += w1 * py[m + 1]
            y2 += w2 * py[m + 2]
            y3 += w3 * py[m + 3]
        for m in range(full, N):
            w0 = weights[m]
            s0 += w0
            q0 += w0 * w0
            x0 += w0 * px[m]
            y0 += w0 * py[m]
            r0 += w0 * (px[m] * px[m] + py[m] * py[m])
        return (peak, (s0 + s1) + (s2 + s3), (q0 + q1) + (q2 + q3), (x0 + x1) + (x2 + x3), (y0 + y1) + (y2 + y3),
                (r0 + r1) + (r2 + r3))

    @numba.njit(**_FUSED)
    def _update_row(px, py, x, y, noise, draw, fn, state, scale, reading, offset, half_slope, min_d2,
                    inv2r, log_w, weights, counted, key, base):
        if counted:
            return weigh_row_counter(px, py, x, y, key, base, scale, reading, offset, half_slope, min_d2, inv2r,
                                     log_w, weights)
        if draw:
            draw_uniform(fn, state, noise)
        return weigh_row(px, py, x, y, noise, scale, reading, offset, half_slope, min_d2, inv2r, log_w, weights)

    @numba.njit(**_FUSED)
    def _counter_normals(key, start, out):
        counter_normals(key, start, out)


@_jit
def _gather(src, idx, dst):
    """dst[:, k] = src[:, idx[k]]; returns the extent (max - min) of each row of dst."""
    lo0 = lo1 = math.inf
    hi0 = hi1 = -math.inf
    for k in range(idx.shape[0]):
        j = idx[k]
        a = src[0, j]
        b = src[1, j]
        dst[0, k] = a
        dst[1, k] = b
        lo0 = min(lo0, a)
        hi0 = max(hi0, a)
        lo1 = min(lo1, b)
        hi1 = max(hi1, b)
    return hi0 - lo0, hi1 - lo1


@_jit
def _systematic_gather(weights, u, src, dst):
    """resampling.systematic's indexes for offset ``u``, then :func:`_gather` of them.

    The same arithmetic as the numpy form: cumulative sums in order, positions (u + k) / N
    scaled by the total, a linear merge clipped to N - 1; returns the extent of each row.
    """
    n = weights.shape[0]
    total = 0.0
    for j in range(n):
        total += weights[j]
    idx = np.empty(n, np.int64)
    j = 0
    c = weights[0]
    for k in range(n):
        p = (u + k) / n * total
        while j < n - 1 and c <= p:
            j += 1
            c += weights[j]
        idx[k] = j
    return _gather(src, idx, dst)


def resample_systematic(weights, rng, src, dst, use_numba: bool = True) -> tuple[float, float]:
    """Systematic resampling of the cloud ``src`` into ``dst`` (one uniform draw from ``rng``,
    as :func:`qbot_runtime.algorithm.resampling.systematic`); returns the extent per axis."""
    if use_numba and HAVE_NUMBA:
        return _systematic_gather(weights, rng.random(), src, dst)
    from qbot_runtime.algorithm.resampling import systematic

    return gather(src, systematic(weights, rng), dst, use_numba)


@_jit
def _jitter(p, z, s0, s1, x0, x1, y0, y1):
    """p[:, m] += z[m] * (s0, s1), clipped to the box: the roughening step, in place."""
    for m in range(p.shape[1]):
        a = p[0, m] + z[m, 0] * s0
        b = p[1, m] + z[m, 1] * s1
        p[0, m] = x0 if a < x0 else (x1 if a > x1 else a)
        p[1, m] = y0 if b < y0 else (y1 if b > y1 else b)


def gather(src, idx, dst, use_numba: bool = True) -> tuple[float, float]:
    """Resampled cloud ``dst = src[:, idx]`` and its extent per axis."""
    if use_numba and HAVE_NUMBA:
        return _gather(src, idx, dst)
    np.take(src, idx, axis=1, out=dst)
    ext = dst.max(axis=1) - dst.min(axis=1)
    return float(ext[0]), float(ext[1])


def jitter(p, z, sigma, lo, hi, use_numba: bool = True) -> None:
    """Roughening: ``p += z.T * sigma`` clipped to [lo, hi], in place (z is (N, 2))."""
    if use_numba and HAVE_NUMBA:
        _jitter(p, z, float(sigma[0]), float(sigma[1]), float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))
        return
    cloud = p.T
    cloud += z * sigma
    np.clip(cloud, lo, hi, out=cloud)


def _numpy_pass1(px, py, x, y, noise, reading, offset, half_slope, min_d2, inv2r, log_w, tmp):
    d2, sq = tmp[0], tmp[1]
    np.subtract(px, x, out=d2)
    np.multiply(d2, d2, out=d2)
    np.subtract(py, y, out=sq)
    np.multiply(sq, sq, out=sq)
    d2 += sq
    np.maximum(d2, min_d2, out=d2)
    np.log(d2, out=d2)
    d2 *= -half_slope
    d2 += offset
    d2 += noise
    np.subtract(reading, d2, out=d2)
    np.multiply(d2, d2, out=d2)
    d2 *= -inv2r
    log_w += d2
    return float(log_w.max())


def update_in_place(px, py, x, y, noise, reading, offset, half_slope, min_d2, R, log_w, weights, tmp,
                    use_numba: bool = True, scale: float = 1.0, draw=None, counter=None):
    """One weighting step in place; returns ``(S, Q, Ex, Ey, Er)`` of the sums (Er = sum w (x^2 + y^2)),
    or None if degenerate.

    The rand term of (11) is ``scale * noise``. With ``draw = (fn, state)`` (from
    :func:`qbot_runtime.algorithm.vmath.draw_source`) the compiled form first fills
    ``noise`` with the generator's uniform draws, as ``Generator.random(out=noise)`` would.
    With ``counter = (key, start)`` the rand term's draws are draws start .. start + N - 1
    of the counter stream ``key`` (computed in the weighing loop; ``noise`` is not read,
    except by the numpy form, which fills it first).
    ``log_w`` is shifted so its maximum is 0; ``weights`` holds exp(log_w) unnormalised;
    ``tmp`` is a (2, N) scratch buffer used by the numpy form.
    """
    inv2r = 0.5 / R
    if use_numba and HAVE_NUMBA:
        fn, state = draw if draw is not None else (0, 0)
        key, start = counter if counter is not None else (0, 0)
        peak, s, q, ex, ey, er = _update_row(px, py, x, y, noise, draw is not None, fn, state, scale, reading,
                                             offset, half_slope, min_d2, inv2r, log_w, weights,
                                             counter is not None, np.uint64(key), np.uint64(start))
        if not math.isfinite(peak):
            return None
        return s, q, ex, ey, er
    if draw is not None:
        raise ValueError("draw= needs the compiled form")
    if counter is not None:
        from qbot_runtime.algorithm.counter_stream import counter_doubles_numpy

        noise[:] = counter_doubles_numpy(counter[0], counter[1], len(noise))
    if scale != 1.0:
        noise = noise * scale
    peak = _numpy_pass1(px, py, x, y, noise, reading, offset, half_slope, min_d2, inv2r, log_w, tmp)
    if not math.isfinite(peak):
        return None
    log_w -= peak
    np.exp(log_w, out=weights)
    return (float(weights.sum()), float(weights @ weights), float(weights @ px), float(weights @ py),
            float(weights @ (px * px + py * py)))


def counter_normals_into(key: int, start: int, out: np.ndarray, use_numba: bool = True) -> None:
    """Fill the contiguous float array ``out`` (any shape, in its memory order) with the
    counter stream's standard normals from draw ``start`` (2 ceil(size / 2) draws)."""
    flat = out.reshape(-1)
    if use_numba and HAVE_NUMBA:
        _counter_normals(np.uint64(key), np.uint64(start), flat)
        return
    from qbot_runtime.algorithm.counter_stream import counter_normals_numpy

    flat[:] = counter_normals_numpy(key, start, flat.shape[0])


def reseed_indexes(n: int, fraction: float) -> slice:
    """The particles a re-seed draws again: every round(1 / fraction)-th of the cloud (its
    order is its ancestors', which says nothing of where they are)."""
    return slice(0, n, max(1, int(round(1.0 / fraction))))


def spread_from_sums(s: float, ex: float, ey: float, er: float) -> float:
    """Root of the trace of the weighted covariance from the sums of :func:`update_in_place`:
    sqrt(Er / S - (Ex / S)^2 - (Ey / S)^2), at least 0."""
    mx = ex / s
    my = ey / s
    return math.sqrt(max(0.0, er / s - mx * mx - my * my))


def cloud_spread(p, estimate) -> float:
    """The same of an equally weighted cloud ``p`` (2, N) about its mean ``estimate``."""
    d0 = p[0] - estimate[0]
    d1 = p[1] - estimate[1]
    return math.sqrt(float(np.mean(d0 * d0 + d1 * d1)))


def warm_up() -> None:
    """Run both forms once on tiny arrays, so numba compiles (or loads its cache) now."""
    n = 4
    px, py = np.linspace(0.0, 1.0, n), np.linspace(1.0, 2.0, n)
    src, dst = np.stack([px, py]), np.empty((2, n))
    for use in (True, False):
        update_in_place(px, py, 0.5, 0.5, np.zeros(n), -70.0, -69.0, 0.98, 1e-4, 5.0,
                        np.zeros(n), np.empty(n), np.empty((2, n)), use)
        gather(src, np.arange(n), dst, use)
        resample_systematic(np.full(n, 1.0 / n), np.random.default_rng(0), src, dst, use)
        jitter(dst, np.zeros((n, 2)), np.ones(2), np.zeros(2), np.ones(2), use)
    from qbot_runtime.algorithm.resampling import systematic

    systematic(np.full(n, 1.0 / n), np.random.default_rng(0))


# the cached kernels above inline qbot_runtime.algorithm.vmath: recompile when it changes
bind_to_inlined(globals(), [Path(__file__).with_name("vmath.py")])
