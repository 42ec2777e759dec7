"""Fusion of the neighbours' source estimates, eq. (15).

    p'_s(i, t) = sum_j a_ij p_s(j, t) / sum_j a_ij

With a_ii = 0 the robot's own estimate would drop out; we include it (a_ii = 1) by default
(``fusion.include_self``), the natural reading (docs/design.md section 4).

With equal weights one filter that has gone wrong moves every robot's fused estimate by a
third of its error (three robots), which is why the three LE_i of a run used to be one
number. ``fusion.weights: spread`` (the default) weighs each estimate by what its filter
knows: w_j = 1 / max(s_j, s_min)^2, s_j the spread of robot j's cloud (root of the trace of
its covariance, sent in the packet), the inverse-variance weighting of independent estimates
(the fusion step of a distributed Kalman or information filter; Bar-Shalom, Li, Kirubarajan,
"Estimation with Applications to Tracking and Navigation", 2001, section 11.3's convex
combination with scalar variances). The floor s_min keeps a collapsed cloud (spread of a few
mm) from outweighing every other, and ``fusion.gate`` leaves out an estimate that the others
contradict (:func:`fuse_by_spread`): a cloud that collapsed where the source is not is both
narrow and far from the others. When the robot's own estimate is the one left out for
``particle_filter.reseed_after`` readings in a row, RobotCore re-seeds part of its cloud
around the team's estimate (:meth:`ParticleFilter.reseed`). An estimate whose spread was not
sent (a sender of the first dialect) makes the robot fall back to equal weights.
"""

from __future__ import annotations

import math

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


def _active_sums(px, py, w, active):
    """sum w, sum w x, sum w y over the active rows, in row order (the batch world's order)."""
    tw = sx = sy = 0.0
    for j in range(len(w)):
        if active[j]:
            tw += w[j]
            sx += w[j] * px[j]
            sy += w[j] * py[j]
    return tw, sx, sy


def fuse_by_spread(own, own_spread, heard, include_self: bool = True, min_spread: float = 0.05,
                   gate: float = 0.0):
    """(15) with inverse-variance weights and outlier rejection: (p'_s, its spread, own left out).

    ``heard`` holds (estimate, spread) pairs of the linked robots, in the order the batch
    world adds them (by sender id). Each row j weighs w_j = 1 / max(s_j, min_spread)^2.
    With ``gate`` > 0 and at least three rows, the row farthest from the fusion of the others,
    |p_j - q_j|^2 > gate^2 (1 / w_j + 1 / W_others), is left out, and again while one is
    (chi-square gating of each estimate against the others, worst first; one wrong filter
    cannot pull the others' fusion far, so it stands out most). A spread of None anywhere
    gives (15) with equal weights and the own spread.
    """
    heard = list(heard)
    with_own = include_self or not heard
    rows = ([(tuple(own), own_spread)] if with_own else []) + [(tuple(e), s) for e, s in heard]
    if any(s is None for _, s in rows):
        return fuse([e for e, _ in rows], [1.0] * len(rows)), own_spread, False
    px, py, w = [], [], []
    for (x, y), s in rows:
        v = s if s > min_spread else min_spread
        px.append(x)
        py.append(y)
        w.append(1.0 / (v * v))
    active = [True] * len(rows)
    left = len(rows)
    g2 = gate * gate
    while gate > 0.0 and left >= 3:
        tw, sx, sy = _active_sums(px, py, w, active)
        worst, worst_r = -1, 1.0
        for j in range(len(rows)):
            if active[j]:
                wo = tw - w[j]
                dx = px[j] - (sx - w[j] * px[j]) / wo
                dy = py[j] - (sy - w[j] * py[j]) / wo
                r = (dx * dx + dy * dy) / (g2 * (1.0 / w[j] + 1.0 / wo))
                if r > worst_r:
                    worst, worst_r = j, r
        if worst < 0:
            break
        active[worst] = False
        left -= 1
    tw, sx, sy = _active_sums(px, py, w, active)
    return np.array([sx / tw, sy / tw]), 1.0 / math.sqrt(tw), bool(with_own and not active[0])
