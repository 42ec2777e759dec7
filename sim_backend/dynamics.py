"""The Qbot's dynamics, eq. (1), driven by wheel torques.

    d/dt (r_x, r_y, theta, nu, omega) = (nu cos theta, nu sin theta, omega, F/m, tau/J)   (1)

The base receives wheel torques (tau_l, tau_r); (F, tau) follow from inverting (6)-(7).
Integration is semi-implicit Euler (speeds first, then the pose with the new speeds) at the
world's dt; |nu| and |omega| saturate at the base's limits (Table 1: |v| <= 3 m/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from qbot_runtime.config.scenario import RobotModelSection
from qbot_runtime.algorithm.kinematics import body_velocity, force_torque_from_wheels, hand_position, hand_velocity


@dataclass
class QbotBody:
    x: float
    y: float
    theta: float
    nu: float
    omega: float
    model: RobotModelSection
    tau_l: float = 0.0
    tau_r: float = 0.0
    #: wheel linear speed set-points (m/s) of a speed-controlled base (Create, Kobuki);
    #: None = torque-driven, as eq. (1)
    wheel_targets: tuple[float, float] | None = None
    wheel_accel_max: float = 1.5  #: m/s^2, how fast a speed-controlled base tracks its set-points

    @classmethod
    def from_hand(cls, position, velocity, heading, model: RobotModelSection) -> "QbotBody":
        """A body whose hand point starts at ``position`` moving with ``velocity``."""
        vx, vy = velocity
        if heading is None:
            heading = math.atan2(vy, vx) if (vx or vy) else 0.0
        L = model.hand_offset
        nu, omega = body_velocity(heading, vx, vy, L)
        return cls(position[0] - L * math.cos(heading), position[1] - L * math.sin(heading),
                   heading, nu, omega, model)

    def set_wheel_targets(self, left: float, right: float) -> None:
        """Speed control: the base's own loop drives each wheel toward ``left``, ``right`` m/s."""
        self.wheel_targets = (float(left), float(right))

    def wheel_linear_speeds(self) -> tuple[float, float]:
        half = 0.5 * self.model.axle_length * self.omega
        return self.nu - half, self.nu + half

    def step(self, dt: float) -> None:
        m = self.model
        if self.wheel_targets is None:
            F, tau = force_torque_from_wheels(self.tau_l, self.tau_r, m)
            nu, omega = self.nu + F / m.mass * dt, self.omega + tau / m.inertia * dt
        else:
            dv = self.wheel_accel_max * dt
            cl, cr = self.wheel_linear_speeds()
            tl, tr = self.wheel_targets
            vl = cl + max(-dv, min(dv, tl - cl))
            vr = cr + max(-dv, min(dv, tr - cr))
            nu, omega = 0.5 * (vl + vr), (vr - vl) / m.axle_length
        self.nu = max(-m.v_max, min(m.v_max, nu))
        self.omega = max(-m.omega_max, min(m.omega_max, omega))
        self.x += self.nu * math.cos(self.theta) * dt
        self.y += self.nu * math.sin(self.theta) * dt
        self.theta = math.atan2(math.sin(self.theta + self.omega * dt), math.cos(self.theta + self.omega * dt))

    @property
    def hand(self) -> tuple[float, float]:
        return hand_position(self.x, self.y, self.theta, self.model.hand_offset)

    @property
    def hand_velocity(self) -> tuple[float, float]:
        return hand_velocity(self.theta, self.nu, self.omega, self.model.hand_offset)
