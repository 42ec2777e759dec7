"""Fusion of the neighbours' source estimates, eq. (15).

    p'_s(i, t) = sum_j a_ij p_s(j, t) / sum_j a_ij

With a_ii = 0 the robot's own estimate would drop out; we include it (a_ii = 1) by default
(``fusion.include_self``), the natural reading (docs/design.md section 4).
"""

from __future__ import annotations

import numpy as np


def fuse(estimates, adjacency_row) -> np.ndarray:
    """Eq. (15) for one robot: the a_ij-weighted mean of the rows of ``estimates``.

    ``estimates`` is (n, 2), ``adjacency_row`` the n weights a_ij (a_ii as chosen by the
    caller). With no neighbour at all the result is NaN; callers include the robot itself.
    The sums run in row order, one term after the other (so with weights 0 and 1 the result
    equals the batch world's kernel bit for bit, which adds the same terms the same way).
    """
    sx = sy = total = 0.0
    for a, (px, py) in zip(adjacency_row, estimates):
        if a:
            sx += a * px
            sy += a * py
            total += a
    if total <= 0:
        return np.full(2, np.nan)
    return np.array([sx / total, sy / total])


def fuse_robot(own, heard, include_self: bool = True) -> np.ndarray:
    """Eq. (15) as a robot runs it: its own estimate ``own`` (a_ii = 1 with ``include_self``,
    and always when it hears nobody) and the estimates of the robots it ``heard`` (a_ij = 1)."""
    heard = list(heard)
    weights = [1.0 if include_self or not heard else 0.0] + [1.0] * len(heard)
    return fuse([tuple(own)] + [tuple(e) for e in heard], weights)


def fuse_all(estimates: np.ndarray, adjacency: np.ndarray, include_self: bool = True) -> np.ndarray:
    """Eq. (15) for every robot at once: (n, 2) estimates, (n, n) adjacency."""
    a = np.array(adjacency, float)
    if include_self:
        np.fill_diagonal(a, 1.0)
    return a @ np.asarray(estimates, float) / a.sum(axis=1, keepdims=True)
