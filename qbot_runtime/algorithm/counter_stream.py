"""The counter-based draws of ``particle_filter.draws: counter``, as numpy computes them.

Draw i of a stream seeded ``key`` (both uint64) is SplitMix64's output i for that seed
(Steele, Lea and Flood 2014, the generator of java.util.SplittableRandom)::

    z = key + (i + 1) gamma                       gamma = 0x9E3779B97F4A7C15
    z = (z ^ (z >> 30)) 0xBF58476D1CE4E5B9
    z = (z ^ (z >> 27)) 0x94D049BB133111EB
    z = z ^ (z >> 31)                             (uint64 arithmetic, wrapping)
    u = (z >> 11) 2^-53                           on [0, 1), as numpy makes a double

A draw is a pure function of its index, so a loop of draws has no chain from one to the next:
it vectorises, and it runs inside the particle filter's weighing loop
(:func:`qbot_runtime.algorithm.vmath.counter_double`). Gaussians are Box-Muller pairs: pair p
of a block starting at draw s takes u1 = draw s + 2p and u2 = draw s + 2p + 1, and gives
r cos(2 pi u2), r sin(2 pi u2) with r = sqrt(-2 log(1 - u1)).

This module is the reference (plain numpy, used where numba is not installed and by the
tests); the compiled forms compute the same draws bit for bit and the gaussians within a
few ulp (their log, cos and sin are :mod:`qbot_runtime.algorithm.vmath`'s).
"""

from __future__ import annotations

import math

import numpy as np

COUNTER_GAMMA = np.uint64(0x9E3779B97F4A7C15)
MIX1 = np.uint64(0xBF58476D1CE4E5B9)
MIX2 = np.uint64(0x94D049BB133111EB)


def new_key(rng: np.random.Generator) -> int:
    """A stream's seed: one uint64 from the filter's generator."""
    return int(rng.integers(0, 2 ** 64, dtype=np.uint64))


def counter_doubles_numpy(key: int, start: int, n: int) -> np.ndarray:
    """Draws start .. start + n - 1 of the stream ``key``, in numpy (the reference of
    :func:`qbot_runtime.algorithm.vmath.counter_double`)."""
    with np.errstate(over="ignore"):
        i = np.arange(n, dtype=np.uint64) + np.uint64(start + 1)
        z = np.uint64(key) + i * COUNTER_GAMMA
        z = (z ^ (z >> np.uint64(30))) * MIX1
        z = (z ^ (z >> np.uint64(27))) * MIX2
        z ^= z >> np.uint64(31)
    return (z >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def counter_normals_numpy(key: int, start: int, n: int) -> np.ndarray:
    """n gaussians from draw ``start`` (:func:`qbot_runtime.algorithm.vmath.counter_normals` in
    numpy, with numpy's log, cos and sin: within a few ulp of it)."""
    pairs = (n + 1) // 2
    d = counter_doubles_numpy(key, start, 2 * pairs)
    r = np.sqrt(-2.0 * np.log(1.0 - d[0::2]))
    t = 2.0 * math.pi * d[1::2]
    out = np.empty(2 * pairs)
    out[0::2] = r * np.cos(t)
    out[1::2] = r * np.sin(t)
    return out[:n]
