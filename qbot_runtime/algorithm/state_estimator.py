"""The robot's own state (r, theta, nu, omega) from mocap poses and wheel speeds.

The paper's hardware gets its state from OptiTrack. Mocap frames arrive at their own rate
(120 Hz by default), late, and sometimes not at all; the control loop runs at 1 kHz.

``direct``
    the latest valid pose as it is; nu and omega from the wheel encoders, or, for a base
    without encoders, from the difference of the last two poses.
``kalman``
    a :class:`filterpy.kalman.KalmanFilter` on s = (x, y, theta, vx, vy, omega) with a
    white-acceleration constant-velocity model, predicted every tick, updated by each pose
    (x, y, theta; theta unwrapped against the prediction) and each wheel reading
    (vx, vy, omega = nu cos theta, nu sin theta, omega). Between frames it bridges with the
    prediction; nu = vx cos theta + vy sin theta.

Both report ``age``, the time since the last valid pose, which the failsafes use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from qbot_runtime.config.scenario import EstimatorSection, RobotModelSection
from qbot_runtime.algorithm.kinematics import body_from_wheel_speeds
from qbot_runtime.ports import PoseSample, WheelSpeeds


@dataclass
class BodyState:
    x: float
    y: float
    theta: float
    nu: float
    omega: float


def wrap(angle: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    return math.atan2(math.sin(angle), math.cos(angle))


def _usable(wheels: WheelSpeeds | None) -> WheelSpeeds | None:
    if wheels is None or not (math.isfinite(wheels.left) and math.isfinite(wheels.right)):
        return None
    return wheels


class DirectEstimator:
    """Latest pose as it is, speeds from the wheels (or pose differences)."""

    def __init__(self, model: RobotModelSection):
        self.model = model
        self.state: BodyState | None = None
        self.last_pose: PoseSample | None = None
        self.have_wheels = False
        self.pose_t = -math.inf

    def initialise(self, state: BodyState, t: float) -> None:
        self.state = BodyState(state.x, state.y, state.theta, state.nu, state.omega)
        self.pose_t = t

    def step(self, t: float, pose: PoseSample | None, wheels: WheelSpeeds | None) -> BodyState | None:
        wheels = _usable(wheels)
        if wheels is not None:
            self.have_wheels = True
        if pose is not None and pose.valid and all(map(math.isfinite, (pose.x, pose.y, pose.yaw))):
            prev = self.last_pose
            if self.state is None:
                self.state = BodyState(pose.x, pose.y, pose.yaw, 0.0, 0.0)
            s = self.state
            if not self.have_wheels and prev is not None and pose.t > prev.t:
                dt = pose.t - prev.t
                dx, dy = pose.x - prev.x, pose.y - prev.y
                s.nu = (dx * math.cos(pose.yaw) + dy * math.sin(pose.yaw)) / dt
                s.omega = wrap(pose.yaw - prev.yaw) / dt
            s.x, s.y, s.theta = pose.x, pose.y, pose.yaw
            self.last_pose = pose
            self.pose_t = pose.t
        if wheels is not None and self.state is not None:
            self.state.nu, self.state.omega = body_from_wheel_speeds(wheels.left, wheels.right, self.model)
        return self.state

    def age(self, t: float) -> float:
        return t - self.pose_t


class KalmanEstimator:
    """filterpy Kalman filter over pose and wheel speeds (see the module docstring)."""

    def __init__(self, cfg: EstimatorSection, model: RobotModelSection):
        from filterpy.kalman import KalmanFilter

        self.cfg = cfg
        self.model = model
        kf = KalmanFilter(dim_x=6, dim_z=3)
        kf.P = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
        self.kf = kf
        self.H_pose = np.hstack([np.eye(3), np.zeros((3, 3))])
        self.H_vel = np.hstack([np.zeros((3, 3)), np.eye(3)])
        self.R_pose = np.diag([cfg.position_noise**2, cfg.position_noise**2, cfg.yaw_noise**2])
        wn = cfg.wheel_speed_noise
        self.R_vel = np.diag([wn**2, wn**2, (2.0 * wn / model.axle_length) ** 2])
        self._F = np.eye(6)
        self._Q = np.zeros((6, 6))
        self._dt = None
        self.t: float | None = None
        self.started = False
        self.pose_t = -math.inf

    def initialise(self, state: BodyState, t: float) -> None:
        c, s = math.cos(state.theta), math.sin(state.theta)
        self.kf.x = np.array([state.x, state.y, state.theta, state.nu * c, state.nu * s, state.omega]).reshape(6, 1)
        self.kf.P = np.diag([1e-4, 1e-4, 1e-4, 1e-2, 1e-2, 1e-2])
        self.t = t
        self.started = True
        self.pose_t = t

    def _matrices(self, dt: float):
        if dt != self._dt:
            F = np.eye(6)
            F[0, 3] = F[1, 4] = F[2, 5] = dt
            q = np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
            Q = np.zeros((6, 6))
            for axis, density in ((0, self.cfg.accel_noise), (1, self.cfg.accel_noise), (2, self.cfg.yaw_accel_noise)):
                idx = [axis, axis + 3]
                Q[np.ix_(idx, idx)] = q * density**2
            self._F, self._Q, self._dt = F, Q, dt
        return self._F, self._Q

    def step(self, t: float, pose: PoseSample | None, wheels: WheelSpeeds | None) -> BodyState | None:
        wheels = _usable(wheels)
        valid = pose is not None and pose.valid and all(map(math.isfinite, (pose.x, pose.y, pose.yaw)))
        if not self.started:
            if not valid:
                return None
            self.initialise(BodyState(pose.x, pose.y, pose.yaw, 0.0, 0.0), t)
            self.kf.P = np.diag([self.cfg.position_noise**2] * 2 + [self.cfg.yaw_noise**2] + [1.0, 1.0, 1.0])
        kf = self.kf
        dt = t - self.t
        if dt > 0:
            F, Q = self._matrices(round(dt, 9))
            kf.predict(F=F, Q=Q)
            self.t = t
        if valid:
            yaw = float(kf.x[2, 0]) + wrap(pose.yaw - float(kf.x[2, 0]))  # unwrap against the prediction
            kf.update(np.array([[pose.x], [pose.y], [yaw]]), R=self.R_pose, H=self.H_pose)
            self.pose_t = pose.t
        if wheels is not None:
            nu, omega = body_from_wheel_speeds(wheels.left, wheels.right, self.model)
            th = float(kf.x[2, 0])
            kf.update(np.array([[nu * math.cos(th)], [nu * math.sin(th)], [omega]]), R=self.R_vel, H=self.H_vel)
        x = kf.x[:, 0]
        th = float(x[2])
        return BodyState(float(x[0]), float(x[1]), th,
                         float(x[3] * math.cos(th) + x[4] * math.sin(th)), float(x[5]))

    def age(self, t: float) -> float:
        return t - self.pose_t


def make_estimator(cfg: EstimatorSection, model: RobotModelSection):
    if cfg.mode == "kalman":
        return KalmanEstimator(cfg, model)
    return DirectEstimator(model)
