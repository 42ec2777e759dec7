"""The particle filter of one robot, eqs. (11)-(14).

For each signal reading o_r(i, t) taken at the robot's hand position x_i(t):

    o_m(i, t) = f(x_i(t), p_m(i, t)) + sqrt(R) rand                       (11)
    w_m(i, t) = 1 / sqrt(2 pi R) exp(-(o_r - o_m)^2 / (2 R))              (12)
    w'_m      = w_m / sum_m w_m                                           (13)
    resample p_m -> p'_m by w'_m
    p_s(i, t) = sum_m p'_m / N                                            (14)

The source is static, so a filter that resamples every 1 ms step with no process noise
collapses onto a few particles (docs/design.md section 4). :class:`ParticleFilter` therefore
keeps log-weights across readings (sequential importance sampling), resamples only when the
effective sample size drops below ``resample_threshold x N``, and roughens the resampled
cloud (Gordon, Salmond, Smith 1993): a gaussian jitter of sigma_k = K E_k N^(-1/2) per axis,
E_k the cloud's extent. Between resamples the estimate is the weighted mean sum w'_m p_m,
whose expectation is (14). ``resample_threshold = 1`` and ``roughening = 0`` is the literal
every-step filter; :func:`paper_update` is (11)-(14) transcribed as printed, kept for tests
and as the benchmark baseline.

The constant 1/sqrt(2 pi R) of (12) cancels in (13), so it is dropped in log space.

Draws (``particle_filter.draws``): with ``generator`` (the default) the rand term of (11) and
the roughening's gaussians come from the robot's generator one after another, the numbers of
earlier versions. With ``counter`` they come from a counter-based stream keyed once from that
generator (:mod:`qbot_runtime.algorithm.counter_stream`): the uniforms are computed inside the
weighing loop (no pass of their own), the gaussians by Box-Muller in one vectorised loop. The
initial cloud, the resampling offset and the re-seeds come from the generator either way.
"""

from __future__ import annotations

import math

import numpy as np

from qbot_runtime.config.scenario import ArenaSection, ParticleFilterSection
from qbot_runtime.algorithm.counter_stream import new_key
from qbot_runtime.algorithm.pf_kernels import (HAVE_NUMBA, cloud_spread, counter_normals_into, gather, jitter,
                                               reseed_indexes, resample_systematic, spread_from_sums,
                                               update_in_place)
from qbot_runtime.algorithm.resampling import RESAMPLERS
from qbot_runtime.algorithm.signal_model import SignalModel, draw_noise

if HAVE_NUMBA:
    from qbot_runtime.algorithm.vmath import draw_source


class ParticleFilter:
    """Static-source particle filter with ESS-triggered resampling and roughening.

    Parameters
    ----------
    cfg
        ``particle_filter`` section of the scenario.
    arena
        the search area; particles start uniform over it and are kept inside it.
    model
        the signal model f used for the predicted readings (11).
    rng
        the generator every draw of this filter comes from.
    """

    def __init__(self, cfg: ParticleFilterSection, arena: ArenaSection, model: SignalModel,
                 rng: np.random.Generator, use_numba: bool = True):
        self.n = cfg.particles
        self.cfg = cfg
        self.lo = np.array([arena.x_min, arena.y_min])
        self.hi = np.array([arena.x_max, arena.y_max])
        self.model = model
        self.rng = rng
        self.R = cfg.noise_variance
        self.use_numba = use_numba and HAVE_NUMBA
        # the compiled kernel draws (11)'s uniform noise straight from this generator
        self._draw = draw_source(rng) if self.use_numba else None
        self._resample = RESAMPLERS[cfg.resampler]
        self._rough = cfg.roughening / math.sqrt(self.n)
        # particles stored as two contiguous rows (x, y) for the kernels; .particles is (N, 2)
        self._p = np.empty((2, self.n))
        self._p_next = np.empty((2, self.n))  # the other buffer of a resample
        self._z = np.empty((self.n, 2))  # roughening draws
        self.log_w = np.zeros(self.n)
        self.weights = np.full(self.n, 1.0 / self.n)
        # scratch buffers: no allocation per update on the large arrays
        self._noise = np.empty(self.n)
        self._tmp = np.empty((2, self.n))
        self.updates = 0
        self.resamples = 0
        self.reinitialisations = 0
        self.reseeds = 0  #: partial re-initialisations about the team's estimate (:meth:`reseed`)
        self.skipped = 0
        self.reset()
        # draws 'counter': the per-particle draws from a counter stream keyed once, now
        self.counted = cfg.draws == "counter"
        self.key = new_key(rng) if self.counted else 0  #: the counter stream's seed
        self.drawn = 0  #: draws taken from the counter stream so far (the next one's index)

    def __getstate__(self) -> dict:
        # the draw addresses point into this filter's generator: a copy (copy.deepcopy,
        # pickle) takes them anew from its own generator in __setstate__
        state = self.__dict__.copy()
        state["_draw"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.use_numba = self.use_numba and HAVE_NUMBA  # unpickled where numba is missing
        self._draw = draw_source(self.rng) if self.use_numba else None

    @property
    def particles(self) -> np.ndarray:
        """The cloud as an (N, 2) view."""
        return self._p.T

    def reset(self) -> None:
        """(i): N particles uniform over the search area, equal weights."""
        self.particles[:] = self.rng.uniform(self.lo, self.hi, size=(self.n, 2))
        self.log_w.fill(0.0)
        self.weights.fill(1.0 / self.n)
        self.estimate = self._p.mean(axis=1)
        #: root of the trace of the cloud's weighted covariance after the last update, m
        self.spread = cloud_spread(self._p, self.estimate)

    def update(self, x_robot, reading: float) -> bool:
        """Weigh the particles by one reading taken at ``x_robot``; False if skipped."""
        if not math.isfinite(reading) or not (math.isfinite(x_robot[0]) and math.isfinite(x_robot[1])):
            self.skipped += 1
            return False
        m = self.model
        # the rand term of (11): sqrt(R) u with u drawn into a preallocated buffer (uniform:
        # by the compiled kernel itself, the same draws as self.rng.random(out=...))
        kind = self.cfg.predict_noise
        draw = counter = None
        if kind == "uniform" and self.counted:  # drawn inside the weighing loop
            counter = (self.key, self.drawn)
            self.drawn += self.n
        elif kind == "uniform" and self._draw is not None:
            draw = self._draw
        elif kind == "none":
            self._noise.fill(0.0)
        elif self.counted:  # gaussian: Box-Muller pairs of the counter stream
            counter_normals_into(self.key, self.drawn, self._noise, self.use_numba)
            self.drawn += 2 * ((self.n + 1) // 2)
        else:
            draw_noise(self.rng, kind, 1.0, out=self._noise)
        scale = 0.0 if kind == "none" else math.sqrt(self.R)
        # (11), (12) accumulated in log space, and the sums of (13)-(14): fused passes
        sums = update_in_place(self._p[0], self._p[1], float(x_robot[0]), float(x_robot[1]), self._noise,
                               float(reading), m.offset, m._half_slope, m._min_d2, self.R,
                               self.log_w, self.weights, self._tmp, self.use_numba, scale, draw, counter)
        if sums is None or not (sums[0] > 0.0 and math.isfinite(sums[0])):
            self._reinitialise()
            return True
        total, sq, ex, ey, er = sums
        self.weights *= 1.0 / total  # (13)
        self.updates += 1
        if total * total / sq < self.cfg.resample_threshold * self.n:  # ESS = S^2 / sum w^2
            self._resample_and_roughen()
            self.estimate = self._p.mean(axis=1)  # (14)
            self.spread = cloud_spread(self._p, self.estimate)
        else:
            self.estimate = np.array([ex / total, ey / total])  # (14) in expectation
            self.spread = spread_from_sums(total, ex, ey, er)
        return True

    def _resample_and_roughen(self) -> None:
        if self.cfg.resampler == "systematic":  # indexes and gather in one compiled pass
            ext = resample_systematic(self.weights, self.rng, self._p, self._p_next, self.use_numba)
        else:
            idx = self._resample(self.weights, self.rng)
            ext = gather(self._p, idx, self._p_next, self.use_numba)  # the resampled cloud
        self._p, self._p_next = self._p_next, self._p
        self.log_w.fill(0.0)
        self.weights.fill(1.0 / self.n)
        self.resamples += 1
        if self.cfg.roughening > 0 or self.cfg.min_jitter > 0:
            sigma = np.maximum(self._rough * np.asarray(ext), self.cfg.min_jitter)
            if self.counted:  # Box-Muller pair m is particle m's (x, y) jitter
                counter_normals_into(self.key, self.drawn, self._z, self.use_numba)
                self.drawn += 2 * self.n
                z = self._z
            else:
                z = self.rng.standard_normal(out=self._z)  # (N, 2): the draws' order of earlier versions
            jitter(self._p, z, sigma, self.lo, self.hi, self.use_numba)

    def reseed(self, center, sd: float) -> None:
        """Partial re-initialisation: every 1/``reseed_fraction``-th particle is drawn again from a
        gaussian of ``sd`` per axis about ``center`` (the team's estimate, when the team's fusion
        has left this filter's estimate out), kept in the arena; then equal weights, so the
        particles that stay count as a sample of what the filter believed."""
        idx = reseed_indexes(self.n, self.cfg.reseed_fraction)
        m = len(range(*idx.indices(self.n)))
        z = self.rng.standard_normal(size=(m, 2))
        self._p[:, idx] = np.clip(np.asarray(center, float) + z * sd, self.lo, self.hi).T
        self.log_w.fill(0.0)
        self.weights.fill(1.0 / self.n)
        self.estimate = self._p.mean(axis=1)
        self.spread = cloud_spread(self._p, self.estimate)
        self.reseeds += 1

    def _reinitialise(self) -> None:
        """The weights degenerated (all zero, NaN): start again from the uniform prior."""
        self.reinitialisations += 1
        self.reset()

def paper_update(particles: np.ndarray, x_robot, reading: float, model: SignalModel, R: float,
                 rng: np.random.Generator, noise: str = "uniform"):
    """Eqs. (11)-(14) exactly as printed: returns (resampled particles, p_s, normalised w).

    Every step draws fresh weights from this reading alone and resamples (systematic).
    """
    d = particles - np.asarray(x_robot, float)
    o_m = model.mean_from_d2(np.sum(d * d, axis=1)) + draw_noise(rng, noise, R, len(particles))  # (11)
    w = np.exp(-((reading - o_m) ** 2) / (2 * R)) / math.sqrt(2 * math.pi * R)  # (12)
    w_norm = w / w.sum()  # (13)
    idx = RESAMPLERS["systematic"](w_norm, rng)
    resampled = particles[idx]
    return resampled, resampled.sum(axis=0) / len(particles), w_norm  # (14)
