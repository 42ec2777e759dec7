"""The failsafe state machine and the watchdog (docs/design.md section 7), on a fake clock.

The bench below is a 1 kHz loop on a FakeClock: a scripted mocap (frame times, tracking flag,
position), a scripted signal sensor, the failsafe, ``command_for`` and a base that records what
it was told. The real watchdog thread is exercised with a short real timeout and generous waits.
"""

from __future__ import annotations

import math
import threading

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qbot_runtime.clocks import FakeClock
from qbot_runtime.errors import ConfigError
from qbot_runtime.runtime.failsafe import (
    Cause,
    Failsafe,
    FailsafeConfig,
    Mode,
    Observation,
    Transition,
    Watchdog,
    all_finite,
    command_for,
)
from qbot_runtime.runtime.loop import FixedRateLoop
from qbot_runtime.ports import MotorBase
from qbot_runtime.config.schema import build

ARENA = (0.0, 30.0, 0.0, 30.0)
DT = 0.001
RUN_TAU = (0.3, -0.2)  # the controller's torques in RUN
HOLD_TAU = (0.01, 0.01)  # the torques computed with u = 0 in HOLD
WAIT = 5.0  # generous wait for a real thread, s


class RecordingBase(MotorBase):
    """A base that records every call: ("cmd", t, l, r) or ("stop", t)."""

    def __init__(self, clock):
        self.clock = clock
        self.calls: list[tuple] = []
        self.stopped = threading.Event()

    def command(self, tau_left, tau_right):
        self.calls.append(("cmd", self.clock.now(), tau_left, tau_right))

    def stop(self):
        self.calls.append(("stop", self.clock.now()))
        self.stopped.set()


class Bench:
    """A 1 kHz loop: scripted devices -> Observation -> Failsafe -> command_for -> base."""

    def __init__(self, cfg=None, *, frame_period=1 / 120, mocap_until=math.inf, signal_until=math.inf,
                 signal_from=-math.inf, valid=lambda t: True, position=lambda t: (15.0, 15.0),
                 age_of_any_frame=False, restart_at=(), tau=lambda t, mode: None):
        self.clock = FakeClock()
        self.base = RecordingBase(self.clock)
        self.fs = Failsafe(cfg or FailsafeConfig())
        self.frame_period, self.mocap_until = frame_period, mocap_until
        self.signal_until, self.signal_from = signal_until, signal_from
        self.valid, self.position = valid, position
        self.age_of_any_frame = age_of_any_frame
        self.restart_at = set(round(t / DT) for t in restart_at)
        self.tau = tau
        self.last_frame = None  # (t, valid)
        self.last_valid = None
        self.last_signal = None
        self.log: list[tuple[float, Mode, Cause | None]] = []

    def tick(self, k, t):
        # mocap: a frame every frame_period until mocap_until
        n = math.floor(t / self.frame_period + 1e-9)
        ft = n * self.frame_period
        if ft <= self.mocap_until and (self.last_frame is None or ft > self.last_frame[0]):
            self.last_frame = (ft, self.valid(ft))
            if self.last_frame[1]:
                self.last_valid = ft
        if self.signal_from <= t <= self.signal_until:
            self.last_signal = t
        ref = self.last_frame[0] if (self.age_of_any_frame and self.last_frame) else self.last_valid
        obs = Observation(
            t=t,
            pose_age=None if ref is None else t - ref,
            signal_age=None if self.last_signal is None else t - self.last_signal,
            pose_valid=self.last_frame[1] if self.last_frame else True,
            position=self.position(t) if self.last_valid is not None else None,
            arena=ARENA,
            restart_requested=k in self.restart_at,
        )
        d = self.fs.step(obs)
        self.log.append((t, d.mode, d.cause))
        tau = self.tau(t, d.mode)
        if tau is None:
            tau = HOLD_TAU if d.mode is Mode.HOLD else RUN_TAU
        cmd = command_for(d.mode, tau)
        if cmd is None:
            self.base.stop()
        else:
            self.base.command(*cmd)

    def run(self, duration):
        FixedRateLoop(1 / DT, self.clock, self.tick).run(duration)
        return self

    def first(self, mode, after=-math.inf):
        return next(t for t, m, _ in self.log if m is mode and t > after)

    def modes_between(self, t0, t1):
        return {m for t, m, _ in self.log if t0 <= t < t1}


def obs(t, pose_age=0.0, signal_age=0.0, **kw):
    kw.setdefault("position", (15.0, 15.0))
    kw.setdefault("arena", ARENA)
    return Observation(t=t, pose_age=pose_age, signal_age=signal_age, **kw)


# -- configuration ---------------------------------------------------------------------

def test_config_defaults_and_validation():
    cfg = build(FailsafeConfig, {})
    assert (cfg.mocap_timeout, cfg.signal_timeout, cfg.watchdog_timeout, cfg.geofence_margin) == (0.5, 1.0, 0.2, 0.5)
    assert cfg.start_mode == "run"
    with pytest.raises(ConfigError, match=r"failsafe.mocap_timeout: must be in \(0, 60\] s"):
        build(FailsafeConfig, {"mocap_timeout": 0.0}, "failsafe", "robot.yaml")
    with pytest.raises(ConfigError, match="failsafe.mocap_stale: must be less than"):
        build(FailsafeConfig, {"mocap_stale": 0.6}, "failsafe", "robot.yaml")
    with pytest.raises(ConfigError, match="failsafe.neighbour_timeout: unknown key"):
        build(FailsafeConfig, {"neighbour_timeout": 1.0}, "failsafe", "robot.yaml")
    with pytest.raises(ConfigError, match="start_mode"):
        build(FailsafeConfig, {"start_mode": "hold"}, "failsafe", "robot.yaml")


# -- mocap -----------------------------------------------------------------------------

def test_mocap_frames_stop_hold_at_once_then_stop_within_timeout():
    cfg = FailsafeConfig()
    b = Bench(cfg, mocap_until=1.0).run(2.0)
    last = b.last_valid
    assert last == pytest.approx(1.0, abs=1 / 120)
    # a healthy 120 Hz stream never holds
    assert b.modes_between(0.0, last + cfg.mocap_stale) == {Mode.RUN}
    t_hold = b.first(Mode.HOLD)
    assert cfg.mocap_stale < t_hold - last <= cfg.mocap_stale + DT + 1e-9
    t_stop = b.first(Mode.STOP)
    assert cfg.mocap_timeout - 1e-9 <= t_stop - last <= cfg.mocap_timeout + DT + 1e-9
    assert b.modes_between(t_hold, t_stop) == {Mode.HOLD}
    assert b.fs.transitions == [
        Transition(t_hold, Mode.RUN, Mode.HOLD, Cause.MOCAP_STALE),
        Transition(t_stop, Mode.HOLD, Mode.STOP, Cause.MOCAP_TIMEOUT),
    ]
    # the base: controller torques, then the u = 0 torques, then stop on every tick
    cmds = [c for c in b.base.calls if c[1] < t_hold]
    assert cmds and all(c == ("cmd", c[1], *RUN_TAU) for c in cmds)
    held = [c for c in b.base.calls if t_hold <= c[1] < t_stop]
    assert held and all(c == ("cmd", c[1], *HOLD_TAU) for c in held)
    after = [c for c in b.base.calls if c[1] >= t_stop]
    assert len(after) == round((2.0 - t_stop) / DT) and all(c[0] == "stop" for c in after)


def test_mocap_timeout_is_configurable():
    cfg = build(FailsafeConfig, {"mocap_timeout": 0.2, "mocap_stale": 0.02})
    b = Bench(cfg, mocap_until=0.5).run(1.0)
    assert cfg.mocap_stale < b.first(Mode.HOLD) - b.last_valid <= cfg.mocap_stale + DT + 1e-9
    assert 0.2 - 1e-9 <= b.first(Mode.STOP) - b.last_valid <= 0.2 + DT + 1e-9


def test_mocap_coming_back_before_the_timeout_returns_to_run():
    fs = Failsafe()
    assert fs.step(obs(0.0)).mode is Mode.RUN
    d = fs.step(obs(0.1, pose_age=0.06))
    assert (d.mode, d.cause) == (Mode.HOLD, Cause.MOCAP_STALE)
    d = fs.step(obs(0.4, pose_age=0.36))
    assert d.mode is Mode.HOLD and d.transition is None
    d = fs.step(obs(0.41, pose_age=0.0))
    assert (d.mode, d.cause) == (Mode.RUN, None)
    assert d.transition == Transition(0.41, Mode.HOLD, Mode.RUN, Cause.CLEARED)


@pytest.mark.parametrize("age_of_any_frame", [False, True])
def test_tracking_invalid_holds_at_once_and_stops_after_the_timeout(age_of_any_frame):
    # tracking lost at t = 1.0; frames keep coming (flagged invalid). Whether the caller's
    # pose_age counts from the last valid frame or from the newest frame, STOP follows.
    cfg = FailsafeConfig()
    b = Bench(cfg, valid=lambda t: t < 1.0, age_of_any_frame=age_of_any_frame).run(2.0)
    first_invalid = min(n / 120 for n in range(400) if n / 120 >= 1.0)
    t_hold = b.first(Mode.HOLD)
    assert t_hold == pytest.approx(first_invalid, abs=DT + 1e-9)
    if age_of_any_frame:
        assert b.log[round(t_hold / DT)][2] is Cause.TRACKING_INVALID
    t_stop = b.first(Mode.STOP)
    assert t_stop - t_hold <= cfg.mocap_timeout + 1e-9
    assert t_stop - t_hold >= cfg.mocap_timeout - 1 / 120 - 1e-9
    assert all(c[0] == "stop" for c in b.base.calls if c[1] >= t_stop)


def test_brief_tracking_loss_holds_then_runs():
    b = Bench(valid=lambda t: not (1.0 <= t < 1.1), age_of_any_frame=True).run(1.5)
    t_hold = b.first(Mode.HOLD)
    t_back = b.first(Mode.RUN, after=t_hold)
    assert t_hold == pytest.approx(1.0, abs=1 / 120)
    assert t_back == pytest.approx(1.1, abs=1 / 120 + DT)
    assert Mode.STOP not in b.modes_between(0, 1.5)
    assert [tr.cause for tr in b.fs.transitions] == [Cause.TRACKING_INVALID, Cause.CLEARED]


def test_no_pose_yet_holds_without_escalating_then_runs():
    fs = Failsafe()
    for k in range(3000):  # 3 s without any pose: HOLD(no_pose), never STOP
        d = fs.step(Observation(t=k * DT, pose_age=None, signal_age=0.0, pose_valid=False))
        assert (d.mode, d.cause) == (Mode.HOLD, Cause.NO_POSE)
    assert command_for(d.mode, None) is None  # no state -> the caller stops the base
    d = fs.step(obs(3.0))
    assert d.mode is Mode.RUN
    # once a pose has been seen, losing it entirely is an infinitely old pose
    d = fs.step(Observation(t=3.001, pose_age=None, signal_age=0.0))
    assert (d.mode, d.cause) == (Mode.STOP, Cause.MOCAP_TIMEOUT)


# -- non-finite values and the geofence -----------------------------------------------

@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_pose_never_reaches_the_motors(bad):
    b = Bench(position=lambda t: (bad, 15.0) if t >= 0.5 else (15.0, 15.0),
              tau=lambda t, mode: (bad, 0.0) if t >= 0.5 else None).run(1.0)
    t_stop = b.first(Mode.STOP)
    assert t_stop == pytest.approx(0.5, abs=1e-9)
    assert b.log[round(t_stop / DT)][2] is Cause.NON_FINITE
    for call in b.base.calls:
        if call[0] == "cmd":
            assert all(math.isfinite(v) for v in call[2:])
            assert call[1] < 0.5
    assert sum(1 for c in b.base.calls if c[0] == "stop") == 500


def test_non_finite_anywhere_stops_at_once():
    fs = Failsafe()
    fs.step(obs(0.0))
    d = fs.step(obs(0.001, finite=False))
    assert (d.mode, d.cause) == (Mode.STOP, Cause.NON_FINITE)
    for o in (obs(0.0, pose_age=math.nan), obs(0.0, signal_age=math.inf), obs(math.nan)):
        assert Failsafe().step(o).mode is Mode.STOP


def test_command_for_gates_every_command():
    assert command_for(Mode.RUN, (0.5, -0.5)) == (0.5, -0.5)
    assert command_for(Mode.HOLD, (0.1, 0.2)) == (0.1, 0.2)
    assert command_for(Mode.STOP, (0.1, 0.2)) is None
    assert command_for(Mode.RUN, None) is None
    assert command_for(Mode.RUN, (math.nan, 0.0)) is None
    assert command_for(Mode.RUN, (0.0, -math.inf)) is None
    assert command_for(Mode.RUN, ("x", 0.0)) is None
    assert command_for(Mode.RUN, (7.0, -9.0), limit=5.0) == (5.0, -5.0)
    assert command_for(Mode.RUN, (1.0, 1.0), limit=math.nan) is None


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(list(Mode)), st.tuples(st.floats(), st.floats()),
       st.one_of(st.none(), st.floats(min_value=1e-3, max_value=100.0)))
def test_command_for_never_returns_a_non_finite_or_out_of_range_torque(mode, tau, limit):
    out = command_for(mode, tau, limit)
    if mode is Mode.STOP or not all(math.isfinite(v) for v in tau):
        assert out is None
    else:
        assert out is not None and all(math.isfinite(v) for v in out)
        if limit is not None:
            assert all(abs(v) <= limit for v in out)


def test_all_finite():
    assert all_finite(1.0, (2.0, 3.0), None, [4])
    assert not all_finite(1.0, (2.0, math.nan))
    assert not all_finite(math.inf)


def test_geofence_uses_the_margin():
    cfg = FailsafeConfig()  # margin 0.5
    assert Failsafe(cfg).step(obs(0.0, position=(30.4, 15.0))).mode is Mode.RUN
    assert Failsafe(cfg).step(obs(0.0, position=(-0.49, -0.49))).mode is Mode.RUN
    for p in ((30.6, 15.0), (15.0, -0.6), (-1.0, 31.0)):
        d = Failsafe(cfg).step(obs(0.0, position=p))
        assert (d.mode, d.cause) == (Mode.STOP, Cause.GEOFENCE)
    assert Failsafe(cfg).step(obs(0.0, position=(99.0, 99.0), arena=None)).mode is Mode.RUN


def test_geofence_in_the_loop_stops_the_base():
    b = Bench(position=lambda t: (30.0 + t, 15.0)).run(1.0)  # crosses 30.5 at t = 0.5
    t_stop = b.first(Mode.STOP)
    assert t_stop == pytest.approx(0.501, abs=1e-9)
    assert all(c[0] == "stop" for c in b.base.calls if c[1] >= t_stop)
    assert all(c[0] == "cmd" for c in b.base.calls if c[1] < t_stop)


# -- STOP is absorbing -----------------------------------------------------------------

def test_stop_is_absorbing_until_an_accepted_restart():
    fs = Failsafe()
    fs.step(obs(0.0))
    d = fs.step(obs(0.001, position=(40.0, 15.0)))
    assert (d.mode, d.cause) == (Mode.STOP, Cause.GEOFENCE)
    for k in range(2, 1000):  # every cause clears: still STOP, cause latched
        d = fs.step(obs(k * DT))
        assert (d.mode, d.cause, d.active) == (Mode.STOP, Cause.GEOFENCE, ())
    # restart refused while a cause remains (a STOP cause, or a HOLD cause)
    d = fs.step(obs(1.0, position=(40.0, 15.0), restart_requested=True))
    assert d.mode is Mode.STOP and d.transition is None
    d = fs.step(obs(1.001, signal_age=2.0, restart_requested=True))
    assert d.mode is Mode.STOP and d.active == (Cause.SIGNAL_TIMEOUT,)
    d = fs.step(obs(1.002, pose_age=0.1, restart_requested=True))
    assert d.mode is Mode.STOP
    assert fs.refused_restarts == 3
    d = fs.step(obs(1.003, restart_requested=True))
    assert (d.mode, d.cause) == (Mode.RUN, None)
    assert d.transition == Transition(1.003, Mode.STOP, Mode.RUN, Cause.RESTART)
    assert [t.cause for t in fs.transitions] == [Cause.GEOFENCE, Cause.RESTART]
    assert fs.transition_count == 2


def test_restart_requests_outside_stop_are_ignored():
    fs = Failsafe()
    d = fs.step(obs(0.0, restart_requested=True))
    assert d.mode is Mode.RUN and d.transition is None
    assert fs.refused_restarts == 0


def test_mocap_stop_needs_a_restart_after_the_mocap_returns():
    b = Bench(mocap_until=1.0, restart_at=(2.5,)).run(3.0)
    b3 = Bench(frame_period=1 / 120, mocap_until=math.inf,
               valid=lambda t: not (1.0 <= t < 2.0), restart_at=(1.7, 2.5)).run(3.0)
    t_stop = b3.first(Mode.STOP)
    assert 1.0 < t_stop < 1.7
    # the restart at 1.7 is refused (tracking still invalid), the one at 2.5 accepted
    assert b3.fs.refused_restarts == 1
    assert b3.modes_between(t_stop, 2.5) == {Mode.STOP}
    assert b3.first(Mode.RUN, after=t_stop) == pytest.approx(2.5, abs=1e-9)
    # the mocap never came back: the restart is refused and it stays stopped
    assert b.fs.refused_restarts == 1 and b.log[-1][1:] == (Mode.STOP, Cause.MOCAP_TIMEOUT)


def test_start_mode_stop_waits_for_the_operator():
    cfg = build(FailsafeConfig, {"start_mode": "stop"})
    fs = Failsafe(cfg)
    assert fs.mode is Mode.STOP
    d = fs.step(obs(0.0))
    assert (d.mode, d.cause) == (Mode.STOP, Cause.START)
    d = fs.step(obs(0.001, restart_requested=True))
    assert d.transition == Transition(0.001, Mode.STOP, Mode.RUN, Cause.RESTART)


# -- signal ----------------------------------------------------------------------------

def test_signal_silence_holds_then_runs_again():
    cfg = FailsafeConfig()
    b = Bench(cfg, signal_until=1.0, signal_from=-math.inf).run(3.0)
    t_hold = b.first(Mode.HOLD)
    assert cfg.signal_timeout - 1e-9 <= t_hold - 1.0 <= cfg.signal_timeout + DT + 1e-9
    assert b.log[-1][1:] == (Mode.HOLD, Cause.SIGNAL_TIMEOUT)
    assert Mode.STOP not in b.modes_between(0, 3.0)
    # the sensor comes back at 2.5 s
    fs = Failsafe(cfg)
    modes = []
    for k in range(3000):
        t = k * DT
        sig = t if (t <= 1.0 or t >= 2.5) else 1.0
        modes.append(fs.step(obs(t, signal_age=t - sig)).mode)
    assert modes[round(1.999 / DT)] is Mode.RUN and modes[round(2.0 / DT)] is Mode.HOLD
    assert modes[round(2.499 / DT)] is Mode.HOLD and modes[round(2.5 / DT)] is Mode.RUN
    assert [(t.to_mode, t.cause) for t in fs.transitions] == [(Mode.HOLD, Cause.SIGNAL_TIMEOUT),
                                                              (Mode.RUN, Cause.CLEARED)]


def test_no_signal_at_all_counts_from_the_first_observation():
    fs = Failsafe()
    assert fs.step(obs(10.0, signal_age=None)).mode is Mode.RUN
    assert fs.step(obs(10.999, signal_age=None)).mode is Mode.RUN
    d = fs.step(obs(11.0, signal_age=None))
    assert (d.mode, d.cause) == (Mode.HOLD, Cause.SIGNAL_TIMEOUT)


def test_causes_are_reported_in_table_order():
    fs = Failsafe()
    d = fs.step(obs(0.0, pose_age=0.1, signal_age=5.0, pose_valid=False))
    assert d.active == (Cause.MOCAP_STALE, Cause.SIGNAL_TIMEOUT)
    assert (d.mode, d.cause) == (Mode.HOLD, Cause.MOCAP_STALE)
    d = fs.step(obs(0.001, pose_age=0.0, signal_age=5.0, pose_valid=False))
    assert (d.mode, d.cause, d.transition) == (Mode.HOLD, Cause.TRACKING_INVALID, None)


observations = st.builds(
    dict,
    dt=st.floats(0.0, 0.3),
    pose_age=st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True)),
    signal_age=st.one_of(st.none(), st.floats(0.0, 3.0), st.just(math.nan)),
    pose_valid=st.booleans(),
    position=st.one_of(st.none(), st.tuples(st.floats(-5, 35), st.floats(-5, 35)),
                       st.tuples(st.floats(), st.floats())),
    finite=st.booleans(),
    restart=st.booleans(),
)


@settings(max_examples=200, deadline=None)
@given(st.lists(observations, min_size=1, max_size=40))
def test_any_sequence_of_observations_keeps_the_invariants(seq):
    fs = Failsafe()
    t = 0.0
    prev = fs.mode
    for o in seq:
        t += o["dt"]
        ob = Observation(t=t, pose_age=o["pose_age"], signal_age=o["signal_age"],
                         pose_valid=o["pose_valid"], position=o["position"], arena=ARENA,
                         finite=o["finite"], restart_requested=o["restart"])
        d = fs.step(ob)
        assert d.mode is fs.mode
        if not o["finite"] or (o["position"] is not None and not all_finite(o["position"])):
            assert d.mode is Mode.STOP
        if prev is Mode.STOP and d.mode is not Mode.STOP:
            assert o["restart"] and d.active == () and d.transition.cause is Cause.RESTART
        if d.mode is not Mode.STOP:
            assert not (set(d.active) & {Cause.NON_FINITE, Cause.GEOFENCE, Cause.MOCAP_TIMEOUT})
        assert (d.transition is not None) == (d.mode is not prev)
        assert command_for(d.mode, (math.nan, 1.0)) is None
        prev = d.mode


# -- the watchdog ----------------------------------------------------------------------

def test_watchdog_on_a_fake_clock_fires_once_per_stall_and_rearms():
    clock = FakeClock()
    calls = []
    step = 1 / 128  # binary-exact times
    wd = Watchdog(0.25, lambda: calls.append(clock.now()), clock=clock)
    for _ in range(128):  # kicked every 7.8 ms: never fires
        clock.advance(step)
        wd.kick()
        assert not wd.check()
    clock.advance(0.25 - step)
    assert not wd.check() and calls == []
    clock.advance(step)
    assert wd.check() and calls == [1.25]
    for _ in range(10):  # still stalled: not called again
        clock.advance(0.125)
        assert not wd.check()
    assert wd.stalls == 1 and wd.stalled
    wd.kick()
    assert not wd.stalled
    clock.advance(0.25)
    assert wd.check() and wd.stalls == 2 and len(calls) == 2


def test_watchdog_survives_a_failing_on_stall():
    clock = FakeClock()

    def boom():
        raise OSError("port gone")

    wd = Watchdog(0.125, boom, clock=clock)
    clock.advance(0.125)
    assert wd.check()
    assert (wd.stalls, wd.errors) == (1, 1) and "port gone" in wd.last_error
    wd.kick()
    clock.advance(0.125)
    assert wd.check() and wd.errors == 2


def test_watchdog_thread_stops_the_base_when_the_loop_blocks():
    base = RecordingBase(FakeClock())
    block = threading.Event()
    release = threading.Event()
    with Watchdog(0.05, base.stop) as wd:
        assert wd.running and wd.poll == pytest.approx(0.0125)

        def loop():
            while not block.is_set():
                wd.kick()
                release.wait(0.001)
            release.wait(WAIT)  # the loop hangs on something
            wd.kick()

        th = threading.Thread(target=loop, daemon=True)
        th.start()
        block.set()
        assert base.stopped.wait(WAIT), "on_stall was not called"
        assert wd.stalls >= 1 and wd.stalled
        release.set()
        th.join(WAIT)
        assert not th.is_alive()
        assert not wd.stalled  # the last kick re-armed it
    assert not wd.running
    stalls = wd.stalls
    wd.close()  # idempotent
    assert wd.stalls == stalls


def test_watchdog_thread_is_quiet_while_kicked():
    calls = []
    wd = Watchdog(2.0, lambda: calls.append(1), poll=0.005).start()
    try:
        deadline_checks = 20
        waiter = threading.Event()
        for _ in range(200000):  # kick until the thread has checked many times
            wd.kick()
            if wd.checks >= deadline_checks:
                break
            waiter.wait(0.001)
        assert wd.checks >= deadline_checks
        assert calls == [] and wd.stalls == 0
    finally:
        wd.close()
    assert not wd.running


def test_watchdog_close_from_on_stall_and_arguments():
    holder = {}
    done = threading.Event()

    def on_stall():
        holder["wd"].close()
        done.set()

    holder["wd"] = wd = Watchdog(0.02, on_stall).start()
    assert done.wait(WAIT)
    waiter = threading.Event()
    for _ in range(int(WAIT / 0.001)):
        if not wd.running:
            break
        waiter.wait(0.001)
    assert not wd.running
    with pytest.raises(RuntimeError):
        wd.start()
    with pytest.raises(ValueError):
        Watchdog(0.0, lambda: None)
    assert Watchdog.from_config(FailsafeConfig(), lambda: None).timeout == 0.2


def test_a_gap_between_ticks_is_a_stall_stop_that_a_restart_clears():
    fs = Failsafe(FailsafeConfig(watchdog_timeout=0.2))
    assert fs.step(obs(1.0, tick_gap=0.001)).mode is Mode.RUN
    assert fs.step(obs(1.1, tick_gap=0.199)).mode is Mode.RUN  # a late tick, not a stall
    d = fs.step(obs(1.4, tick_gap=0.3))  # the process was frozen for 0.3 s
    assert (d.mode, d.cause) == (Mode.STOP, Cause.LOOP_STALL)
    assert fs.step(obs(1.401, tick_gap=0.001)).mode is Mode.STOP  # absorbing
    d = fs.step(obs(1.402, tick_gap=0.001, restart_requested=True))
    assert (d.mode, d.cause) == (Mode.RUN, None) and d.transition.cause is Cause.RESTART
    assert fs.step(obs(2.0, tick_gap=math.nan)).mode is Mode.STOP  # NaN counts as a stall


def test_lost_devices_base_silence_and_log_errors_by_the_table():
    cfg = FailsafeConfig()
    for lost, mode, cause in (({"sensor"}, Mode.HOLD, Cause.SENSOR_LOST), ({"radio"}, Mode.HOLD, Cause.RADIO_LOST),
                              ({"mocap"}, Mode.HOLD, Cause.MOCAP_LOST), ({"base"}, Mode.STOP, Cause.BASE_LOST)):
        d = Failsafe(cfg).step(obs(1.0, lost=frozenset(lost)))
        assert (d.mode, d.cause) == (mode, cause)
    assert Failsafe(cfg).step(obs(1.0, base_feedback_age=0.49)).mode is Mode.RUN
    d = Failsafe(cfg).step(obs(1.0, base_feedback_age=0.5))
    assert (d.mode, d.cause) == (Mode.STOP, Cause.BASE_TIMEOUT)
    assert Failsafe(cfg).step(obs(1.0, base_feedback_age=None)).mode is Mode.RUN  # never reported: not judged
    for policy, mode in (("hold", Mode.HOLD), ("stop", Mode.STOP), ("run", Mode.RUN)):
        d = Failsafe(FailsafeConfig(log_error=policy)).step(obs(1.0, log_ok=False))
        assert d.mode is mode and (d.cause is Cause.LOG_ERROR or policy == "run")


def test_a_hold_that_does_not_clear_becomes_a_stop():
    fs = Failsafe(FailsafeConfig(hold_timeout=2.0))
    assert fs.step(obs(0.0)).mode is Mode.RUN
    t = 0.0
    while t < 1.99:  # the sensor is gone: HOLD
        t += 0.01
        d = fs.step(obs(t, signal_age=t + 1.0))
        assert d.mode is Mode.HOLD and d.cause is Cause.SIGNAL_TIMEOUT
    d = fs.step(obs(2.05, signal_age=3.05))
    assert (d.mode, d.cause) == (Mode.STOP, Cause.HOLD_TIMEOUT)
    # a HOLD that clears in time starts its clock again
    fs = Failsafe(FailsafeConfig(hold_timeout=2.0))
    for t in (0.0, 1.5):
        fs.step(obs(t, signal_age=5.0))
    fs.step(obs(1.6))
    assert fs.step(obs(3.2, signal_age=5.0)).mode is Mode.HOLD
    # waiting for the first pose is exempt: the robot is not moving under our control
    fs = Failsafe(FailsafeConfig(hold_timeout=2.0))
    assert fs.step(obs(10.0, pose_age=None, position=None)).mode is Mode.HOLD
    assert fs.step(obs(30.0, pose_age=None, position=None)).mode is Mode.HOLD
