"""Clocks behind the :class:`~qbot_runtime.ports.Clock` port: the wall clock and a fake one.

:class:`MonotonicClock`
    ``time.monotonic()``; :meth:`~MonotonicClock.sleep_until` sleeps with ``time.sleep`` and,
    if ``spin > 0``, busy-waits the last ``spin`` seconds before the deadline.

    The default is a plain sleep (``spin = 0``). On Linux ``time.sleep`` wakes about
    50-100 us late (the kernel's timer slack plus scheduling), which is 5-10 % of a 1 ms
    period, but :class:`~qbot_runtime.runtime.loop.FixedRateLoop` schedules absolute deadlines, so a
    late wake-up only eats into that tick's budget and never accumulates as drift. Spinning
    makes the wake-up exact to a few microseconds at the cost of burning a core for ``spin``
    seconds of every period, which on a 2-core robot computer starves the driver threads;
    turn it on (``spin=2e-4`` is plenty) only on a machine with a core to spare.

:class:`FakeClock`
    Time that moves only when told: :meth:`~FakeClock.set`, :meth:`~FakeClock.advance`, and
    :meth:`~FakeClock.sleep_until`, which jumps to the deadline at once. For tests and
    replay; a test scripts how long a tick "takes" by advancing the clock inside the tick.
    Reading and moving it is thread-safe (a watchdog thread may read it).
"""

from __future__ import annotations

import threading
import time

from qbot_runtime.ports import Clock


class MonotonicClock(Clock):
    """The process's monotonic clock.

    Parameters
    ----------
    spin
        seconds before a deadline at which :meth:`sleep_until` stops sleeping and
        busy-waits; 0 (the default) never spins.
    """

    def __init__(self, spin: float = 0.0):
        if not spin >= 0.0:
            raise ValueError(f"spin must be >= 0, got {spin!r}")
        self.spin = float(spin)

    def now(self) -> float:
        """Seconds of ``time.monotonic()``."""
        return time.monotonic()

    def sleep_until(self, deadline: float) -> None:
        """Return at or after ``deadline``; at once if it has passed."""
        remaining = deadline - time.monotonic()
        if remaining - self.spin > 0.0:
            time.sleep(remaining - self.spin)
        # time.sleep may return marginally early on some platforms: finish by polling.
        while time.monotonic() < deadline:
            pass


class FakeClock(Clock):
    """A clock that moves only when told to.

    Parameters
    ----------
    start
        the initial time, s.
    """

    def __init__(self, start: float = 0.0):
        self._t = float(start)
        self._lock = threading.Lock()
        self.sleeps = 0  #: calls of :meth:`sleep_until` that had to move the clock

    def now(self) -> float:
        """The current fake time."""
        with self._lock:
            return self._t

    def set(self, t: float) -> None:
        """Set the time; a monotonic clock never goes back, so an earlier ``t`` is refused.

        Raises
        ------
        ValueError
            if ``t`` is earlier than the current time or not finite.
        """
        t = float(t)
        with self._lock:
            if not (t >= self._t and t != float("inf")):
                raise ValueError(f"a monotonic clock cannot move from {self._t!r} to {t!r}")
            self._t = t

    def advance(self, dt: float) -> float:
        """Move the time forward by ``dt >= 0`` seconds; returns the new time."""
        if not dt >= 0.0:
            raise ValueError(f"dt must be >= 0, got {dt!r}")
        with self._lock:
            self._t += float(dt)
            return self._t

    def sleep_until(self, deadline: float) -> None:
        """Jump to ``deadline`` at once (no-op if it has passed)."""
        with self._lock:
            if deadline > self._t:
                self._t = float(deadline)
                self.sleeps += 1
