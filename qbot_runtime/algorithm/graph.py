"""Communication graph: adjacency, the Laplacian of (9) and M = L + diag(a_10..a_n0).

Robots i and j are neighbours (a_ij = a_ji = 1) while their distance is below the
communication range (Table 1: 5 m), so the graph changes as the team moves. a_i0 = 1 for
the robots that host the virtual leader.
"""

from __future__ import annotations

import numpy as np


def adjacency_by_range(positions: np.ndarray, comm_range: float) -> np.ndarray:
    """a_ij = 1 if 0 < ||x_i - x_j|| < range (no self loops), as an (n, n) float array."""
    p = np.asarray(positions, float)
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    a = (d < comm_range).astype(float)
    np.fill_diagonal(a, 0.0)
    return a


def laplacian(adjacency: np.ndarray) -> np.ndarray:
    """Eq. (9): l_ii = sum_{j != i} a_ij, l_ij = -a_ij."""
    a = np.array(adjacency, float)
    np.fill_diagonal(a, 0.0)
    return np.diag(a.sum(axis=1)) - a


def leader_matrix(adjacency: np.ndarray, leader_links) -> np.ndarray:
    """M = L_Gn + diag{a_10, ..., a_n0} (after (17))."""
    return laplacian(adjacency) + np.diag(np.asarray(leader_links, float))


def spectral_norm(m: np.ndarray) -> float:
    """||M||, the induced 2-norm (largest singular value)."""
    return float(np.linalg.norm(m, 2)) if m.size else 0.0
