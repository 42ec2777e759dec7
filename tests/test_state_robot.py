"""The robot's state from mocap and wheels, and one robot's step (Algorithm 1)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from qbot_runtime.config.scenario import EstimatorSection, RobotModelSection
from qbot_runtime.algorithm.kinematics import wheel_speeds
from qbot_runtime.comm.packets import StateMessage
from qbot_runtime.ports import PoseSample, SignalSample, WheelSpeeds
from qbot_runtime.algorithm.robot import RobotCore, TickInput
from qbot_runtime.algorithm.state_estimator import DirectEstimator, KalmanEstimator

from .conftest import short_case1

P = RobotModelSection()


def _drive(est, nu=0.5, omega=0.2, rate=120.0, drop=(), seconds=2.0, dt=0.001, wheels=True, noise=0.0, seed=0):
    """A robot driving an arc; poses at ``rate`` (frame indexes in ``drop`` lost)."""
    rng = np.random.default_rng(seed)
    x = y = th = 0.0
    period = 1.0 / rate
    next_frame, frame = 0.0, 0
    out = None
    for k in range(int(seconds / dt)):
        t = k * dt
        pose = None
        if t + 1e-9 >= next_frame:
            if frame not in drop:
                pose = PoseSample(t, x + noise * rng.standard_normal(), y + noise * rng.standard_normal(), th)
            frame += 1
            next_frame += period
        ws = WheelSpeeds(t, *wheel_speeds(nu, omega, P)) if wheels else None
        out = est.step(t, pose, ws)
        x += nu * math.cos(th) * dt
        y += nu * math.sin(th) * dt
        th += omega * dt
    return out, (x, y, th)


def test_kalman_estimates_velocity_from_poses_alone():
    est = KalmanEstimator(EstimatorSection(mode="kalman"), P)
    s, (x, y, th) = _drive(est, wheels=False, noise=0.001)
    assert s.nu == pytest.approx(0.5, abs=0.05) and s.omega == pytest.approx(0.2, abs=0.05)
    assert math.hypot(s.x - x, s.y - y) < 0.02


def test_kalman_bridges_dropped_frames():
    est = KalmanEstimator(EstimatorSection(mode="kalman"), P)
    # frames 100.. 159 lost: half a second without mocap at the end of the run
    s, (x, y, th) = _drive(est, drop=set(range(180, 240)), seconds=2.0)
    assert est.age(1.999) > 0.4
    assert math.hypot(s.x - x, s.y - y) < 0.02  # dead reckoning on the wheel speeds
    assert s.theta == pytest.approx(th, abs=0.01)


def test_direct_estimator_uses_pose_and_wheels():
    est = DirectEstimator(P)
    assert est.step(0.0, None, None) is None
    s = est.step(0.0, PoseSample(0.0, 1.0, 2.0, 0.5), WheelSpeeds(0.0, *wheel_speeds(0.3, -0.1, P)))
    assert (s.x, s.y, s.theta) == (1.0, 2.0, 0.5)
    assert (s.nu, s.omega) == pytest.approx((0.3, -0.1))
    s = est.step(0.01, PoseSample(0.01, 9.0, 9.0, 0.0, valid=False), None)
    assert s.x == 1.0  # an invalid frame is ignored


def test_direct_estimator_differentiates_poses_without_encoders():
    est = DirectEstimator(P)
    est.step(0.0, PoseSample(0.0, 0.0, 0.0, 0.0), None)
    s = est.step(0.1, PoseSample(0.1, 0.05, 0.0, 0.02), None)
    assert s.nu == pytest.approx(0.05 / 0.1 * math.cos(0.02) + 0.0, rel=1e-6)
    assert s.omega == pytest.approx(0.2)


def _core():
    sc = short_case1()
    return sc, RobotCore(sc, 1, np.random.default_rng(0))


def test_no_pose_no_torque():
    _, core = _core()
    out = core.step(TickInput(0.0))
    assert not out.has_state and out.tau == (0.0, 0.0) and out.broadcast is None


def test_first_tick_announces_and_no_reading_keeps_estimate():
    _, core = _core()
    pose = PoseSample(0.0, 3.0, 3.0, math.pi / 4)
    out = core.step(TickInput(0.0, pose, None, SignalSample(0.0, -74.0)))
    assert out.broadcast is not None and out.broadcast.sender == 1
    est = out.estimate
    out2 = core.step(TickInput(0.001, pose, None, None))
    assert out2.estimate == est and core.pf.updates == 1


def test_neighbour_packets_enter_fusion_and_control():
    sc, core = _core()
    pose = PoseSample(0.0, 3.0, 3.0, 0.0)
    core.step(TickInput(0.0, pose, None, None))
    msg = StateMessage(2, 0.0, (4.2, 3.0), (0.5, 0.0), (10.0, 20.0), 1)
    out = core.step(TickInput(0.001, pose, None, None, [msg]))
    assert out.neighbours == 1
    own = np.array(out.estimate)
    np.testing.assert_allclose(out.fused, (own + [10.0, 20.0]) / 2)  # (15), a_ii = 1
    # the neighbour is ahead of its formation slot and faster: u points toward +x
    assert out.u[0] > 0
    far = StateMessage(3, 0.0, (20.0, 20.0), (0.0, 0.0), (0.0, 0.0), 1)
    assert core.step(TickInput(0.002, pose, None, None, [far])).neighbours == 1  # out of range


def test_neighbour_timeout_removes_silent_robot():
    sc = short_case1("radio.neighbour_timeout=0.1")
    core = RobotCore(sc, 1, np.random.default_rng(0))
    pose = PoseSample(0.0, 3.0, 3.0, 0.0)
    msg = StateMessage(2, 0.0, (4.0, 3.0), (0.0, 0.0), (15.0, 15.0), 1)
    assert core.step(TickInput(0.0, pose, None, None, [msg])).neighbours == 1
    assert core.step(TickInput(0.05, pose)).neighbours == 1
    assert core.step(TickInput(0.2, pose)).neighbours == 0


coord = st.floats(-1e3, 1e3) | st.sampled_from([math.nan, math.inf, -math.inf])


@settings(max_examples=60, deadline=None)
@given(x=coord, y=coord, yaw=coord, reading=coord, wl=coord, wr=coord,
       mx=coord, my=coord, mvx=coord, mvy=coord)
def test_commands_finite_and_clamped_whatever_the_inputs(x, y, yaw, reading, wl, wr, mx, my, mvx, mvy):
    sc, core = _core()
    good = PoseSample(0.0, 3.0, 3.0, 0.0)
    core.step(TickInput(0.0, good))
    msg = StateMessage(2, 0.001, (mx, my), (mvx, mvy), (mx, my), 2)
    out = core.step(TickInput(0.001, PoseSample(0.001, x, y, yaw), WheelSpeeds(0.001, wl, wr),
                              SignalSample(0.001, reading), [msg]))
    lim = sc.robot_model.wheel_torque_max
    assert all(math.isfinite(v) and abs(v) <= lim for v in out.tau)


def test_control_follows_the_graph_when_own_motion_changes_it():
    """A neighbour that falls out of range by the robot's own motion leaves (35) at once."""
    sc = short_case1("trigger.floor=1000000000.0")  # no event after the first tick's announcement
    core = RobotCore(sc, 1, np.random.default_rng(0))
    msg = StateMessage(2, 0.0, (7.8, 3.0), (0.5, 0.0), (10.0, 20.0), 1)
    core.step(TickInput(0.0, PoseSample(0.0, 3.0, 3.0, 0.0), None, None, [msg]))
    near = core.step(TickInput(0.001, PoseSample(0.001, 3.0, 3.0, 0.0)))
    assert near.neighbours == 1  # hand at 3.126: 4.67 m from the neighbour
    far = core.step(TickInput(0.002, PoseSample(0.002, 2.6, 3.0, 0.0)))  # hand at 2.726: 5.07 m
    assert far.neighbours == 0 and far.broadcast is None
    assert far.u != near.u  # no packet, no event: only the graph changed
