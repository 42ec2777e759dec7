"""Simulated devices behind the runtime's ports, stepped by the lock-step world.

Every device reads the world's time from a :class:`SimClock` and its truth from a
:class:`~sim_backend.dynamics.QbotBody`; every random draw comes from a generator passed in.

``SimMocap``        OptiTrack: frames at ``rate`` with position/yaw noise, latency, drops
``SimSignalSensor`` the signal module: readings of the field at the hand point at ``rate``
``SimMotorBase``    the wheels: torques in, encoder wheel speeds out
``SimRadioChannel`` the shared air: range, loss, latency; ``endpoint()`` gives a Radio
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from qbot_runtime.config.scenario import MocapSection, RobotModelSection
from qbot_runtime.errors import PacketError
from qbot_runtime.algorithm.kinematics import brake_pair, wheel_speeds, wheel_torques
from qbot_runtime.ports import (Clock, Mocap, MotorBase, PoseSample, Radio, RadioCounters, RadioMeta,
                                SignalSample, SignalSensor, WheelSpeeds)
from qbot_runtime.algorithm.signal_model import SignalModel

from sim_backend.dynamics import QbotBody

_EPS = 1e-9


class SimClock(Clock):
    """Lock-step time: the world sets ``t``; sleeping is not needed."""

    def __init__(self, t: float = 0.0):
        self.t = t

    def now(self) -> float:
        return self.t

    def sleep_until(self, deadline: float) -> None:
        self.t = max(self.t, deadline)


class _Sampler:
    """Emits samples at a fixed rate of the world clock."""

    def __init__(self, clock: SimClock, rate: float):
        self.clock = clock
        self.period = 1.0 / rate
        self.k = 0

    def due(self):
        """Times of the samples that fell due since the last call."""
        now = self.clock.now()
        out = []
        while self.k * self.period <= now + _EPS:
            out.append(self.k * self.period)
            self.k += 1
        return out


class SimMocap(Mocap):
    def __init__(self, body: QbotBody, cfg: MocapSection, clock: SimClock, rng: np.random.Generator):
        self.body, self.cfg, self.clock, self.rng = body, cfg, clock, rng
        self.sampler = _Sampler(clock, cfg.rate)
        self.queue: deque[tuple[float, PoseSample]] = deque()
        self.frames = 0
        self.dropped = 0
        self.tracking_valid = True  #: a test can make the body untrackable

    def latest(self) -> PoseSample | None:
        cfg = self.cfg
        for t in self.sampler.due():
            if cfg.drop_probability and self.rng.random() < cfg.drop_probability:
                self.dropped += 1
                continue
            b = self.body
            x, y, yaw = b.x, b.y, b.theta
            if cfg.noise_position:
                x += cfg.noise_position * self.rng.standard_normal()
                y += cfg.noise_position * self.rng.standard_normal()
            if cfg.noise_yaw:
                yaw += cfg.noise_yaw * self.rng.standard_normal()
                yaw = math.atan2(math.sin(yaw), math.cos(yaw))
            self.queue.append((t + cfg.latency, PoseSample(t, x, y, yaw, self.tracking_valid)))
            self.frames += 1
        now = self.clock.now()
        newest = None
        while self.queue and self.queue[0][0] <= now + _EPS:
            newest = self.queue.popleft()[1]
        return newest


class SimSignalSensor(SignalSensor):
    def __init__(self, body: QbotBody, source, model: SignalModel, rate: float, clock: SimClock,
                 rng: np.random.Generator):
        self.body, self.source, self.model, self.rng = body, np.asarray(source, float), model, rng
        self.sampler = _Sampler(clock, rate)
        self.enabled = True  #: a test can silence the sensor

    def read(self) -> SignalSample | None:
        due = self.sampler.due()
        if not due or not self.enabled:
            return None
        hx, hy = self.body.hand
        d2 = (hx - self.source[0]) ** 2 + (hy - self.source[1]) ** 2
        value = float(self.model.mean_from_d2(d2)) + float(self.model.noise(self.rng))
        return SignalSample(due[-1], value)


class SimMotorBase(MotorBase):
    """``dt``: the world's step, over which :meth:`brake` applies its torques (None: a brake
    stops, as the port's default)."""

    def __init__(self, body: QbotBody, model: RobotModelSection, clock: SimClock, encoders: bool = True,
                 dt: float | None = None):
        self.body, self.model, self.clock, self.encoders = body, model, clock, encoders
        self.dt = dt
        self.commands = 0
        self.stopped = False

    def brake(self, decel: float) -> None:
        """The torques that slow the body's wheels by ``decel`` m/s^2 over the next step
        (to rest, then zero: at rest zero torque keeps it there)."""
        dt, m, body = self.dt, self.model, self.body
        if dt is None:
            self.stop()
            return
        v_l, v_r = body.wheel_linear_speeds()
        b_l, b_r = brake_pair(v_l, v_r, decel * dt)
        # the wheel torques whose (F, tau) of (1) take (nu, omega) there in one step: (6)-(7)
        dnu, domega = 0.5 * ((b_l - v_l) + (b_r - v_r)), ((b_r - v_r) - (b_l - v_l)) / m.axle_length
        tl, tr = wheel_torques(m.mass * dnu / dt, m.inertia * domega / dt, m)
        lim = m.wheel_torque_max  # what the motors can give: a brake no harder than a real base's
        body.tau_l, body.tau_r = max(-lim, min(lim, tl)), max(-lim, min(lim, tr))
        self.stopped = False

    def command(self, tau_left: float, tau_right: float) -> None:
        if not (math.isfinite(tau_left) and math.isfinite(tau_right)):
            raise ValueError("non-finite wheel torque reached the simulated base")
        self.body.tau_l, self.body.tau_r = tau_left, tau_right
        self.commands += 1
        self.stopped = False

    def stop(self) -> None:
        self.body.tau_l = self.body.tau_r = 0.0
        self.stopped = True

    def wheel_speeds(self) -> WheelSpeeds | None:
        if not self.encoders:
            return None
        wl, wr = wheel_speeds(self.body.nu, self.body.omega, self.model)
        return WheelSpeeds(self.clock.now(), wl, wr)


class SimRadioChannel:
    """Broadcast medium: a frame reaches every other endpoint within ``range``.

    A frame sent at t is delivered at t + latency, and never in the tick it was sent, so
    the order in which the world steps the robots does not matter.
    """

    MAX_PAYLOAD = 84  # one unfragmented Zigbee broadcast (docs/design.md section 6)

    def __init__(self, clock: SimClock, comm_range: float, loss: float, latency: float,
                 rng: np.random.Generator):
        self.clock, self.range, self.loss, self.latency, self.rng = clock, comm_range, loss, latency, rng
        self.endpoints: list[SimRadio] = []

    def endpoint(self, body: QbotBody, name: str) -> "SimRadio":
        ep = SimRadio(self, body, name)
        self.endpoints.append(ep)
        return ep

    def _transmit(self, sender: "SimRadio", payload: bytes) -> None:
        now = self.clock.now()
        sx, sy = sender.body.hand
        for ep in self.endpoints:
            if ep is sender:
                continue
            hx, hy = ep.body.hand
            if math.hypot(hx - sx, hy - sy) >= self.range:
                continue
            if self.loss and self.rng.random() < self.loss:
                sender.counters.dropped += 1
                continue
            ep.inbox.append((now + self.latency, now, payload, sender.name))


class SimRadio(Radio):
    def __init__(self, channel: SimRadioChannel, body: QbotBody, name: str):
        self.channel, self.body, self.name = channel, body, name
        self.inbox: deque = deque()
        self.counters = RadioCounters()

    def send(self, payload: bytes) -> None:
        if len(payload) > self.max_payload:
            raise PacketError(f"payload of {len(payload)} bytes exceeds the {self.max_payload}-byte limit")
        self.counters.sent += 1
        self.channel._transmit(self, bytes(payload))

    def poll(self):
        now = self.channel.clock.now()
        out = []
        while self.inbox and self.inbox[0][0] <= now + _EPS and self.inbox[0][1] < now - _EPS:
            _, _, payload, src = self.inbox.popleft()
            out.append((payload, RadioMeta(now, src)))
        self.counters.received += len(out)
        return out

    @property
    def max_payload(self) -> int:
        return self.channel.MAX_PAYLOAD
