"""Particle resamplers as pure functions ``(weights, rng) -> indexes``.

Written here rather than taken from ``filterpy.monte_carlo`` for two reasons (docs/design.md
section 4): filterpy draws from numpy's global random state, and its systematic and
stratified resamplers search a cumulative sum that can round to slightly below 1, so a
position near 1 can index one past the end. Here every draw comes from the generator
passed in and the indexes are clipped to ``N - 1``.

References
----------
Douc, Cappe, Moulines, "Comparison of resampling schemes for particle filtering", 2005.
"""

from __future__ import annotations

import numpy as np

try:  # pragma: no cover - whichever is installed runs
    import numba

    @numba.njit(cache=True, nogil=True)
    def _merge(cumulative, positions, out):
        """out[k] = first j with cumulative[j] > positions[k] (or N - 1); positions sorted."""
        n = cumulative.shape[0]
        j = 0
        for k in range(positions.shape[0]):
            p = positions[k]
            while j < n - 1 and cumulative[j] <= p:
                j += 1
            out[k] = j
except ImportError:  # pragma: no cover
    _merge = None


def _search(weights: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Indexes for sorted ``positions`` in [0, 1): searchsorted(side='right') on the cumsum.

    positions lie in [0, 1); a cumulative sum that rounds to 1 - eps would let the largest
    positions run past the end: they are scaled by the actual total and the indexes clipped.
    With numba the search is one linear merge (positions are sorted), ~20x faster than
    ``np.searchsorted`` at N = 10 000, with the same result.
    """
    cumulative = np.cumsum(weights)
    scaled = positions * cumulative[-1]
    if _merge is not None:
        idx = np.empty(len(positions), np.int64)
        _merge(cumulative, scaled, idx)
        return idx
    idx = np.searchsorted(cumulative, scaled, side="right")
    np.minimum(idx, len(weights) - 1, out=idx)
    return idx


def systematic(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One uniform offset u, positions (u + k) / N for k = 0..N-1."""
    n = len(weights)
    positions = (rng.random() + np.arange(n)) / n
    return _search(weights, positions)


def stratified(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One uniform draw inside each of the N strata [k/N, (k+1)/N)."""
    n = len(weights)
    positions = (rng.random(n) + np.arange(n)) / n
    return _search(weights, positions)


def multinomial(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """N independent draws from the categorical distribution of the weights."""
    positions = np.sort(rng.random(len(weights)))
    return _search(weights, positions)


RESAMPLERS = {"systematic": systematic, "stratified": stratified, "multinomial": multinomial}


def effective_sample_size(weights: np.ndarray) -> float:
    """ESS = 1 / sum(w_m^2) for normalised weights."""
    return 1.0 / float(np.dot(weights, weights))
