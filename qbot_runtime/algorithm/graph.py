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
    """||M||, the induced 2-norm (largest singular value).

    M of (17) on an undirected graph is symmetric (positive semi-definite, L + diag(a_i0)),
    and the 2-norm of a symmetric matrix is its largest eigenvalue in magnitude: LAPACK's
    symmetric eigensolver gives it in about half the time of the singular value
    decomposition (30 against 60 us for 26 robots, 86 against 142 us for 40), which counts
    in a large team whose robots' views change every few ticks. Any other matrix takes the
    SVD.
    """
    m = np.asarray(m, float)
    if not m.size:
        return 0.0
    if m.ndim == 2 and m.shape[0] == m.shape[1] and np.array_equal(m, m.T):
        w = np.linalg.eigvalsh(m)
        return float(max(-w[0], w[-1]))
    return float(np.linalg.norm(m, 2))


def components(adjacency: np.ndarray) -> list[list[int]]:
    """The connected components of an undirected graph, as lists of node indices (sorted,
    the components in the order of their smallest node)."""
    n = len(adjacency)
    seen = [False] * n
    out = []
    for s in range(n):
        if seen[s]:
            continue
        seen[s], stack, comp = True, [s], []
        while stack:
            i = stack.pop()
            comp.append(i)
            for j in np.flatnonzero(adjacency[i]):
                if not seen[j]:
                    seen[j] = True
                    stack.append(int(j))
        out.append(sorted(comp))
    return out


def start_components(scenario) -> list[list[int]]:
    """Which robots of a scenario can hear each other at the start (radio range on the
    starting hand positions): one list of robot ids per connected group. More than one group
    is a team that starts disconnected: each group localises alone until they meet."""
    ids = [r.id for r in scenario.robots]
    pos = np.array([r.position for r in scenario.robots], float)
    return [[ids[i] for i in comp] for comp in components(adjacency_by_range(pos, scenario.radio.range))]


class RecentCache:
    """A cache of bounded size for values that are pure functions of their ``bytes`` keys
    (||M|| by the pattern of a view of the graph): a run of a large team meets thousands of new
    patterns a second, a robot in the field keeps its process for hours.

    Two generations: a key found in the old one moves to the new one; once the new one's keys
    hold half of ``budget`` bytes (a key counts its length and :data:`ENTRY_BYTES`), the old one
    is dropped and the new one becomes the old. What was used lately stays; the keys held count
    at most ``budget`` bytes and one entry. Which keys stay never changes a value, only how
    often it is computed.
    """

    ENTRY_BYTES = 100  #: a dict slot, the key's and the value's object headers, roughly

    def __init__(self, budget: int):
        if budget < 1:
            raise ValueError(f"budget must be >= 1 byte, got {budget!r}")
        self._half = max(1, budget // 2)
        self._new: dict[bytes, object] = {}
        self._old: dict[bytes, object] = {}
        self._bytes = 0

    def get(self, key: bytes):
        """The value of ``key``, or None."""
        value = self._new.get(key)
        if value is None:
            value = self._old.pop(key, None)
            if value is not None:
                self.put(key, value)
        return value

    def put(self, key: bytes, value) -> None:
        self._new[key] = value
        self._bytes += len(key) + self.ENTRY_BYTES
        if self._bytes >= self._half:
            self._old, self._new, self._bytes = self._new, {}, 0

    def held_bytes(self) -> int:
        """What the keys held now count, by the rule above."""
        return sum(len(k) + self.ENTRY_BYTES for d in (self._new, self._old) for k in d)

    def __len__(self) -> int:
        return len(self._new) + len(self._old)
