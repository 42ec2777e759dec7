"""The parts of safety round 3 that need no emulator: the pose gate, the HOLD brake's ramp
(in the model, in a serial link against its emulator, in the guard process, in the simulated
base), the failsafe's ``mocap_implausible`` rule and a guard that hangs."""

from __future__ import annotations

import math
import os
import signal
import time

import numpy as np
import pytest

from drivers.base_guard import GuardedBase
from qbot_runtime.algorithm.kinematics import brake_pair
from qbot_runtime.clocks import FakeClock
from qbot_runtime.config.scenario import FailsafeConfig, RobotModelSection, load_scenario
from qbot_runtime.device_url import open_device, parse_url
from qbot_runtime.ports import PoseSample
from qbot_runtime.runtime.failsafe import Cause, Failsafe, Mode, Observation
from qbot_runtime.runtime.pose_gate import PoseGate
from sim_backend.dynamics import QbotBody
from sim_backend.emulators.kobuki_emulator import KobukiEmulator
from sim_backend.emulators.realtime import LaggingWheels
from sim_backend.inprocess.devices import SimMotorBase

from pathlib import Path

CONFIG = Path(__file__).resolve().parents[1] / "config"
SC = load_scenario(CONFIG / "paper_experiment.yaml")  # v_max 0.7 m/s, omega_max 3.14, 120 Hz mocap
MODEL = RobotModelSection()


def pose(t, x, y, yaw=0.0, valid=True):
    return PoseSample(t, x, y, yaw, valid)


# ---- the pose gate --------------------------------------------------------------------------

def test_the_gate_takes_what_a_robot_can_do_and_refuses_what_it_cannot():
    gate = PoseGate(SC)
    dt = 1 / 120
    t, x = 0.0, 1.0
    assert gate.check(pose(t, x, 1.0)) is not None
    for _ in range(120):  # one second at the top speed: every frame taken
        t, x = t + dt, x + 0.7 * dt
        assert gate.check(pose(t, x, 1.0)) is not None
    assert gate.rejected == 0
    # a bit flip: 2e21 m/s, then 30 cm in one frame, then a yaw flipped by pi: all refused
    for bad in (pose(t + dt, 1e19, 1.0), pose(t + 2 * dt, x + 0.3, 1.0), pose(t + 3 * dt, x, 1.0, math.pi)):
        assert gate.check(bad) is None
    assert gate.rejected == 3 and gate.in_a_row == 3 and gate.worst_speed > 1e20
    # the good frame after them is taken (the bound grew with the time since the last good one)
    assert gate.check(pose(t + 4 * dt, x + 4 * dt * 0.7, 1.0)) is not None and gate.in_a_row == 0
    # untracked and non-finite poses are not judged here (the failsafe has rules for them)
    assert gate.check(pose(t + 5 * dt, 50.0, 50.0, valid=False)) is not None
    assert gate.check(pose(t + 6 * dt, math.nan, 1.0)) is not None
    assert gate.check(None) is None and gate.rejected == 3


def test_the_bound_is_the_documented_one():
    gate = PoseGate(SC)
    fs, k = SC.failsafe, 1 + SC.failsafe.pose_margin
    slack = fs.pose_slack + 6 * math.sqrt(2) * SC.mocap.noise_position
    gate.check(pose(0.0, 1.0, 1.0))
    dt = 0.05
    limit = 0.7 * k * dt + slack
    assert gate.check(pose(dt, 1.0 + limit * 0.999, 1.0)) is not None
    gate2 = PoseGate(SC)
    gate2.check(pose(0.0, 1.0, 1.0))
    assert gate2.check(pose(dt, 1.0 + limit * 1.001, 1.0)) is None
    # two frames that arrive together are still a frame period apart
    gate3 = PoseGate(SC)
    gate3.check(pose(0.0, 1.0, 1.0))
    assert gate3.check(pose(0.0, 1.0 + 0.7 / 120, 1.0)) is not None


def test_the_first_pose_must_be_near_the_arena_and_a_track_of_its_own_is_taken_late():
    gate = PoseGate(SC)  # arena 0..4 m, geofence margin 0.5 m: the first pose within 1 m of it
    assert gate.check(pose(0.0, -1.5, 2.0)) is None
    assert gate.check(pose(0.01, -0.9, 2.0)) is not None
    # the stream moves 2 m at once (Motive re-calibrated, the robot carried off) and stays there:
    # refused while the robot runs or holds (by then it brakes, and stops by mocap_timeout) ...
    t = 0.01
    while t < 1.0:
        t += 1 / 120
        assert gate.check(pose(t, 1.1, 2.0), stopped=False) is None
    assert gate.reanchored == 0
    # ... and taken only in STOP, once that track has lasted mocap_timeout + 0.1 s
    gate = PoseGate(SC)
    assert gate.check(pose(0.01, -0.9, 2.0)) is not None
    t = 0.01
    taken_at = None
    while t < 2.0:
        t += 1 / 120
        if gate.check(pose(t, 1.1, 2.0), stopped=True) is not None:
            taken_at = t
            break
    assert taken_at is not None and gate.reanchored == 1
    # 2 m at 1.05 m/s would be taken after 1.9 s; the track after 0.6 s
    assert SC.failsafe.mocap_timeout + 0.1 <= taken_at - 0.01 < SC.failsafe.mocap_timeout + 0.12
    # a glitch every few frames never forms a track of its own
    gate = PoseGate(SC)
    rng = np.random.default_rng(1)
    t = 0.0
    for k in range(2000):
        t += 1 / 120
        p = pose(t, 1.0 + 0.3 * t / 20, 1.0)
        if k % 3 == 1:
            p = pose(t, rng.uniform(-100, 100), rng.uniform(-100, 100))
            assert gate.check(p) is None
        else:
            assert gate.check(p) is not None
    assert gate.reanchored == 0 and gate.rejected > 600


def test_implausible_poses_in_a_row_hold_and_a_lone_one_does_not():
    cfg = FailsafeConfig()
    obs = dict(pose_age=0.01, signal_age=0.0, position=(1.0, 1.0))
    fs = Failsafe(cfg)
    assert fs.step(Observation(0.0, pose_rejects=cfg.pose_rejects - 1, **obs)).mode is Mode.RUN
    d = fs.step(Observation(0.01, pose_rejects=cfg.pose_rejects, **obs))
    assert (d.mode, d.cause) == (Mode.HOLD, Cause.MOCAP_IMPLAUSIBLE)
    d = fs.step(Observation(0.02, pose_rejects=0, **obs))
    assert d.mode is Mode.RUN and d.transition.cause is Cause.CLEARED


# ---- the brake ------------------------------------------------------------------------------

def test_brake_pair_slows_the_faster_wheel_and_keeps_the_curvature():
    assert brake_pair(0.4, 0.2, 0.1) == pytest.approx((0.3, 0.15))
    assert brake_pair(-0.4, 0.2, 0.1) == pytest.approx((-0.3, 0.15))
    assert brake_pair(0.05, 0.02, 0.1) == (0.0, 0.0)
    assert brake_pair(0.0, 0.0, 0.1) == (0.0, 0.0)


def test_the_simulated_base_brakes_the_body_at_the_rate_and_holds_it():
    body = QbotBody(0.0, 0.0, 0.0, 0.6, 0.8, MODEL)
    dt = 0.001
    base = SimMotorBase(body, MODEL, None, dt=dt)
    speeds = []
    for _ in range(600):
        base.brake(1.5)
        body.step(dt)
        speeds.append(max(abs(v) for v in body.wheel_linear_speeds()))
    peak0 = max(abs(v) for v in QbotBody(0, 0, 0, 0.6, 0.8, MODEL).wheel_linear_speeds())
    assert speeds[99] == pytest.approx(peak0 - 0.15, abs=2e-3)  # 1.5 m/s^2 for 0.1 s
    stop_at = next(i for i, v in enumerate(speeds) if v < 1e-9)
    assert stop_at * dt == pytest.approx(peak0 / 1.5, abs=0.003)
    assert max(speeds[stop_at:]) < 1e-9 and abs(body.omega) < 1e-9


@pytest.mark.parametrize("guarded", [False, True], ids=["in-process", "guarded"])
def test_a_kobuki_brakes_at_the_rate_past_its_accel_ramp_then_holds_zero(guarded):
    wheels = LaggingWheels(delay=0.0)
    with KobukiEmulator(wheels.set, wheels.get) as emu:
        url = f"kobuki://{emu.port}?v_max=0.5&accel=1.0"  # a gentle ramp: the brake must not wait for it
        base = (GuardedBase.from_url(parse_url(url), MODEL, timeout=0.2) if guarded
                else open_device("base", url, robot_model=MODEL))
        try:
            end = time.monotonic() + 1.5
            while time.monotonic() < end:
                base.command(0.05, 0.05)
                time.sleep(0.001)
            v0 = min(wheels.commanded())
            assert v0 > 0.3
            t0 = time.monotonic()
            samples = []
            while time.monotonic() < t0 + 1.0:
                base.brake(3.0)
                samples.append((time.monotonic() - t0, max(wheels.commanded())))
                time.sleep(0.002)
            t_zero = next(t for t, v in samples if v == 0.0)
            # 3 m/s^2 from v0 (the 1 m/s^2 ramp would take three times as long), a send period or two late
            assert v0 / 3.0 - 0.05 < t_zero < v0 / 3.0 + 0.08
            assert all(v == 0.0 for t, v in samples if t >= t_zero)
            vals = [v for _, v in samples]
            assert all(b <= a + 1e-9 for a, b in zip(vals, vals[1:]))  # never faster again while braking
            # RUN after it integrates from rest, not from the speed before the HOLD
            base.command(0.05, 0.05)
            time.sleep(0.05)
            assert max(wheels.commanded()) < 0.1
        finally:
            base.close()


def test_a_hung_guard_is_killed_and_zero_written_by_the_second_path():
    wheels = LaggingWheels(delay=0.0)
    with KobukiEmulator(wheels.set, wheels.get) as emu:
        base = GuardedBase.from_url(parse_url(f"kobuki://{emu.port}?v_max=0.5"), MODEL, timeout=0.2)
        pid = base.link.proc.pid
        try:
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                base.command(0.05, 0.05)
                time.sleep(0.001)
            assert min(wheels.commanded()) > 0.3
            t0 = time.monotonic()
            os.kill(pid, signal.SIGSTOP)
            while base.link.io_error is None and time.monotonic() < t0 + 2.0:
                base.command(0.05, 0.05)  # the loop goes on commanding: nothing reaches the hung guard
                time.sleep(0.001)
            seen = time.monotonic() - t0
            assert 0.19 < seen < 0.45 and "the base guard hung" in base.link.io_error
            deadline = time.monotonic() + 0.3  # the emulator reads what this process wrote
            while wheels.commanded() != (0.0, 0.0) and time.monotonic() < deadline:
                time.sleep(0.01)
            assert wheels.commanded() == (0.0, 0.0)  # written on the port by this process
            assert base.link.proc.poll() is not None  # the hung guard was killed
            assert "zero written to the base directly" in base.info()["guard_hung"]
        finally:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            base.close()


def test_a_guard_that_hangs_while_closing_is_killed_and_the_wheels_told_zero():
    wheels = LaggingWheels(delay=0.0)
    with KobukiEmulator(wheels.set, wheels.get) as emu:
        base = GuardedBase.from_url(parse_url(f"kobuki://{emu.port}?v_max=0.5"), MODEL, timeout=0.2, linger=0.2)
        pid = base.link.proc.pid
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            base.command(0.05, 0.05)
            time.sleep(0.001)
        assert min(wheels.commanded()) > 0.3
        os.kill(pid, signal.SIGSTOP)  # it hangs just as the run closes (its shutdown path)
        t0 = time.monotonic()
        try:
            base.link.close()  # the C never reaches a hung guard
            closed_after = time.monotonic() - t0
            killed = base.link.proc.poll() is not None  # by close(), before this test's own kill below
            deadline = t0 + 0.5  # zero within 0.5 s of the hang, as for a hang while running
            while wheels.commanded() != (0.0, 0.0) and time.monotonic() < deadline:
                time.sleep(0.005)
            zero_after = time.monotonic() - t0
        finally:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        assert killed and closed_after < 0.45, closed_after  # guard_timeout after its last H, not linger + 1 s
        assert wheels.commanded() == (0.0, 0.0) and zero_after < 0.5, zero_after


def test_a_guard_whose_main_loop_wedges_is_hung_though_its_feedback_flows():
    """The hang rule itself: feedback (the guard's serial reader thread) sent guard_timeout after
    the newest alive message of its main loop is a hung guard; a backlog read in order is not."""
    from drivers.base_guard import _ALIVE, _FEEDBACK, GuardLink

    link = GuardLink.__new__(GuardLink)  # the rule alone: no process behind it
    link.timeout, link._closed, link._io_error, link.on_speeds = 0.2, False, None, None
    hung = []
    link._hung_guard = hung.append
    t = 1000.0
    link._alive_t = t
    # a backlog after the client was starved: old feedback, then a newer H, then newer feedback
    assert link._message(b"F", _FEEDBACK.pack(0.1, 0.1, 0.02, t + 0.15))
    assert link._message(b"H", _ALIVE.pack(t + 0.19))
    assert link._message(b"F", _FEEDBACK.pack(0.1, 0.1, 0.02, t + 0.35)) and not hung
    # feedback goes on, no H since t + 0.19: the main loop is wedged
    assert not link._message(b"F", _FEEDBACK.pack(0.1, 0.1, 0.02, t + 0.40))
    assert hung and hung[0] == pytest.approx(0.21)

