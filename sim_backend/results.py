"""What one seeded run of a scenario produced, whichever simulator ran it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class RunResult:
    """What one seeded run produced: the paper's metrics and the recorded trajectories."""

    seed: int
    ids: list[int]
    fre: list[float]  #: (36), %, per robot
    le: list[float]  #: (37) at the end of the run, m, per robot
    events: list[int]
    samples: list[int]
    wall_s: float
    t: np.ndarray = field(repr=False)  #: (K,) recorded times
    body: np.ndarray = field(repr=False)  #: (n, K, 3) centre x, y, theta
    hand: np.ndarray = field(repr=False)  #: (n, K, 2)
    fused: np.ndarray = field(repr=False)  #: (n, K, 2) p'_s
    leader: np.ndarray = field(repr=False)  #: (n, K, 2) NaN where the robot hosts none
    le_t: np.ndarray = field(repr=False)  #: (n, K) LE_i(t)
    counters: dict = field(default_factory=dict)

    def start_distance(self, source) -> np.ndarray:
        return np.linalg.norm(self.hand[:, 0, :] - np.asarray(source), axis=1)

    def end_distance(self, source) -> np.ndarray:
        return np.linalg.norm(self.hand[:, -1, :] - np.asarray(source), axis=1)
