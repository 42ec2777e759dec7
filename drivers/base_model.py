"""Wheel torques to wheel-speed set-points, and the serial machinery the motor bases share.

Neither the iRobot Create nor the Kobuki takes torque: both take wheel *speeds*. A speed
base is therefore two layers:

* :class:`SpeedBase` (the :class:`~qbot_runtime.ports.MotorBase` port) runs the robot
  model forward to turn the wheel torques (tau_l, tau_r) of eqs. (6)-(7) into the speeds
  the torques would produce, in :class:`WheelSetpointModel`::

      (F, tau)   = inverse of (6)-(7)               kinematics.force_torque_from_wheels
      nu        += F / m * dt                       (1), dt = time since the previous command
      omega     += tau / J * dt                     (1), on the injected clock
      v_l, v_r   = nu - omega l / 2, nu + omega l / 2

* a :class:`WheelLink` carries those set-points to the wheels and measured speeds back:
  :class:`SerialWheelLink` speaks a base's serial protocol in this process (subclassed
  by the Create and Kobuki drivers), ``drivers.base_guard.GuardLink`` hands them to a guard
  process that owns the serial port.

The wheel linear speeds are limited in two stages:

* **clamp** (at command time, in the model): if either |v_l| or |v_r| exceeds the base's
  wheel limit ``v_max``, both are scaled by the same factor, which keeps the turning radius,
  and (nu, omega) are recomputed from the clamped speeds so the integrator does not wind up
  beyond what the base can do (anti-windup). |nu| and |omega| also saturate at the robot
  model's ``v_max`` and ``omega_max``.
* **rate limit** (at send time, in the link): a writer thread sends the latest set-point at
  the base's rate (default 50 Hz), moving each wheel by at most ``accel / rate`` per send.

Following the encoders: in RUN, when the base reports measured wheel speeds, (nu, omega)
relax towards the measured values with a time constant ``follow_tau`` (s),
``x += (1 - exp(-dt / follow_tau)) (x_measured - x)``, so the integrated speeds cannot drift
away from the real ones over seconds while the base's own short lag (a few tens of ms) does
not fight the commanded acceleration. ``follow_tau = 0`` snaps to every reading; a negative
value disables following.

STOP and HOLD (the failsafe's modes) never follow the encoders:

* :meth:`SpeedBase.stop` zeroes the model and latches it (readings are ignored), and the
  link latches zero: its writer sends zero speed at once, without the ramp (a stop is not
  slowed by the acceleration limit), and then zero at the base's command rate until the next
  :meth:`SpeedBase.command`. Before this latch a stopped Kobuki kept being commanded the
  wheels' own (lagging) speed, read back from its encoders: it crept on for good.
* :meth:`SpeedBase.brake` (HOLD) brings the set-point to rest at a given deceleration, both
  wheels scaled by one factor (the turning radius kept), and holds zero until the next
  command. The link does the ramp itself (its writer, or the guard process's), past its
  ``accel`` limit (a brake is not slowed by the acceleration limit either), and the model
  decays (nu, omega) the same way, so a RUN after the HOLD integrates from the speed the
  wheels were told, not from the one before the HOLD. Encoders are not followed meanwhile.

``close()`` stops, then writes the base's shutdown bytes synchronously and closes the port.
Non-finite torques are dropped, counted (``info()["rejected_commands"]``) and stop the
wheels; no ValueError escapes. Threads of a serial link: one reader (serial reads with a
50 ms timeout, so close() returns within about that) and one writer, both daemon threads.
"""

from __future__ import annotations

import abc
import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

import serial

from qbot_runtime.clocks import MonotonicClock
from qbot_runtime.config.scenario import RobotModelSection
from qbot_runtime.device_url import DeviceURL
from qbot_runtime.errors import DeviceInitError, DeviceIOError
from qbot_runtime.algorithm.kinematics import brake_pair, force_torque_from_wheels
from qbot_runtime.ports import Clock, MotorBase, WheelSpeeds

from .serial_link import close_serial, open_serial



@dataclass(frozen=True)
class BaseLimits:
    """What a wheel-speed base can do and how the driver feeds it."""

    v_max: float  #: |wheel linear speed| limit, m/s
    accel: float  #: |wheel linear acceleration| limit, m/s^2
    rate: float = 50.0  #: set-points sent per second
    follow_tau: float = 0.25  #: s; encoder-following time constant (0 = snap, < 0 = off)
    max_dt: float = 0.05  #: s; a longer gap between commands integrates only this long

    def validate(self, where: str) -> None:
        for name in ("v_max", "accel", "rate", "max_dt"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise DeviceInitError(f"{where}: option {name}={value!r} must be a finite number > 0")
        if not math.isfinite(self.follow_tau):
            raise DeviceInitError(f"{where}: option follow_tau={self.follow_tau!r} must be finite")


def clamp_pair(v_l: float, v_r: float, limit: float) -> tuple[float, float]:
    """Scale (v_l, v_r) by one factor so that both magnitudes are <= ``limit``."""
    peak = max(abs(v_l), abs(v_r))
    if peak <= limit:
        return v_l, v_r
    k = limit / peak
    return v_l * k, v_r * k


def step_toward(current: float, target: float, max_step: float) -> float:
    """``current`` moved towards ``target`` by at most ``max_step``."""
    delta = target - current
    if delta > max_step:
        return current + max_step
    if delta < -max_step:
        return current - max_step
    return target


class WheelSetpointModel:
    """Integrates wheel torques through the robot model into wheel-speed set-points.

    Parameters
    ----------
    model : RobotModelSection
        Mass m, inertia J, axle length l, wheel radius b and wheel inertia of (6)-(7).
    clock : Clock
        dt between two commands is measured on this clock.
    limits : BaseLimits
        Wheel speed limit (clamp), ``follow_tau`` and ``max_dt``.

    Thread-safe: the caller's thread commands, the driver's threads read the target
    and feed encoder readings.
    """

    def __init__(self, model: RobotModelSection, clock: Clock, limits: BaseLimits):
        self.model, self.clock, self.limits = model, clock, limits
        self._lock = threading.Lock()
        self.nu = 0.0  #: integrated linear speed, m/s
        self.omega = 0.0  #: integrated angular speed, rad/s
        self._t_last: float | None = None
        self.commands = 0
        self.rejected = 0
        self.stopped = True  #: latched by stop(); a base stands still until commanded
        self._following = True  # encoder readings may pull (nu, omega); off in STOP and HOLD (brake)

    def command(self, tau_l: float, tau_r: float, follow: bool = True) -> bool:
        """Integrate one torque command; False (counted, model stopped) if non-finite.

        ``follow`` says whether encoder readings may pull the set-point until the next
        command (RUN: True; HOLD: False). A command releases the latch of :meth:`stop`.
        """
        try:
            tl, tr = float(tau_l), float(tau_r)
        except (TypeError, ValueError):
            tl = tr = math.nan
        if not (math.isfinite(tl) and math.isfinite(tr)):
            with self._lock:
                self.rejected += 1
            self.stop()
            return False
        m = self.model
        lim = m.wheel_torque_max
        tl, tr = max(-lim, min(lim, tl)), max(-lim, min(lim, tr))
        F, tau = force_torque_from_wheels(tl, tr, m)
        now = self.clock.now()
        with self._lock:
            dt = 0.0 if self._t_last is None else min(max(now - self._t_last, 0.0), self.limits.max_dt)
            self._t_last = now
            nu = max(-m.v_max, min(m.v_max, self.nu + F / m.mass * dt))
            omega = max(-m.omega_max, min(m.omega_max, self.omega + tau / m.inertia * dt))
            self._set_from_wheels(*clamp_pair(*self._wheels(nu, omega), self.limits.v_max))
            self.commands += 1
            self.stopped = False
            self._following = follow
        return True

    def brake(self, decel: float) -> tuple[float, float]:
        """Slow (nu, omega) at ``decel`` m/s^2 on the faster wheel since the previous call
        (both wheels by one factor), following off; returns the wheel set-points.

        The next :meth:`command` integrates from the braked speeds: they are what the link
        was told (it brakes at the same rate), so a RUN after a HOLD does not jump back to
        the speed before it."""
        now = self.clock.now()
        with self._lock:
            dt = 0.0 if self._t_last is None else min(max(now - self._t_last, 0.0), self.limits.max_dt)
            self._t_last = now
            self._set_from_wheels(*brake_pair(*self._wheels(self.nu, self.omega), decel * dt))
            self._following = False
            return clamp_pair(*self._wheels(self.nu, self.omega), self.limits.v_max)

    def stop(self) -> None:
        """Zero speed now, latched: encoder readings are ignored until the next command,
        which integrates from rest."""
        with self._lock:
            self.nu = self.omega = 0.0
            self._t_last = None
            self.stopped = True
            self._following = False

    def follow(self, v_l: float, v_r: float, dt: float) -> None:
        """Relax (nu, omega) towards measured wheel linear speeds (m/s) seen ``dt`` s apart.

        Ignored while stopped or holding (see :meth:`stop`, :meth:`command`).
        """
        tau = self.limits.follow_tau
        if tau < 0 or not (math.isfinite(v_l) and math.isfinite(v_r)):
            return
        k = 1.0 if tau == 0 else 1.0 - math.exp(-max(dt, 0.0) / tau)
        half = 0.5 * self.model.axle_length
        nu_m, omega_m = 0.5 * (v_l + v_r), (v_r - v_l) / (2.0 * half)
        with self._lock:
            if not self._following:
                return
            self.nu += k * (nu_m - self.nu)
            self.omega += k * (omega_m - self.omega)

    def target(self) -> tuple[float, float]:
        """Current wheel linear speed set-points (v_l, v_r), m/s, clamped."""
        with self._lock:
            return clamp_pair(*self._wheels(self.nu, self.omega), self.limits.v_max)

    def _wheels(self, nu: float, omega: float) -> tuple[float, float]:
        half = 0.5 * self.model.axle_length * omega
        return nu - half, nu + half

    def _set_from_wheels(self, v_l: float, v_r: float) -> None:
        self.nu = 0.5 * (v_l + v_r)
        self.omega = (v_r - v_l) / self.model.axle_length


class RateLimiter:
    """Moves a wheel-speed output towards its target by at most ``accel / rate`` per step."""

    def __init__(self, accel: float, rate: float):
        self.max_step = accel / rate
        self.output = (0.0, 0.0)

    def step(self, target: tuple[float, float]) -> tuple[float, float]:
        ol, orr = self.output
        self.output = (step_toward(ol, target[0], self.max_step), step_toward(orr, target[1], self.max_step))
        return self.output

    def brake(self, max_step: float) -> tuple[float, float]:
        """One step of a brake: the faster wheel slowed by ``max_step``, both by one factor."""
        self.output = brake_pair(*self.output, max_step)
        return self.output

    def reset(self) -> None:
        self.output = (0.0, 0.0)


class RateMeter:
    """Events per second over the last ``n`` events (``time.monotonic`` receipt times)."""

    def __init__(self, n: int = 50):
        self._t: deque[float] = deque(maxlen=n)

    def tick(self, t: float | None = None) -> None:
        self._t.append(time.monotonic() if t is None else t)

    @property
    def rate(self) -> float | None:
        if len(self._t) < 2 or self._t[-1] <= self._t[0]:
            return None
        return (len(self._t) - 1) / (self._t[-1] - self._t[0])


class WheelLink(abc.ABC):
    """Wheel-speed set-points to a base's wheels, measured wheel speeds back.

    The owner (a :class:`SpeedBase`) sets :attr:`on_speeds`, called with measured wheel
    linear speeds ``(v_l, v_r, dt)`` (m/s, over ``dt`` s) from the link's thread, and
    :attr:`on_stopped`, called with a reason when the link stopped the wheels by itself (a
    guard's command timeout).
    """

    where: str = "base"
    on_speeds: Callable[[float, float, float], None] | None = None
    on_stopped: Callable[[str], None] | None = None

    @abc.abstractmethod
    def set_speeds(self, v_l: float, v_r: float) -> None:
        """The wheel linear speed set-points (m/s, clamped); releases a stop's latch."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Zero speed now, without the ramp, held until the next :meth:`set_speeds`."""

    def brake(self, decel: float) -> None:
        """Slow the wheels to rest at ``decel`` m/s^2 (the faster wheel; both by one factor,
        past the ``accel`` ramp) and hold zero until the next :meth:`set_speeds`. A link
        that cannot ramp by itself stops."""
        self.stop()

    @abc.abstractmethod
    def info(self) -> dict:
        """What the link knows: counters, rates, base state."""

    @abc.abstractmethod
    def close(self) -> None:
        """Zero speed, the base's shutdown bytes, release the port. Idempotent."""

    @property
    @abc.abstractmethod
    def io_error(self) -> str | None:
        """Why the link failed, or None while it works."""


class SerialWheelLink(WheelLink):
    """A wheel-speed base on a serial port: a reader and a writer thread.

    Subclasses implement :meth:`_handshake` (bytes sent on open), :meth:`_speed_bytes`
    (one set-point on the wire), :meth:`_feed` (parse received bytes, call
    :meth:`_feedback` on every valid frame and :meth:`_publish` for measured speeds) and
    :meth:`_shutdown_bytes` (sent on close after zero speed).

    The writer sends, every ``1 / rate`` s, the set-point moved through the ramp; while
    stopped (from open until the first :meth:`set_speeds`, and after every :meth:`stop`)
    it sends zero, and a :meth:`stop` is sent at once, out of schedule, without the ramp.
    """

    def __init__(self, where: str, path: str, baud: int, limits: BaseLimits, timeout: float):
        limits.validate(where)
        if not (math.isfinite(timeout) and timeout > 0):
            raise DeviceInitError(f"{where}: option timeout={timeout!r} must be > 0")
        self.where, self.path, self.baud = where, path, baud
        self.limits = limits
        self.limiter = RateLimiter(limits.accel, limits.rate)
        self._target_lock = threading.Lock()
        self._target = (0.0, 0.0)
        self._stopped = True
        self._braking: float | None = None  #: m/s^2 while braking (HOLD), else None
        self._closing = threading.Event()
        self._closed = False
        self._close_lock = threading.Lock()
        self._wake = threading.Event()
        self._write_lock = threading.Lock()
        self._first = threading.Event()
        self._io_error: str | None = None
        self.feedback_rate = RateMeter()
        self.last_feedback: float | None = None  #: time.monotonic() of the newest valid frame
        self.sent = 0
        self.stops = 0
        self.brakes = 0  #: brakes begun (HOLD)
        self.last_sent: tuple[float, float] = (0.0, 0.0)
        self._ser = open_serial(path, baud, where)
        self._reader = threading.Thread(target=self._read_loop, name=f"{where} reader", daemon=True)
        self._reader.start()
        try:
            self._write(self._handshake())
        except DeviceIOError as exc:
            self._abort()
            raise DeviceInitError(str(exc)) from None
        if not self._first.wait(timeout):
            self._abort()
            raise DeviceInitError(f"{where}: no answer from the base on {path} within {timeout:g} s "
                                  f"(is it powered, and is {baud} baud right?)")
        problem = self._check_ready()
        if problem:
            self._abort()
            raise DeviceInitError(f"{where}: {problem}")
        self._writer = threading.Thread(target=self._write_loop, name=f"{where} writer", daemon=True)
        self._writer.start()

    # ---- subclass hooks -------------------------------------------------------------------
    @abc.abstractmethod
    def _handshake(self) -> bytes: ...

    @abc.abstractmethod
    def _speed_bytes(self, v_l: float, v_r: float) -> bytes: ...

    @abc.abstractmethod
    def _feed(self, data: bytes) -> None: ...

    def _shutdown_bytes(self) -> bytes:
        return b""

    @classmethod
    @abc.abstractmethod
    def zero_bytes(cls) -> bytes:
        """One command of zero wheel speed on the wire (no instance, no handshake needed)."""

    @classmethod
    def write_zero(cls, path: str, baud: int, where: str, repeat: int = 3) -> None:
        """The second path to the wheels: open ``path`` in this process and write zero speed
        ``repeat`` times (a hung guard was killed and nobody owns the port). Raises
        DeviceInitError or DeviceIOError when the port cannot be opened or written."""
        ser = open_serial(path, baud, where)
        try:
            ser.write(cls.zero_bytes() * repeat)
            ser.flush()
        except (serial.SerialException, OSError) as exc:
            raise DeviceIOError(f"{where}: writing zero to {path} failed: {exc}") from None
        finally:
            close_serial(ser)

    def _check_ready(self) -> str | None:
        """A reason the base is not usable after the first feedback, or None."""
        return None

    def _extra_info(self) -> dict:
        return {}

    # ---- WheelLink ------------------------------------------------------------------------
    @property
    def io_error(self) -> str | None:
        return self._io_error

    @property
    def stopped(self) -> bool:
        """True while zero is latched (before the first set-point and after a stop)."""
        return self._stopped

    def set_speeds(self, v_l: float, v_r: float) -> None:
        with self._target_lock:
            self._target = (float(v_l), float(v_r))
            self._stopped = False
            self._braking = None

    def brake(self, decel: float) -> None:
        decel = float(decel)
        if not (math.isfinite(decel) and decel > 0):
            self.stop()
            return
        with self._target_lock:
            if self._stopped:
                return  # zero is latched already: a brake never releases a stop
            first = self._braking is None
            self._target, self._braking = (0.0, 0.0), decel
        if first:
            self.brakes += 1
            self._wake.set()  # the first braking step now, not at the next period

    def stop(self) -> None:
        with self._target_lock:
            self._target = (0.0, 0.0)
            self._stopped = True
            self._braking = None
        self.stops += 1
        self._wake.set()  # the writer resets its ramp and sends zero at once

    def info(self) -> dict:
        out = {
            "device": self.where, "port": self.path, "baud": self.baud,
            "feedback_rate_hz": self.feedback_rate.rate, "send_rate_hz": self.limits.rate,
            "sent": self.sent, "last_sent": self.last_sent, "stopped": self._stopped, "stops": self.stops,
            "braking": self._braking is not None, "brakes": self.brakes,
            "io_error": self._io_error, "v_max": self.limits.v_max, "accel": self.limits.accel,
        }
        out.update(self._extra_info())
        return out

    def close(self) -> None:
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        self.stop()
        self._closing.set()
        self._wake.set()
        writer = getattr(self, "_writer", None)
        if writer is not None:
            writer.join(timeout=2.0)
        try:
            self._write(self._speed_bytes(0.0, 0.0) + self._shutdown_bytes())
            self._ser.flush()
        except (DeviceIOError, serial.SerialException, OSError):
            pass
        self.last_sent = (0.0, 0.0)
        self._abort()

    # ---- internals ------------------------------------------------------------------------
    def _abort(self) -> None:
        self._closed = True
        self._closing.set()
        self._wake.set()
        if self._reader is not threading.current_thread():
            self._reader.join(timeout=2.0)
        close_serial(self._ser)

    def _write(self, data: bytes) -> None:
        if not data:
            return
        try:
            with self._write_lock:
                self._ser.write(data)
        except (serial.SerialException, OSError) as exc:
            self._io_error = self._io_error or str(exc)
            raise DeviceIOError(f"{self.where}: write to {self.path} failed: {exc}") from None

    def _read_loop(self) -> None:
        while not self._closing.is_set():
            try:
                data = self._ser.read(self._ser.in_waiting or 1)
            except (serial.SerialException, OSError, TypeError) as exc:
                if not self._closing.is_set():
                    self._io_error = self._io_error or str(exc)
                return
            if data:
                self._feed(data)

    def _write_loop(self) -> None:
        period = 1.0 / self.limits.rate
        deadline = last_write = time.monotonic()
        while not self._closing.is_set():
            woke = self._wake.wait(max(0.0, deadline - time.monotonic()))
            if self._closing.is_set():
                return
            if woke:
                self._wake.clear()
            with self._target_lock:
                target, stopped, braking = self._target, self._stopped, self._braking
            if stopped:
                self.limiter.reset()  # zero at once, no ramp down, and held
                v_l, v_r = 0.0, 0.0
            elif braking is not None:  # HOLD: down at the brake's rate, past the accel ramp, then zero held
                # by the time since the last send: a writer late for a few periods still brakes at the
                # rate (up to three periods at once), one that catches up early does not brake harder
                since = min(max(time.monotonic() - last_write, 0.0), 3.0 * period)
                v_l, v_r = self.limiter.brake(braking * since)
            else:
                v_l, v_r = self.limiter.step(target)
            try:
                self._write(self._speed_bytes(v_l, v_r))
            except DeviceIOError:
                return
            self.sent += 1
            self.last_sent = (v_l, v_r)
            now = last_write = time.monotonic()
            if woke:  # an out-of-schedule stop or brake: the next set-point one period from now
                deadline = now + period
            else:
                deadline = deadline + period if deadline + period > now else now + period

    def _feedback(self) -> None:
        """Called by subclasses on every valid feedback frame."""
        now = time.monotonic()
        self.feedback_rate.tick(now)
        self.last_feedback = now
        self._first.set()

    def _publish(self, v_l: float, v_r: float, dt: float) -> None:
        """Measured wheel linear speeds (m/s) over ``dt`` s, to the owner."""
        callback = self.on_speeds
        if callback is not None:
            callback(v_l, v_r, dt)


class SpeedBase(MotorBase):
    """The :class:`~qbot_runtime.ports.MotorBase` port of a wheel-speed base.

    Parameters
    ----------
    link : WheelLink
        Where the set-points go (the base's serial protocol, or a guard process).
    robot_model : RobotModelSection
        The model the torques are integrated through.
    clock : Clock, optional
        dt between commands and the time stamps of wheel speeds; monotonic by default.
    limits : BaseLimits
        ``v_max`` (clamp), ``follow_tau``, ``max_dt``.
    follow : bool
        Whether measured speeds are real encoder readings worth following (RUN only).

    Concrete drivers set :attr:`link_class` and implement :meth:`url_options` (the
    validated options of a URL, checked before any device opens) and :meth:`settings`.
    """

    kind = "base"
    link_class: type[SerialWheelLink] | None = None

    def __init__(self, link: WheelLink, robot_model: RobotModelSection, clock: Clock | None,
                 limits: BaseLimits, follow: bool):
        self.link = link
        self.where = link.where
        self.robot_model = robot_model
        self.clock = clock if clock is not None else MonotonicClock()
        self.limits = limits
        self.model = WheelSetpointModel(robot_model, self.clock, limits)
        self._follow = follow
        self._speeds_lock = threading.Lock()
        self._speeds: WheelSpeeds | None = None
        self._speeds_new = False
        self.last_feedback_t: float | None = None  #: self.clock time of the newest reading
        self.link_stop_count = 0  #: times the link stopped the wheels by itself (a guard's timeout)
        self.link_stops: deque[str] = deque(maxlen=100)  #: the reasons, newest last
        link.on_speeds = self._on_speeds
        link.on_stopped = self._on_link_stopped

    # ---- construction from a URL ----------------------------------------------------------
    @classmethod
    def url_options(cls, url: DeviceURL) -> dict:
        """The keyword options of ``url`` for :attr:`link_class`, validated (DeviceInitError)."""
        raise NotImplementedError

    @classmethod
    def settings(cls, options: dict) -> tuple[BaseLimits, bool]:
        """(limits, follow) for the options of :meth:`url_options`."""
        raise NotImplementedError

    @staticmethod
    def common_options(url: DeviceURL, known, bauds, baud: int, v_max: float, v_top: float) -> dict:
        """The options every serial speed base has, validated: ``baud`` (one of ``bauds``),
        ``timeout``, ``v_max`` (at most ``v_top``), ``accel``, ``rate``, ``follow_tau``."""
        url.check_options(known)
        if not url.path or url.path == "/":
            raise DeviceInitError(f"{url.text}: no serial device path (e.g. {url.scheme}:///dev/ttyUSB0)")
        baud = url.option("baud", baud, int)
        if baud not in bauds:
            raise DeviceInitError(f"{url.text}: option baud={baud} must be one of {', '.join(map(str, bauds))}")
        return {"baud": baud,
                "timeout": url.number("timeout", 1.0, 0.0, 60.0),
                "v_max": url.number("v_max", v_max, 0.01, v_top, lo_open=False),
                "accel": url.number("accel", 1.0, 0.05, 20.0, lo_open=False),
                "rate": url.number("rate", 50.0, 5.0, 200.0, lo_open=False),
                "follow_tau": url.number("follow_tau", 0.25, -1.0, 10.0, lo_open=False)}

    @classmethod
    def open_link(cls, url: DeviceURL) -> SerialWheelLink:
        """Open only the serial link of ``url`` (what a guard process owns)."""
        opts = cls.url_options(url)
        return cls.link_class(url.path, where=url.text, **opts)

    @classmethod
    def from_url(cls, url: DeviceURL, robot_model: RobotModelSection | None = None,
                 clock: Clock | None = None) -> "SpeedBase":
        opts = cls.url_options(url)
        limits, follow = cls.settings(opts)
        link = cls.link_class(url.path, where=url.text, **opts)
        return cls(link, robot_model if robot_model is not None else RobotModelSection(), clock, limits, follow)

    # ---- MotorBase ------------------------------------------------------------------------
    def command(self, tau_left: float, tau_right: float) -> None:
        """Integrate the wheel torques into the set-point the link sends next; never waits.

        Non-finite torques are dropped, counted and stop the wheels. Raises DeviceIOError
        once the link has failed.
        """
        self._drive(tau_left, tau_right, self._follow)

    def brake(self, decel: float) -> None:
        """HOLD: to rest at ``decel`` m/s^2 and zero held, ramped by the link itself (so a
        frozen caller does not stop the ramp), the model decaying alike; never waits."""
        self._raise_if_failed()
        self.model.brake(decel)
        self.link.brake(decel)

    def _drive(self, tau_left, tau_right, follow: bool) -> None:
        self._raise_if_failed()
        if self.model.command(tau_left, tau_right, follow=follow):
            self.link.set_speeds(*self.model.target())
        else:
            self.link.stop()

    def stop(self) -> None:
        """Zero the set-point and the ramp now, latched: zero is held until the next command."""
        self.model.stop()
        self.link.stop()

    def wheel_speeds(self) -> WheelSpeeds | None:
        """Newest measured wheel angular speeds (rad/s) not yet returned, or None."""
        self._raise_if_failed()
        with self._speeds_lock:
            if not self._speeds_new:
                return None
            self._speeds_new = False
            return self._speeds

    def feedback_age(self, now: float) -> float | None:
        """Seconds since the newest wheel reading on this base's clock, None before the first."""
        t = self.last_feedback_t
        return None if t is None else now - t

    def info(self) -> dict:
        """Preflight facts: the link's, and the model's counters."""
        out = dict(self.link.info())
        out.update({"commands": self.model.commands, "rejected_commands": self.model.rejected,
                    "model_stopped": self.model.stopped, "link_stop_count": self.link_stop_count,
                    "link_stops": list(self.link_stops)})
        return out

    def close(self) -> None:
        """Send zero speed and the shutdown bytes, stop the threads, close the port. Idempotent."""
        self.model.stop()
        self.link.close()

    # ---- internals ------------------------------------------------------------------------
    def _raise_if_failed(self) -> None:
        why = self.link.io_error
        if why is not None:
            raise DeviceIOError(f"{self.where}: link to the base failed: {why}")

    def _on_speeds(self, v_l: float, v_r: float, dt: float) -> None:
        r = self.robot_model.wheel_radius
        now = self.clock.now()
        sample = WheelSpeeds(now, v_l / r, v_r / r)
        with self._speeds_lock:
            self._speeds, self._speeds_new = sample, True
            self.last_feedback_t = now
        if self._follow:
            self.model.follow(v_l, v_r, dt)

    def _on_link_stopped(self, reason: str) -> None:
        self.model.stop()  # the next command integrates from rest, not from before the stall
        self.link_stops.append(reason)
        self.link_stop_count += 1

    def rearm(self) -> None:
        """The operator's restart after a STOP: a link that stopped the wheels by itself (a
        guard's timeout) and latched takes set-points again. A no-op for links that do not latch."""
        fn = getattr(self.link, "rearm", None)
        if fn is not None:
            fn()
