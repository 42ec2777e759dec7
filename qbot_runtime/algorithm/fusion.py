"""Fusion of the neighbours' source estimates, eq. (15).

    p'_s(i, t) = sum_j a_ij p_s(j, t) / sum_j a_ij

With a_ii = 0 the robot's own estimate would drop out; we include it (a_ii = 1) by default
(``fusion.include_self``), the natural reading (DESIGN.md section 4).
"""

from __future__ import annotations

import numpy as np


def fuse(estimates: np.ndarray, adjacency_row: np.ndarray) -> np.ndarray:
    """Eq. (15) for one robot: the a_ij-weighted mean of the rows of ``estimates``.

    ``estimates`` is (n, 2), ``adjacency_row`` the n weights a_ij (a_ii as chosen by the
    caller). With no neighbour at all the result is NaN; callers include the robot itself.
    """
    a = np.asarray(adjacency_row, float)
    total = a.sum()
    if total <= 0:
        return np.full(2, np.nan)
    return a @ np.asarray(estimates, float) / total


def fuse_all(estimates: np.ndarray, adjacency: np.ndarray, include_self: bool = True) -> np.ndarray:
    """Eq. (15) for every robot at once: (n, 2) estimates, (n, n) adjacency."""
    a = np.array(adjacency, float)
    if include_self:
        np.fill_diagonal(a, 1.0)
    return a @ np.asarray(estimates, float) / a.sum(axis=1, keepdims=True)
