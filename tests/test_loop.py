"""The clocks, the fixed-rate loop, the stage timer, the status line and the real-time knobs.

Loop timing is tested on a FakeClock whose tick durations the test scripts (the tick advances
the clock), so every deadline, overrun and skip is exact. Speed is never asserted.
"""

from __future__ import annotations

import math
import os
import threading

import numpy as np
import pytest

from qbot_runtime.clocks import FakeClock, MonotonicClock
from qbot_runtime.runtime.failsafe import Mode
from qbot_runtime.runtime.loop import FixedRateLoop, StageTimer, pin_cpus, status_line, try_realtime
from qbot_runtime.ports import Clock

RATE = 1000.0
P = 1.0 / RATE


class Script:
    """A tick that records (k, t_k, start time) and takes ``durations.get(k, base)`` seconds."""

    def __init__(self, clock, durations=None, base=0.0, stop_at=None):
        self.clock, self.durations, self.base, self.stop_at = clock, durations or {}, base, stop_at
        self.seen: list[tuple[int, float, float]] = []

    def __call__(self, k, t):
        self.seen.append((k, t, self.clock.now()))
        self.clock.advance(self.durations.get(k, self.base))
        if self.stop_at is not None and k >= self.stop_at:
            return False
        return None


def run_script(duration=0.1, t0=0.0, max_late=10, **kw):
    clock = FakeClock(t0)
    script = Script(clock, **kw)
    loop = FixedRateLoop(RATE, clock, script, max_late=max_late)
    stats = loop.run(duration)
    return clock, script, loop, stats


# -- clocks ----------------------------------------------------------------------------

def test_fake_clock():
    c = FakeClock(5.0)
    assert isinstance(c, Clock) and c.now() == 5.0
    c.sleep_until(7.5)
    assert c.now() == 7.5 and c.sleeps == 1
    c.sleep_until(6.0)  # in the past: returns at once, no move
    assert c.now() == 7.5 and c.sleeps == 1
    assert c.advance(0.5) == 8.0
    c.set(9.0)
    assert c.now() == 9.0
    with pytest.raises(ValueError):
        c.set(8.0)
    with pytest.raises(ValueError):
        c.advance(-1.0)
    with pytest.raises(ValueError):
        c.set(math.nan)


@pytest.mark.parametrize("spin", [0.0, 0.0005])
def test_monotonic_clock_never_wakes_early(spin):
    c = MonotonicClock(spin=spin)
    assert isinstance(c, Clock)
    for _ in range(5):
        deadline = c.now() + 0.002
        c.sleep_until(deadline)
        assert c.now() >= deadline
    before = c.now()
    c.sleep_until(before - 1.0)  # a passed deadline returns (no assertion on how fast)
    assert c.now() >= before
    with pytest.raises(ValueError):
        MonotonicClock(spin=-1.0)


# -- FixedRateLoop ---------------------------------------------------------------------

def test_on_time_ticks_hit_every_deadline():
    clock, s, loop, stats = run_script(duration=1.0, t0=100.0, base=0.0002)
    assert [k for k, _, _ in s.seen] == list(range(1000))
    for k, t, start in s.seen:
        assert t == 100.0 + k * P
        assert start == t
    assert (stats.ticks, stats.overruns, stats.skipped) == (1000, 0, 0)
    assert stats.elapsed == pytest.approx(1.0, abs=1e-9)
    assert clock.now() == pytest.approx(101.0, abs=1e-9)
    assert stats.achieved_rate == pytest.approx(1000.0, rel=1e-9)
    assert stats.tick_max == pytest.approx(0.0002) and stats.tick_p50 == pytest.approx(0.0002)
    assert stats.max_lateness == 0.0


def test_a_late_tick_catches_up_without_drift():
    # tick 10 takes 3.5 periods (< max_late): ticks 11, 12, 13 run back to back at 13.5 ms
    _, s, _, stats = run_script(durations={10: 3.5 * P})
    ks = [k for k, _, _ in s.seen]
    assert ks == list(range(100))
    starts = {k: start for k, _, start in s.seen}
    for k in (11, 12, 13):
        assert starts[k] == pytest.approx(13.5 * P, abs=1e-12)
    for k in range(14, 100):  # later deadlines did not move
        assert starts[k] == pytest.approx(k * P, abs=1e-12)
    # overruns: tick 10 (ends 13.5 > 11), 11 (13.5 > 12), 12 (13.5 > 13); 13 ends before 14
    assert (stats.overruns, stats.skipped, stats.ticks) == (3, 0, 100)
    assert stats.max_lateness == pytest.approx(2.5 * P, abs=1e-12)
    assert stats.tick_max == pytest.approx(3.5 * P)


def test_far_behind_skips_instead_of_bursting():
    # tick 10 takes 25.5 periods (> max_late = 10): deadlines 11..35 are skipped, 36 is on time
    _, s, _, stats = run_script(durations={10: 25.5 * P})
    ks = [k for k, _, _ in s.seen]
    assert ks == list(range(11)) + list(range(36, 100))
    starts = {k: start for k, _, start in s.seen}
    assert all(starts[k] == pytest.approx(k * P, abs=1e-12) for k in ks)
    assert (stats.overruns, stats.skipped, stats.ticks) == (1, 25, 75)
    assert stats.ticks + stats.skipped == 100


def test_max_late_bounds_the_burst():
    # exactly max_late periods behind still catches up; one more skips
    _, s, _, stats = run_script(durations={10: 10.5 * P}, max_late=10)
    assert stats.skipped == 0 and [k for k, _, _ in s.seen] == list(range(100))
    _, s, _, stats = run_script(durations={10: 11.5 * P}, max_late=10)
    assert stats.skipped == 11 and 11 not in [k for k, _, _ in s.seen]
    _, s, _, stats = run_script(durations={10: 1.5 * P}, max_late=0)
    assert stats.skipped == 1 and [k for k, _, _ in s.seen][10:12] == [10, 12]


def test_every_tick_slow_is_counted_and_rate_drops():
    _, s, _, stats = run_script(duration=0.1, base=2.5 * P, max_late=0)
    # each tick ends 2.5 periods later: it overruns and skips the 2 deadlines it covered
    assert stats.overruns == stats.ticks
    assert stats.ticks + stats.skipped == 100
    assert [k for k, _, _ in s.seen][:4] == [0, 3, 6, 9]
    assert stats.elapsed == pytest.approx(99 * P + 2.5 * P)  # the last tick ends after the duration
    assert stats.achieved_rate == pytest.approx(stats.ticks / stats.elapsed, rel=1e-9)
    assert stats.achieved_rate < RATE / 2


def test_skips_near_the_end_do_not_count_deadlines_past_the_duration():
    _, s, _, stats = run_script(duration=0.1, durations={90: 50.5 * P})
    assert stats.ticks + stats.skipped == 100
    assert s.seen[-1][0] == 90 and stats.skipped == 9


def test_stopping():
    _, s, _, stats = run_script(stop_at=4)
    assert [k for k, _, _ in s.seen] == [0, 1, 2, 3, 4] and stats.ticks == 5

    clock = FakeClock()
    ev = threading.Event()
    seen = []

    def tick(k, t):
        seen.append(k)
        if k == 7:
            ev.set()
        return 0  # falsy but not False: keeps running

    stats = FixedRateLoop(RATE, clock, tick).run(stop_event=ev)
    assert seen == list(range(8)) and stats.ticks == 8

    holder = {}

    def tick2(k, t):
        if k == 3:
            holder["loop"].stop()

    holder["loop"] = loop = FixedRateLoop(RATE, FakeClock(), tick2)
    assert loop.run().ticks == 4
    again = loop.run(duration=0.002)  # stop() does not outlive a run; stats restart
    assert again.ticks == 2 and again.elapsed == pytest.approx(0.002)


def test_a_tick_exception_propagates():
    def tick(k, t):
        if k == 2:
            raise RuntimeError("boom")

    loop = FixedRateLoop(RATE, FakeClock(), tick)
    with pytest.raises(RuntimeError, match="boom"):
        loop.run(1.0)
    assert loop.ticks == 2


def test_duration_stats_and_arguments():
    durations = {k: (k % 10 + 1) * 1e-5 for k in range(100)}
    _, _, loop, stats = run_script(durations=durations)
    vals = np.array(list(durations.values()))
    assert stats.tick_max == pytest.approx(vals.max())
    assert stats.tick_p50 == pytest.approx(np.percentile(vals, 50))
    assert stats.tick_p99 == pytest.approx(np.percentile(vals, 99))
    assert stats.tick_mean == pytest.approx(vals.mean())
    assert loop.stats() == stats
    with pytest.raises(ValueError):
        FixedRateLoop(0.0, FakeClock(), lambda k, t: None)
    with pytest.raises(ValueError):
        FixedRateLoop(RATE, FakeClock(), lambda k, t: None, max_late=-1)
    fresh = FixedRateLoop(RATE, FakeClock(), lambda k, t: None).stats()
    assert fresh.ticks == 0 and math.isnan(fresh.achieved_rate) and math.isnan(fresh.tick_p99)


def test_real_clock_smoke():
    loop = FixedRateLoop(200.0, MonotonicClock(), lambda k, t: None)
    stats = loop.run(0.1)
    # a loaded machine may skip, never run more deadlines than there are
    assert stats.ticks + stats.skipped == 20 and stats.ticks >= 1
    assert stats.elapsed >= 0.1 and stats.achieved_rate > 0


# -- StageTimer ------------------------------------------------------------------------

def test_stage_timer_stats_from_known_samples():
    t = StageTimer(size=128)
    for v in range(1, 101):
        t.record("control", v * 1000)  # 1..100 us
    snap = t.snapshot()
    c = snap["control"]
    assert c["count"] == 100
    assert c["p50_us"] == pytest.approx(50.5)
    assert c["p99_us"] == pytest.approx(np.percentile(np.arange(1, 101), 99))
    assert c["max_us"] == pytest.approx(100.0) and c["mean_us"] == pytest.approx(50.5)
    assert set(snap) == {"sensing", "estimation", "trigger", "control", "io"}
    assert snap["io"]["count"] == 0 and math.isnan(snap["io"]["p99_us"])


def test_stage_timer_ring_keeps_the_recent_samples_without_growing():
    t = StageTimer(("a",), size=8)
    ring = t._rings["a"]
    buf = ring.buf
    for v in range(1, 21):
        t.record("a", v)
    assert ring.buf is buf and len(buf) == 8
    assert sorted(t.samples("a")) == list(range(13, 21))
    s = t.snapshot()["a"]
    assert s["count"] == 20 and s["max_us"] == pytest.approx(0.020)
    assert s["p50_us"] == pytest.approx(np.percentile(np.arange(13, 21), 50) / 1000)


def test_stage_timer_mark_and_context_manager():
    t = StageTimer()
    clock = MonotonicClock()
    t.begin()
    clock.sleep_until(clock.now() + 0.001)
    t.mark("sensing")
    t.mark("estimation")
    with t.stage("control"):
        clock.sleep_until(clock.now() + 0.001)
    t.mark("io")  # measured from the end of the with block
    snap = t.snapshot()
    assert snap["sensing"]["max_us"] >= 1000.0
    assert snap["control"]["max_us"] >= 1000.0
    assert snap["estimation"]["max_us"] < snap["sensing"]["max_us"]
    assert snap["io"]["max_us"] < snap["control"]["max_us"]
    assert snap["trigger"]["count"] == 0
    assert t.stage("control") is t.stage("control")  # reused, not allocated per use
    with pytest.raises(KeyError):
        t.mark("nope")
    with pytest.raises(ValueError):
        StageTimer(("a", "a"))


def test_stage_timer_overhead_is_measured():
    ns = StageTimer.measure_overhead(2000)
    assert math.isfinite(ns) and ns > 0


# -- status line -----------------------------------------------------------------------

def test_status_line():
    t = StageTimer()
    for stage, us in zip(t.stages, (12, 340, 5, 8, 20)):
        t.record(stage, us * 1000)
    line = status_line(Mode.RUN, 999.84, 3, t.snapshot(), neighbours=2, estimate=(14.921, 15.033))
    assert line.startswith("RUN")
    assert "999.8 Hz" in line and "ovr 3" in line
    assert "sens 12" in line and "esti 340" in line and "io 20" in line
    assert "nbrs 2" in line and "est (14.92, 15.03)" in line
    assert "\n" not in line and "\r" not in line
    padded = status_line("HOLD", math.nan, 0, {"control": 7.0}, neighbours=[1, 2, 3],
                         estimate=(math.nan, 1.0), cause="signal_timeout", width=120)
    assert len(padded) == 120 and padded.startswith("HOLD(signal_timeout)")
    assert "- Hz" in padded and "cont 7" in padded and "nbrs 3" in padded and "est (-, 1.00)" in padded


# -- real-time knobs (run in a helper thread: both apply to the calling thread) ---------

def _in_thread(fn):
    out = {}

    def body():
        out["result"] = fn()
        if hasattr(os, "sched_getscheduler"):
            out["policy"] = os.sched_getscheduler(0)
        if hasattr(os, "sched_getaffinity"):
            out["cpus"] = os.sched_getaffinity(0)

    th = threading.Thread(target=body, daemon=True)
    th.start()
    th.join(10.0)
    assert not th.is_alive()
    return out


def test_try_realtime_reports_instead_of_raising():
    out = _in_thread(lambda: try_realtime(10))
    ok, why = out["result"]
    assert isinstance(ok, bool) and why
    if hasattr(os, "SCHED_FIFO"):
        assert (out["policy"] == os.SCHED_FIFO) == ok
    if not ok:
        assert "default scheduler" in why
    for bad in (100000, -5, 1.5, "high"):
        ok, why = _in_thread(lambda: try_realtime(bad))["result"]
        assert ok is False and "default scheduler" in why


def test_pin_cpus():
    if not hasattr(os, "sched_getaffinity"):  # not Linux: a clear refusal
        ok, why = pin_cpus([0])
        assert ok is False and "not available" in why
        return
    allowed = sorted(os.sched_getaffinity(0))
    out = _in_thread(lambda: pin_cpus([allowed[0]]))
    assert out["result"][0] is True and out["cpus"] == {allowed[0]}
    assert os.sched_getaffinity(0) == set(allowed)  # the test's own thread is untouched
    for bad in ([], [10 ** 6], ["x"], None):
        ok, why = _in_thread(lambda: pin_cpus(bad))["result"]
        assert ok is False and "not pinned" in why
