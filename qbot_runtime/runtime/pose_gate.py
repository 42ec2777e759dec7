"""Pose plausibility: a mocap pose the robot could not have reached is dropped before the estimator.

NatNet is unauthenticated UDP: a bit flipped on the way (or a spoofed server) gives a
well-formed frame with a pose metres away, and the estimator would take it. A Qbot cannot
move faster than its model's ``v_max`` nor turn faster than ``omega_max``, so a pose that
implies more, since the last pose this gate accepted, is a glitch:

    |p - p_a|           >  v_max     (1 + pose_margin) max(t - t_a, T) + slack
    |wrap(yaw - yaw_a)| >  omega_max (1 + pose_margin) max(t - t_a, T) + yaw_slack

``p_a, yaw_a, t_a`` the last accepted pose and its time (the runtime's clock: the
receive time, which a flipped bit cannot change), ``T`` the mocap's frame period (two frames
that arrive together are still a period apart in truth), ``slack = pose_slack + 6 sqrt(2)
mocap.noise_position`` (two noisy samples; likewise ``yaw_slack``). The bound grows with the
time since the last accepted pose, so a robot that truly moved while its poses were
refused (carried, or a long gap) is accepted again once the bound reaches it.

With no accepted pose yet, there is nothing to measure a speed from: the first pose must lie
inside the arena grown by twice ``geofence_margin`` (a robot further out would have
stopped at the geofence first). A plausible pose outside the arena is the robot itself out
of bounds, and the geofence's STOP takes it (the gate does not hide it).

A rejected pose is counted; :attr:`PoseGate.in_a_row` rejections in a row reach the
failsafe (``mocap_implausible``: a HOLD after ``pose_rejects``, then no valid pose for
``mocap_timeout`` is a STOP as for a silent mocap); a lone glitch among good frames is only
dropped.

Which of two streams is the truth cannot be told from the poses alone: when the rejected
poses form a track of their own (each plausible from the one before) for longer than
``mocap_timeout`` + 0.1 s, and the robot is in STOP (the caller says so: with no accepted
pose for ``mocap_timeout`` it is, latched), the gate takes that track (``reanchored`` counts
it). A new anchor therefore never moves the robot without the operator's restart; a
bit-flipped frame among good ones never forms such a track, and a stream that really moved
on (a robot carried away, Motive re-calibrated) is not refused for good. Untracked and non-finite poses are not judged here (the failsafe has its own rules
for them). Pure: no clock, no I/O.
"""

from __future__ import annotations

import math

from qbot_runtime.ports import PoseSample


class PoseGate:
    """Judges each new pose against the last accepted one (see the module docstring).

    Parameters
    ----------
    sc
        the validated scenario (``robot_model``, ``mocap``, ``arena``, ``failsafe``).
    """

    def __init__(self, sc):
        fs, m, mc, a = sc.failsafe, sc.robot_model, sc.mocap, sc.arena
        k = 1.0 + fs.pose_margin
        self.v_lim = m.v_max * k
        self.w_lim = m.omega_max * k
        self.slack = fs.pose_slack + 6.0 * math.sqrt(2.0) * mc.noise_position
        self.yaw_slack = fs.pose_yaw_slack + 6.0 * math.sqrt(2.0) * mc.noise_yaw
        self.period = 1.0 / mc.rate
        g = 2.0 * fs.geofence_margin
        self.first_box = (a.x_min - g, a.x_max + g, a.y_min - g, a.y_max + g)
        self.reanchor_after = fs.mocap_timeout + 0.1  #: s a track of rejected poses lasts before it is taken
        self.last: PoseSample | None = None  #: the last accepted pose
        self._track: PoseSample | None = None  #: the newest rejected pose
        self._track_since = 0.0  #: when the rejected poses began to agree with each other
        self.reanchored = 0  #: times a track of rejected poses was taken
        self.rejected = 0  #: poses rejected in all
        self.in_a_row = 0  #: rejections since the last accepted pose
        self.worst_speed = 0.0  #: the largest speed a rejected pose implied, m/s

    def check(self, pose: PoseSample | None, stopped: bool = False) -> PoseSample | None:
        """The new pose (a driver returns each once) if it is plausible, or not judged (None,
        untracked, non-finite); None when it is rejected. ``stopped``: the robot is in STOP
        (latched), the only state in which a track of refused poses may be taken."""
        if pose is None or not pose.valid:
            return pose
        if not (math.isfinite(pose.x) and math.isfinite(pose.y) and math.isfinite(pose.yaw) and math.isfinite(pose.t)):
            return pose
        ok, speed = self._plausible(pose, self.last)
        if not ok:
            track = self._track
            if track is None or not self._plausible(pose, track)[0]:
                self._track_since = pose.t
            self._track = pose
            if stopped and pose.t - self._track_since >= self.reanchor_after:
                self.reanchored += 1
                ok = True
        if ok:
            self.last, self.in_a_row, self._track = pose, 0, None
            return pose
        self.rejected += 1
        self.in_a_row += 1
        self.worst_speed = max(self.worst_speed, speed)
        return None

    def _plausible(self, p: PoseSample, a: PoseSample | None) -> tuple[bool, float]:
        if a is None:
            x0, x1, y0, y1 = self.first_box
            return x0 <= p.x <= x1 and y0 <= p.y <= y1, 0.0
        dt = max(p.t - a.t, self.period)
        dist = math.hypot(p.x - a.x, p.y - a.y)
        turn = abs(math.remainder(p.yaw - a.yaw, math.tau))
        ok = dist <= self.v_lim * dt + self.slack and turn <= self.w_lim * dt + self.yaw_slack
        return ok, dist / dt
