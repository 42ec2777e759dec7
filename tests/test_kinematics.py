"""Eqs. (1), (3)-(7) with hand-computed values."""

import math

import numpy as np
import pytest
from hypothesis import given, strategies as st

from qbot_runtime.config.scenario import RobotModelSection
from qbot_runtime.algorithm.kinematics import (body_from_wheel_speeds, body_velocity, centre_from_hand, force_torque,
                                     force_torque_from_wheels, hand_position, hand_velocity, wheel_speeds,
                                     wheel_torques)
from sim_backend.dynamics import QbotBody

P = RobotModelSection()  # Table 5


def test_hand_position_hand_computed():
    # theta = 90 deg: the hand is L straight ahead in +y
    assert hand_position(1.0, 2.0, math.pi / 2, 0.126) == pytest.approx((1.0, 2.126))
    assert hand_position(0.0, 0.0, 0.0, 0.5) == pytest.approx((0.5, 0.0))


def test_hand_position_round_trip():
    for theta in np.linspace(-3, 3, 13):
        hx, hy = hand_position(0.3, -1.2, theta, P.hand_offset)
        assert centre_from_hand(hx, hy, theta, P.hand_offset) == pytest.approx((0.3, -1.2))


def test_hand_velocity_hand_computed_and_inverse():
    # theta = 0: v = (nu, L omega)
    assert hand_velocity(0.0, 0.5, 2.0, 0.126) == pytest.approx((0.5, 0.252))
    # theta = 90 deg: v = (-L omega, nu)
    assert hand_velocity(math.pi / 2, 0.5, 2.0, 0.126) == pytest.approx((-0.252, 0.5))
    for theta in (-2.0, 0.3, 1.7):
        vx, vy = hand_velocity(theta, 0.7, -1.1, P.hand_offset)
        assert body_velocity(theta, vx, vy, P.hand_offset) == pytest.approx((0.7, -1.1))


def _hand_acceleration(theta, nu, omega, F, tau, p):
    """d/dt of (4) under the dynamics (1): nu' = F/m, omega' = tau/J, theta' = omega."""
    L = p.hand_offset
    nud, omd = F / p.mass, tau / p.inertia
    c, s = math.cos(theta), math.sin(theta)
    ax = c * nud - nu * s * omega - L * c * omega**2 - L * s * omd
    ay = s * nud + nu * c * omega - L * s * omega**2 + L * c * omd
    return ax, ay


@pytest.mark.parametrize("theta,nu,omega,u", [
    (0.0, 0.0, 0.0, (1.0, 0.0)),
    (0.7, 0.4, -1.3, (0.3, -2.0)),
    (-2.5, -1.0, 3.0, (-4.0, 1.5)),
])
def test_eq5_applied_to_dynamics_gives_commanded_hand_acceleration(theta, nu, omega, u):
    F, tau = force_torque(u, theta, nu, omega, P.mass, P.inertia, P.hand_offset)
    assert _hand_acceleration(theta, nu, omega, F, tau, P) == pytest.approx(u, abs=1e-12)


def test_eq5_hand_computed():
    # theta = 0, at rest: u = (1, 0) needs F = m, tau = 0; u = (0, 1) needs tau = J / L
    assert force_torque((1.0, 0.0), 0.0, 0.0, 0.0, 2.92, 0.05, 0.126) == pytest.approx((2.92, 0.0))
    assert force_torque((0.0, 1.0), 0.0, 0.0, 0.0, 2.92, 0.05, 0.126) == pytest.approx((0.0, 0.05 / 0.126))


def test_eq6_eq7_hand_computed():
    # F = m (1 m/s^2), tau = 0: both wheels J_w/b = 0.002/0.03
    tl, tr = wheel_torques(2.92, 0.0, P)
    assert tl == pytest.approx(0.002 / 0.03) and tr == pytest.approx(0.002 / 0.03)
    # F = 0, tau = 0.05: tau l / (2J) = 0.05 * 0.252 / 0.1 = 0.126, tau_r = -tau_l = 0.002/0.03 * 0.126
    tl, tr = wheel_torques(0.0, 0.05, P)
    assert tr == pytest.approx(0.002 / 0.03 * 0.126) and tl == pytest.approx(-tr)


def test_eq6_eq7_inverse():
    for F, tau in [(1.0, 0.0), (-0.3, 0.2), (4.0, -1.0)]:
        tl, tr = wheel_torques(F, tau, P)
        assert force_torque_from_wheels(tl, tr, P) == pytest.approx((F, tau))


def test_wheel_speeds_round_trip():
    wl, wr = wheel_speeds(0.5, 1.0, P)
    assert wl == pytest.approx((0.5 - 0.126) / 0.03) and wr == pytest.approx((0.5 + 0.126) / 0.03)
    assert body_from_wheel_speeds(wl, wr, P) == pytest.approx((0.5, 1.0))


def test_simulated_body_follows_commanded_hand_acceleration():
    """(5) -> (6)(7) -> simulated base (inverse) -> (1): the hand accelerates at u."""
    body = QbotBody.from_hand((1.0, 1.0), (0.1, 0.1), None, P)
    u = np.array([0.4, -0.2])
    dt = 1e-5
    v0 = np.array(body.hand_velocity)
    for _ in range(100):
        F, tau = force_torque(u, body.theta, body.nu, body.omega, P.mass, P.inertia, P.hand_offset)
        body.tau_l, body.tau_r = wheel_torques(F, tau, P)
        body.step(dt)
    accel = (np.array(body.hand_velocity) - v0) / (100 * dt)
    assert accel == pytest.approx(u, abs=2e-3)


finite = st.floats(-50, 50, allow_nan=False)


@given(theta=st.floats(-10, 10), nu=st.floats(-3, 3), omega=st.floats(-20, 20), ux=finite, uy=finite)
def test_commands_stay_finite(theta, nu, omega, ux, uy):
    F, tau = force_torque((ux, uy), theta, nu, omega, P.mass, P.inertia, P.hand_offset)
    tl, tr = wheel_torques(F, tau, P)
    assert all(map(math.isfinite, (F, tau, tl, tr)))
