"""A simulated world that runs against the wall clock, for the device emulators.

The in-process :class:`~sim_backend.inprocess.world.World` steps robots and physics together in lock
step. Here the robots are other processes (or drivers in tests) that talk to emulated
devices, so the physics runs on its own: a daemon thread integrates every body of the
scenario at ``physics_rate`` with absolute deadlines (no drift). The bodies are
speed-controlled, like the real Create and Kobuki bases: the base emulators set wheel-speed
set-points and the body tracks them with a bounded acceleration.

The emulators read the truth through the small accessors here (:meth:`pose`,
:meth:`hand`, :meth:`reading`), so none of them knows about the others.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import Callable

import numpy as np

from qbot_runtime.config.scenario import Scenario
from qbot_runtime.algorithm.signal_model import SignalModel

from sim_backend.dynamics import QbotBody


class LaggingWheels:
    """Two wheels that obey their speed set-points ``delay`` seconds late, in wall time.

    A stand-in for a base's motor controller in the base emulators' tests: ``set`` is what
    the emulator obeys, ``get`` what the wheels do (``gain`` times the set-point in force
    ``delay`` s ago; a gain below 1 is a loaded wheel that never reaches its set-point).
    Every set-point is kept with its time (:attr:`history`), and :meth:`travel` integrates
    each wheel's speed exactly (the speeds are piecewise constant), so a test can measure
    how far the wheels rolled after any instant.
    """

    def __init__(self, delay: float = 0.05, clock: Callable[[], float] = time.monotonic, gain: float = 1.0):
        self.delay, self.clock, self.gain = float(delay), clock, float(gain)
        self._lock = threading.Lock()
        self.history: list[tuple[float, float, float]] = [(-math.inf, 0.0, 0.0)]  #: (t, left, right)

    def set(self, left: float, right: float) -> None:
        with self._lock:
            self.history.append((self.clock(), float(left), float(right)))

    def _wheels(self, left: float, right: float) -> tuple[float, float]:
        return self.gain * left, self.gain * right

    def commanded(self) -> tuple[float, float]:
        """The newest set-point obeyed by the emulator."""
        with self._lock:
            return self.history[-1][1:]

    def get(self) -> tuple[float, float]:
        """The wheels' speeds now: the set-point in force ``delay`` s ago."""
        return self.at(self.clock())

    def at(self, t: float) -> tuple[float, float]:
        with self._lock:
            cut = t - self.delay
            for when, left, right in reversed(self.history):
                if when <= cut:
                    return self._wheels(left, right)
        return 0.0, 0.0

    def travel(self, t0: float, t1: float | None = None) -> tuple[float, float]:
        """Distance each wheel rolled (signed, m) between ``t0`` and ``t1`` (now)."""
        t1 = self.clock() if t1 is None else t1
        with self._lock:
            points = [(when + self.delay, left, right) for when, left, right in self.history]
        s_l = s_r = 0.0
        for (start, left, right), nxt in zip(points, points[1:] + [(math.inf, 0.0, 0.0)]):
            a, b = max(start, t0), min(nxt[0], t1)
            if b > a:
                s_l += self.gain * left * (b - a)
                s_r += self.gain * right * (b - a)
        return s_l, s_r


class RealtimeWorld:
    """Every body of a scenario, integrated against the wall clock.

    Parameters
    ----------
    wheel_accel : float
        m/s^2, how fast a base's wheels track their set-points (default: the body's 1.5).
    wheel_delay : float
        s, a set-point takes effect this late (a base's command latency and motor lag).
    trace : float
        s of each body's pose kept in :meth:`trace` (time.monotonic stamps).
    """

    def __init__(self, scenario: Scenario, seed: int | np.random.SeedSequence = 0, physics_rate: float = 500.0,
                 *, wheel_accel: float | None = None, wheel_delay: float = 0.0, trace: float = 60.0):
        self.sc = scenario
        self.dt = 1.0 / physics_rate
        self.wheel_delay = float(wheel_delay)
        self.bodies: dict[int, QbotBody] = {}
        self._pending: dict[int, deque] = {}
        self._trace: dict[int, deque] = {}
        self._commands: dict[int, deque] = {}
        for r in scenario.robots:
            body = QbotBody.from_hand(r.position, r.velocity, r.heading, scenario.robot_model)
            body.set_wheel_targets(0.0, 0.0)  # a real base stands still until commanded
            body.nu = body.omega = 0.0
            if wheel_accel is not None:
                body.wheel_accel_max = float(wheel_accel)
            self.bodies[r.id] = body
            self._pending[r.id] = deque()
            self._trace[r.id] = deque(maxlen=max(1, int(trace * physics_rate)))
            self._commands[r.id] = deque(maxlen=100_000)
        self.model = SignalModel.from_config(scenario.field)
        self.source = np.asarray(scenario.source, float)
        root = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        seqs = root.spawn(len(scenario.robots))
        self._rngs = {r.id: np.random.default_rng(s) for r, s in zip(scenario.robots, seqs)}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.t = 0.0
        self.steps = 0
        self.overruns = 0

    # -- accessors for the emulators (thread-safe) -------------------------------------
    def pose(self, robot_id: int) -> tuple[float, float, float]:
        with self._lock:
            b = self.bodies[robot_id]
            return b.x, b.y, b.theta

    def hand(self, robot_id: int) -> tuple[float, float]:
        with self._lock:
            return self.bodies[robot_id].hand

    def reading(self, robot_id: int) -> float:
        """A noisy signal reading at the robot's hand point, (10) with (33)/(34)."""
        hx, hy = self.hand(robot_id)
        d2 = (hx - self.source[0]) ** 2 + (hy - self.source[1]) ** 2
        return float(self.model.mean_from_d2(d2)) + float(self.model.noise(self._rngs[robot_id]))

    def set_wheel_speeds(self, robot_id: int, left: float, right: float) -> None:
        with self._lock:
            self._commands[robot_id].append((time.monotonic(), float(left), float(right)))
            if self.wheel_delay > 0:
                self._pending[robot_id].append((time.monotonic() + self.wheel_delay, left, right))
            else:
                self.bodies[robot_id].set_wheel_targets(left, right)

    def commands(self, robot_id: int) -> list[tuple[float, float, float]]:
        """Every wheel set-point the base emulator obeyed, as (time.monotonic(), left, right)."""
        with self._lock:
            return list(self._commands[robot_id])

    def trace(self, robot_id: int) -> list[tuple[float, float, float]]:
        """The body's recent poses as (time.monotonic(), x, y), oldest first."""
        with self._lock:
            return list(self._trace[robot_id])

    def travel(self, robot_id: int, t0: float, t1: float = math.inf) -> float:
        """Path length (m) of the body's centre between the monotonic times ``t0`` and ``t1``."""
        pts = [(x, y) for t, x, y in self.trace(robot_id) if t0 <= t <= t1]
        return float(sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(pts, pts[1:])))

    def teleport(self, robot_id: int, x: float, y: float) -> None:
        """Put a body somewhere else (a test's stand-in for a robot carried off or a bad pose)."""
        with self._lock:
            b = self.bodies[robot_id]
            b.x, b.y = float(x), float(y)

    def wheel_speeds(self, robot_id: int) -> tuple[float, float]:
        with self._lock:
            return self.bodies[robot_id].wheel_linear_speeds()

    # -- the physics thread ------------------------------------------------------------
    def start(self) -> "RealtimeWorld":
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="qbot-world", daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            with self._lock:
                now = time.monotonic()
                for rid, b in self.bodies.items():
                    pending = self._pending[rid]
                    while pending and pending[0][0] <= now:
                        _, left, right = pending.popleft()
                        b.set_wheel_targets(left, right)
                    b.step(self.dt)
                    self._trace[rid].append((now, b.x, b.y))
                self.steps += 1
                self.t = self.steps * self.dt
            k += 1
            delay = t0 + k * self.dt - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                self.overruns += 1

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()
