"""The hand-position transform and the torques of a Qbot, eqs. (3)-(7).

State of robot i: centre r_i, heading theta_i, linear speed nu_i, angular speed omega_i.
The "hand" point lies L ahead of the centre, perpendicular to the wheel axis (Lawton,
Beard, Young 2003), and obeys a double integrator dx/dt = v, dv/dt = u (2):

    x_i = r_i + L (cos theta, sin theta)                                        (3)
    v_i = [[cos theta, -L sin theta], [sin theta, L cos theta]] (nu, omega)     (4)
    I_i = (F, tau) = A^-1 (u_i - b)                                             (5)
        A = [[cos/m, -L sin/J], [sin/m, L cos/J]]
        b = (-nu omega sin - L omega^2 cos, nu omega cos - L omega^2 sin)
    tau_l = J_w / b_w (F/m - tau l / (2J))                                      (6)
    tau_r = J_w / b_w (F/m + tau l / (2J))                                      (7)

(b_w is the wheel radius, l the axle length.) Applying (5) to the dynamics (1) gives
exactly dv_i/dt = u_i, which the tests check.
"""

from __future__ import annotations

import math

from qbot_runtime.config.scenario import RobotModelSection


def hand_position(rx: float, ry: float, theta: float, L: float) -> tuple[float, float]:
    """Eq. (3)."""
    return rx + L * math.cos(theta), ry + L * math.sin(theta)


def centre_from_hand(hx: float, hy: float, theta: float, L: float) -> tuple[float, float]:
    """Inverse of (3)."""
    return hx - L * math.cos(theta), hy - L * math.sin(theta)


def hand_velocity(theta: float, nu: float, omega: float, L: float) -> tuple[float, float]:
    """Eq. (4)."""
    c, s = math.cos(theta), math.sin(theta)
    return c * nu - L * s * omega, s * nu + L * c * omega


def body_velocity(theta: float, vx: float, vy: float, L: float) -> tuple[float, float]:
    """Inverse of (4): (nu, omega) from the hand velocity (the matrix has det L)."""
    c, s = math.cos(theta), math.sin(theta)
    return c * vx + s * vy, (-s * vx + c * vy) / L


def force_torque(u, theta: float, nu: float, omega: float, m: float, J: float, L: float) -> tuple[float, float]:
    """Eq. (5): the force F and torque tau that give the hand acceleration ``u``.

    A^-1 = [[m cos, m sin], [-J sin / L, J cos / L]] (det A = L / (m J)).
    """
    c, s = math.cos(theta), math.sin(theta)
    bx = -nu * omega * s - L * omega * omega * c
    by = nu * omega * c - L * omega * omega * s
    ex, ey = u[0] - bx, u[1] - by
    return m * (c * ex + s * ey), J / L * (-s * ex + c * ey)


def wheel_torques(F: float, tau: float, p: RobotModelSection) -> tuple[float, float]:
    """Eqs. (6) and (7): (tau_l, tau_r)."""
    k = p.wheel_inertia / p.wheel_radius
    lin = F / p.mass
    ang = tau * p.axle_length / (2.0 * p.inertia)
    return k * (lin - ang), k * (lin + ang)


def force_torque_from_wheels(tau_l: float, tau_r: float, p: RobotModelSection) -> tuple[float, float]:
    """Inverse of (6)-(7): (F, tau) from the wheel torques (what the simulated base applies)."""
    k = p.wheel_radius / p.wheel_inertia
    lin = 0.5 * k * (tau_l + tau_r)  # F / m
    ang = 0.5 * k * (tau_r - tau_l)  # tau l / (2 J)
    return lin * p.mass, ang * 2.0 * p.inertia / p.axle_length


def brake_pair(v_l: float, v_r: float, max_step: float) -> tuple[float, float]:
    """Wheel linear speeds (v_l, v_r) slowed by one factor so that the faster wheel loses
    ``max_step`` (m/s), or zero when it is that slow already: braking keeps the path's
    curvature (the failsafe's HOLD)."""
    peak = max(abs(v_l), abs(v_r))
    if not peak > max_step:
        return 0.0, 0.0
    k = (peak - max_step) / peak
    return v_l * k, v_r * k


def wheel_speeds(nu: float, omega: float, p: RobotModelSection) -> tuple[float, float]:
    """Differential drive: wheel angular speeds (left, right) in rad/s from (nu, omega)."""
    half = 0.5 * p.axle_length * omega
    return (nu - half) / p.wheel_radius, (nu + half) / p.wheel_radius


def body_from_wheel_speeds(w_l: float, w_r: float, p: RobotModelSection) -> tuple[float, float]:
    """(nu, omega) from wheel angular speeds (left, right) in rad/s."""
    vl, vr = w_l * p.wheel_radius, w_r * p.wheel_radius
    return 0.5 * (vl + vr), (vr - vl) / p.axle_length
