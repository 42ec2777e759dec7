"""Signal field models f(x, r) of eqs. (33), (34) and (38).

    f(x, r) = 10 log(0.001) - 1.96 log(||x - r||) + sqrt(R) rand        (33), (34)
    f(x, r) = 10 log(0.001) - 1.96 log(||x - r||)                       (38)

The deterministic part is :meth:`SignalModel.mean`; the noise term is drawn by
:meth:`SignalModel.noise` from a generator passed in. "log" is natural by default (the
paper's simulations are MATLAB, whose ``log`` is natural); ``log_base: '10'`` gives the
decibel reading. Distances below ``min_distance`` are clamped so the field stays finite at
the source.
"""

from __future__ import annotations

import math

import numpy as np

from qbot_runtime.config.scenario import FieldSection


class SignalModel:
    """Log-distance field with an additive noise term.

    Parameters
    ----------
    ref_power, ref_gain, path_coeff
        f = ref_gain log(ref_power) - path_coeff log(d).
    log_base
        ``"e"`` or ``"10"``.
    noise_variance
        R of the noise term sqrt(R) x rand.
    noise
        ``"uniform"`` (rand on [0, 1], the paper), ``"gaussian"`` (zero mean, unit
        variance) or ``"none"``.
    min_distance
        lower clamp of ||x - r||.
    """

    def __init__(self, ref_power=0.001, ref_gain=10.0, path_coeff=1.96, log_base="e",
                 noise_variance=0.0, noise="uniform", min_distance=0.01):
        self.log_scale = 1.0 if log_base == "e" else 1.0 / math.log(10.0)
        self.offset = ref_gain * math.log(ref_power) * self.log_scale
        self.path_coeff = path_coeff
        self.noise_variance = noise_variance
        self.noise_kind = noise if noise_variance > 0 else "none"
        self.min_distance = min_distance
        # log(d) = 0.5 log(d^2): work on squared distances, no square roots.
        self._half_slope = 0.5 * path_coeff * self.log_scale
        self._min_d2 = min_distance * min_distance

    @classmethod
    def from_config(cls, cfg: FieldSection) -> "SignalModel":
        return cls(cfg.ref_power, cfg.ref_gain, cfg.path_coeff, cfg.log_base,
                   cfg.noise_variance, cfg.noise, cfg.min_distance)

    def mean_from_d2(self, d2):
        """f without noise, from the squared distance ||x - r||^2 (array or float)."""
        return self.offset - self._half_slope * np.log(np.maximum(d2, self._min_d2))

    def mean(self, x, r):
        """f(x, r) without noise; ``x`` and ``r`` broadcast over leading axes, last axis 2."""
        d = np.asarray(x, float) - np.asarray(r, float)
        return self.mean_from_d2(np.einsum("...i,...i->...", d, d))

    def noise(self, rng: np.random.Generator, size=None):
        """sqrt(R) x rand, drawn from ``rng``."""
        return draw_noise(rng, self.noise_kind, self.noise_variance, size)

    def sample(self, x, r, rng: np.random.Generator):
        """A noisy reading o_r = f(x, r) + sqrt(R) rand, eq. (10) with (33)/(34)."""
        m = self.mean(x, r)
        return m + self.noise(rng, np.shape(m) or None)


def draw_noise(rng: np.random.Generator, kind: str, variance: float, size=None, out=None):
    """sqrt(variance) x rand with rand uniform on [0, 1], standard gaussian, or zero.

    With ``out`` given (a float64 array) the draw is written in place and returned.
    """
    if kind == "none" or variance == 0:
        if out is not None:
            out.fill(0.0)
            return out
        return np.zeros(size) if size is not None else 0.0
    scale = math.sqrt(variance)
    if kind == "uniform":
        v = rng.random(size, out=out) if out is not None else rng.random(size)
    elif kind == "gaussian":
        v = rng.standard_normal(size, out=out) if out is not None else rng.standard_normal(size)
    else:
        raise ValueError(f"unknown noise kind {kind!r}")
    if out is not None:
        out *= scale
        return out
    return v * scale
