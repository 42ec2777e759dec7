"""What one seeded run of a scenario produced, whichever simulator ran it, and how it is recorded."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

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
    event_t: list = field(default_factory=list, repr=False)  #: per robot, the times of its events (s)

    def start_distance(self, source) -> np.ndarray:
        return np.linalg.norm(self.hand[:, 0, :] - np.asarray(source), axis=1)

    def end_distance(self, source) -> np.ndarray:
        return np.linalg.norm(self.hand[:, -1, :] - np.asarray(source), axis=1)


def record_run(sc, n: int, step: Callable[[], None], sample: Callable[[bool], tuple],
               progress: Callable[[float], None] | None = None) -> dict:
    """Step a simulator through the scenario's duration, recording every ``sim.record_every``.

    ``step()`` advances every robot by one tick; ``sample(stepped)`` returns the state now as
    ``(body (n, 3) x y theta, hand (n, 2), fused (n, 2), leader (n, 2) NaN where none)``,
    ``fused`` and ``leader`` None before the first tick (``stepped`` False). The last sample
    is taken at the end of the run without another step. Returns the :class:`RunResult`
    fields ``t, body, hand, fused, leader, le_t`` and ``wall_s``.
    """
    steps = sc.steps
    stride = max(1, int(round(sc.sim.record_every / sc.sim.dt)))
    rows = steps // stride + 1
    rec_t = np.full(rows, np.nan)
    body = np.full((n, rows, 3), np.nan)
    hand = np.full((n, rows, 2), np.nan)
    fused = np.full((n, rows, 2), np.nan)
    leader = np.full((n, rows, 2), np.nan)
    wall0 = time.perf_counter()
    row, stepped = 0, False
    report_every = max(1, steps // 100)
    for k in range(steps + 1):
        if k < steps:
            step()
            stepped = True
        if k % stride == 0 or k == steps:
            row = min(row, rows - 1)
            rec_t[row] = k * sc.sim.dt
            b, h, f, lead = sample(stepped)
            body[:, row], hand[:, row] = b, h
            if f is not None:
                fused[:, row] = f
            if lead is not None:
                leader[:, row] = lead
            row += 1
        if progress is not None and k % report_every == 0:
            progress(k / steps)
    keep = ~np.isnan(rec_t)
    fused = fused[:, keep]
    return {"t": rec_t[keep], "body": body[:, keep], "hand": hand[:, keep], "fused": fused,
            "leader": leader[:, keep], "le_t": np.linalg.norm(fused - np.asarray(sc.source, float), axis=2),
            "wall_s": time.perf_counter() - wall0}
