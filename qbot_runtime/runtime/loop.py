"""The fixed-rate control loop, its stage timer, the live status line, real-time knobs.

:class:`FixedRateLoop`
    Runs ``tick(k, t_k)`` at absolute deadlines ``t_k = t_0 + k / rate`` on an injected
    :class:`~qbot_runtime.ports.Clock`. A late tick does not move later deadlines (no drift).
    A tick that ends after the next deadline is an *overrun*. If it ends more than
    ``max_late`` periods behind (default 10), the missed deadlines are *skipped* (counted, not
    run) and the loop resumes at the next deadline still ahead, instead of bursting through
    the backlog; up to ``max_late`` missed ticks run back to back to catch up. ``k`` is the
    deadline's index, so a skip shows as a gap in ``k``. ``tick`` returning ``False`` (not
    merely falsy) stops the loop; an exception from it propagates out of :meth:`run`.

:class:`StageTimer`
    Per-stage durations of a tick (``sensing``, ``estimation``, ``trigger``, ``control``,
    ``io``) on ``time.perf_counter_ns``. ``begin()`` then ``mark(stage)`` after each stage, or
    ``with timer.stage(name):``. Samples go into a fixed ring per stage (``array('q')``,
    allocated once; the last ``size`` samples, 4096 by default); :meth:`StageTimer.snapshot`
    gives p50/p99 of the ring and the all-time maximum. :meth:`StageTimer.measure_overhead`
    reports the cost of one ``mark``.

:func:`status_line`
    One line for a terminal: mode, achieved rate, overruns, p99 per stage, neighbours,
    estimate. The caller prints it with ``\\r`` at a few Hz.

:func:`try_realtime`, :func:`pin_cpus`
    ``SCHED_FIFO`` and CPU affinity for the calling thread (Linux applies both per thread).
    They never raise: they return ``(ok, why)`` so the caller can print a clear warning and
    run on the default scheduler.
"""

from __future__ import annotations

import math
import os
import threading
import time
from array import array
from dataclasses import dataclass
from typing import Callable, Iterable, Mapping

import numpy as np

from qbot_runtime.ports import Clock

STAGES = ("sensing", "estimation", "trigger", "control", "io")


class _Ring:
    """The last ``size`` samples of one quantity in a preallocated array, plus all-time stats."""

    __slots__ = ("buf", "size", "pos", "count", "max", "total")

    def __init__(self, size: int, typecode: str):
        if size < 1:
            raise ValueError(f"size must be >= 1, got {size!r}")
        self.buf = array(typecode, bytes(8 * size))
        self.size = size
        self.pos = 0
        self.count = 0
        self.max = None
        self.total = 0

    def add(self, v) -> None:
        pos = self.pos
        self.buf[pos] = v
        pos += 1
        self.pos = pos if pos < self.size else 0
        self.count += 1
        self.total += v
        if self.max is None or v > self.max:
            self.max = v

    def clear(self) -> None:
        self.pos = self.count = 0
        self.max = None
        self.total = 0

    def values(self) -> np.ndarray:
        """The kept samples (a copy, in no particular order)."""
        n = min(self.count, self.size)
        return np.array(self.buf[:n], dtype=float)

    def summary(self, scale: float = 1.0) -> dict:
        v = self.values()
        if v.size == 0:
            nan = math.nan
            return {"count": 0, "mean": nan, "p50": nan, "p99": nan, "max": nan}
        p50, p99 = np.percentile(v, [50.0, 99.0])
        return {"count": self.count, "mean": self.total / self.count * scale,
                "p50": float(p50) * scale, "p99": float(p99) * scale, "max": float(self.max) * scale}


@dataclass(frozen=True)
class LoopStats:
    """What a :class:`FixedRateLoop` did. Durations in the clock's seconds."""

    rate_hz: float  #: the requested rate
    ticks: int  #: ticks run
    overruns: int  #: ticks that ended after the next deadline
    skipped: int  #: deadlines dropped because the loop was more than max_late periods behind
    elapsed: float  #: clock time since the start
    achieved_rate: float  #: ticks / elapsed
    max_lateness: float  #: the latest start of a tick after its deadline
    tick_mean: float  #: tick durations: all-time mean ...
    tick_p50: float  #: ... median of the recent ring ...
    tick_p99: float  #: ... 99th percentile of the recent ring ...
    tick_max: float  #: ... all-time maximum


class FixedRateLoop:
    """Calls ``tick(k, t_k)`` at ``t_k = t_0 + k / rate_hz``.

    Parameters
    ----------
    rate_hz
        the loop rate.
    clock
        the clock to read and sleep on (:class:`~qbot_runtime.clocks.FakeClock` in tests).
    tick
        ``tick(k, t_k)`` with the deadline's index and its scheduled time; return ``False``
        to stop the loop.
    max_late
        how many missed deadlines are caught up back to back; beyond that they are skipped.
    history
        how many recent tick durations the percentiles are computed from.
    """

    def __init__(self, rate_hz: float, clock: Clock, tick: Callable[[int, float], bool | None],
                 max_late: int = 10, history: int = 4096):
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        if max_late < 0:
            raise ValueError(f"max_late must be >= 0, got {max_late!r}")
        self.rate_hz = float(rate_hz)
        self.period = 1.0 / self.rate_hz
        self.clock = clock
        self.tick = tick
        self.max_late = int(max_late)
        self._durations = _Ring(history, "d")
        self._stop = threading.Event()
        self.ticks = 0
        self.overruns = 0
        self.skipped = 0
        self.max_lateness = 0.0
        self._t0: float | None = None
        self._t_end: float | None = None

    def stop(self) -> None:
        """Ask the loop to stop before its next tick (from any thread or from ``tick``)."""
        self._stop.set()

    def run(self, duration: float | None = None, stop_event: threading.Event | None = None) -> LoopStats:
        """Run until ``duration`` seconds of deadlines have passed, ``stop_event`` or :meth:`stop`
        is set, or ``tick`` returns False.

        With ``duration`` the loop runs the deadlines ``t_0 + k / rate < t_0 + duration`` and
        then waits for the end of the last period, so a run of 1 s at 1 kHz is 1000 ticks
        and 1 s of clock time. The statistics count from the start of this run.
        """
        clock, period = self.clock, self.period
        self._stop.clear()
        self.ticks = self.overruns = self.skipped = 0
        self.max_lateness = 0.0
        self._durations.clear()
        n_max = None if duration is None else max(0, math.ceil(duration * self.rate_hz - 1e-9))
        t0 = clock.now()
        self._t0, self._t_end = t0, None
        k = 0
        while True:
            if n_max is not None and k >= n_max:
                clock.sleep_until(t0 + n_max * period)
                break
            if self._stop.is_set() or (stop_event is not None and stop_event.is_set()):
                break
            deadline = t0 + k * period
            clock.sleep_until(deadline)
            start = clock.now()
            result = self.tick(k, deadline)
            end = clock.now()
            self.ticks += 1
            self._durations.add(end - start)
            if start - deadline > self.max_lateness:
                self.max_lateness = start - deadline
            if result is False:
                break
            nxt = k + 1
            if end > t0 + nxt * period:
                self.overruns += 1
                behind = math.floor((end - t0) / period)  # index of the latest passed deadline
                if behind - k > self.max_late:
                    last = behind if n_max is None else min(behind, n_max - 1)
                    self.skipped += max(0, last - k)  # deadlines k+1 .. last are dropped
                    nxt = behind + 1
            k = nxt
        self._t_end = clock.now()
        return self.stats()

    def stats(self) -> LoopStats:
        """The statistics so far (during a run from another thread, too)."""
        if self._t0 is None:
            elapsed = 0.0
        else:
            elapsed = (self._t_end if self._t_end is not None else self.clock.now()) - self._t0
        d = self._durations.summary()
        return LoopStats(
            rate_hz=self.rate_hz, ticks=self.ticks, overruns=self.overruns, skipped=self.skipped,
            elapsed=elapsed, achieved_rate=self.ticks / elapsed if elapsed > 0 else math.nan,
            max_lateness=self.max_lateness, tick_mean=d["mean"], tick_p50=d["p50"],
            tick_p99=d["p99"], tick_max=d["max"])


class _StageContext:
    """``with timer.stage(name):`` - one reusable object per stage, nothing allocated per use."""

    __slots__ = ("_timer", "_ring", "_t0")

    def __init__(self, timer: "StageTimer", ring: _Ring):
        self._timer, self._ring, self._t0 = timer, ring, 0

    def __enter__(self) -> "_StageContext":
        self._t0 = time.perf_counter_ns()
        return self

    def __exit__(self, *exc) -> None:
        now = time.perf_counter_ns()
        self._ring.add(now - self._t0)
        self._timer._last = now


class StageTimer:
    """Durations of the stages of a tick, cheap enough for a 1 kHz loop.

    Parameters
    ----------
    stages
        the stage names, in the order they run.
    size
        how many recent samples per stage the percentiles are computed from.

    Examples
    --------
    >>> timer = StageTimer()
    >>> timer.begin()
    >>> # ... read the devices ...
    >>> timer.mark("sensing")
    >>> with timer.stage("control"):
    ...     pass
    """

    def __init__(self, stages: Iterable[str] = STAGES, size: int = 4096):
        self.stages = tuple(stages)
        if not self.stages or len(set(self.stages)) != len(self.stages):
            raise ValueError(f"stages must be distinct names, got {self.stages!r}")
        self.size = int(size)
        self._rings = {s: _Ring(self.size, "q") for s in self.stages}
        self._contexts = {s: _StageContext(self, r) for s, r in self._rings.items()}
        self._last = time.perf_counter_ns()

    def begin(self) -> None:
        """Start of a tick: the next :meth:`mark` measures from here."""
        self._last = time.perf_counter_ns()

    def mark(self, stage: str) -> None:
        """``stage`` just ended: record the time since :meth:`begin` or the previous mark.

        Raises KeyError for a stage not named at construction.
        """
        now = time.perf_counter_ns()
        self._rings[stage].add(now - self._last)
        self._last = now

    def stage(self, stage: str) -> _StageContext:
        """A context manager that records the time spent inside it as ``stage``."""
        return self._contexts[stage]

    def record(self, stage: str, ns: int) -> None:
        """Record a duration measured elsewhere, in nanoseconds."""
        self._rings[stage].add(int(ns))

    def samples(self, stage: str) -> np.ndarray:
        """The recent samples of ``stage`` in nanoseconds (a copy, unordered)."""
        return self._rings[stage].values()

    def snapshot(self) -> dict[str, dict[str, float]]:
        """``{stage: {"count", "p50_us", "p99_us", "max_us", "mean_us"}}``.

        Percentiles are over the recent ring; ``max_us``, ``mean_us`` and ``count`` over every
        sample. A stage with no sample has count 0 and NaN times.
        """
        out = {}
        for name, ring in self._rings.items():
            s = ring.summary(scale=1e-3)
            out[name] = {"count": s["count"], "p50_us": s["p50"], "p99_us": s["p99"],
                         "max_us": s["max"], "mean_us": s["mean"]}
        return out

    @staticmethod
    def measure_overhead(n: int = 20000) -> float:
        """Mean cost of one :meth:`mark` in nanoseconds, measured on a scratch timer.

        The result includes the loop around the call, so it slightly overstates the cost.
        """
        scratch = StageTimer(("a",), size=1024)
        mark = scratch.mark
        t0 = time.perf_counter_ns()
        for _ in range(n):
            mark("a")
        return (time.perf_counter_ns() - t0) / n


def _fmt(v: float | None, spec: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, spec)


def status_line(mode, rate_hz: float, overruns: int, stages: Mapping[str, object] | None = None,
                neighbours: int | Iterable | None = None, estimate: tuple[float, float] | None = None,
                cause=None, width: int = 0, warn: str | None = None) -> str:
    """A one-line live status, e.g.
    ``RUN  999.8 Hz  ovr 3 | p99 us sens 12 esti 340 trig 5 cont 8 io 20 | nbrs 2 | est (14.92, 15.03)``,
    or with a warning ``RUN  999.8 Hz  ovr 3 | CONFLICT id 2 | p99 us ...``.

    Parameters
    ----------
    mode
        a :class:`~qbot_runtime.runtime.failsafe.Mode` (or anything with a ``name``, or a string).
    rate_hz, overruns
        the loop's achieved rate and overrun count.
    stages
        :meth:`StageTimer.snapshot` output, or ``{stage: p99 in us}``.
    neighbours
        how many neighbours are heard (or a collection of them).
    estimate
        the source estimate ``(x, y)``.
    cause
        shown after the mode when given (e.g. the failsafe's cause).
    width
        pad the line with spaces to this width so a shorter line overwrites a longer one.
    warn
        a warning shown right after the rate (e.g. :meth:`RobotNode.conflict_flags`'s
        ``CONFLICT id 2``); nothing when None or empty.
    """
    name = getattr(mode, "name", None) or str(mode)
    head = name if cause is None else f"{name}({cause})"
    parts = [f"{head:<5} {_fmt(rate_hz, '7.1f')} Hz  ovr {overruns}"]
    if warn:
        parts.append(str(warn))
    if stages:
        cells = []
        for stage, value in stages.items():
            p99 = value.get("p99_us") if isinstance(value, Mapping) else value
            cells.append(f"{stage[:4]} {_fmt(p99, '.0f')}")
        parts.append("p99 us " + " ".join(cells))
    if neighbours is not None:
        n = neighbours if isinstance(neighbours, int) else len(list(neighbours))
        parts.append(f"nbrs {n}")
    if estimate is not None:
        parts.append(f"est ({_fmt(estimate[0], '.2f')}, {_fmt(estimate[1], '.2f')})")
    line = " | ".join(parts)
    return line.ljust(width) if width > 0 else line


def try_realtime(priority: int = 50) -> tuple[bool, str]:
    """Put the calling thread on ``SCHED_FIFO`` at ``priority``.

    Returns
    -------
    (ok, why)
        whether it worked and a sentence for the log; never raises.
    """
    if not (hasattr(os, "sched_setscheduler") and hasattr(os, "SCHED_FIFO")):
        return False, "real-time scheduling (SCHED_FIFO) is not available on this platform; using the default scheduler"
    if isinstance(priority, bool) or not isinstance(priority, int):
        return False, f"priority must be an integer, got {priority!r}; using the default scheduler"
    try:
        lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    except OSError as exc:
        return False, f"cannot query SCHED_FIFO priorities ({exc}); using the default scheduler"
    if not lo <= priority <= hi:
        return False, f"priority {priority} is outside SCHED_FIFO's range {lo}..{hi}; using the default scheduler"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        return False, ("SCHED_FIFO is not permitted (needs CAP_SYS_NICE or an RLIMIT_RTPRIO of at least "
                       f"{priority}, e.g. an 'rtprio' line in limits.conf); using the default scheduler, "
                       "expect more timing jitter")
    except (OSError, ValueError, OverflowError) as exc:
        return False, f"cannot set SCHED_FIFO ({exc}); using the default scheduler"
    return True, f"SCHED_FIFO priority {priority} for this thread"


def pin_cpus(cpus: Iterable[int]) -> tuple[bool, str]:
    """Restrict the calling thread to ``cpus``.

    Returns
    -------
    (ok, why)
        whether it worked and a sentence for the log; never raises.
    """
    if not hasattr(os, "sched_setaffinity"):
        return False, "CPU affinity is not available on this platform; not pinned"
    try:
        wanted = sorted({int(c) for c in cpus})
    except (TypeError, ValueError):
        return False, f"CPUs must be integers, got {cpus!r}; not pinned"
    if not wanted:
        return False, "no CPUs given; not pinned"
    try:
        os.sched_setaffinity(0, wanted)
    except (OSError, ValueError, OverflowError) as exc:
        return False, f"cannot pin to CPUs {wanted} ({exc}); not pinned"
    return True, f"pinned to CPUs {wanted}"
