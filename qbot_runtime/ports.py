"""The ports: the only things the runtime talks to (docs/design.md section 3).

Each port is a small abstract class with one I/O concern, usable as a context manager, and
never blocking the control loop. Real drivers (``drivers/``) and simulated devices
(``sim_backend/``) implement them; :mod:`qbot_runtime` never imports either.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field


@dataclass(frozen=True)
class PoseSample:
    """A planar pose of the robot's centre from motion capture."""

    t: float  #: time the pose was measured (the runtime's clock), s
    x: float
    y: float
    yaw: float
    valid: bool = True  #: tracking-valid flag of the mocap system


@dataclass(frozen=True)
class SignalSample:
    """One signal-strength reading o_r."""

    t: float
    value: float


@dataclass(frozen=True)
class WheelSpeeds:
    """Wheel angular speeds from the base's encoders, rad/s."""

    t: float
    left: float
    right: float


@dataclass(frozen=True)
class RadioMeta:
    """What the radio knows about a received frame."""

    t: float  #: receive time, s
    source: str = ""  #: link-layer source address, if any
    rssi: float | None = None


class _Port(abc.ABC):
    """What every device port has besides its I/O: how a driver is built from a URL, what it
    reports to ``qbot preflight``, and how it is released."""

    @classmethod
    def from_url(cls, url, **context) -> "_Port":
        """Open the device named by a parsed URL (:class:`~qbot_runtime.device_url.DeviceURL`).

        ``context`` holds what the runtime passes to every driver of the port's kind (a
        ``clock``; a base's ``robot_model``); a driver ignores what it does not need. A driver
        that can check its options without opening anything also defines ``check_url(url)``
        or ``url_options(url)``, which ``qbot run`` calls before any device opens.
        """
        raise NotImplementedError(f"{cls.__name__} cannot be opened by URL")

    def info(self) -> dict:
        """What the device says about itself for ``qbot preflight`` (versions, rates,
        counters); empty by default."""
        return {}

    def close(self) -> None:  # noqa: B027 - optional for simple devices
        """Release the device. Idempotent."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Clock(abc.ABC):
    """Monotonic time of the runtime."""

    @abc.abstractmethod
    def now(self) -> float:
        """Seconds on a monotonic clock."""

    @abc.abstractmethod
    def sleep_until(self, deadline: float) -> None:
        """Return at or after ``deadline`` (returns at once if it has passed)."""


class Mocap(_Port):
    """Latest planar pose of this robot."""

    @abc.abstractmethod
    def latest(self) -> PoseSample | None:
        """The newest pose not yet returned, or None when no new frame arrived."""


class SignalSensor(_Port):
    """Signal-strength readings."""

    @abc.abstractmethod
    def read(self) -> SignalSample | None:
        """The newest reading not yet returned, or None when no new sample arrived."""


class MotorBase(_Port):
    """The wheels."""

    @abc.abstractmethod
    def command(self, tau_left: float, tau_right: float) -> None:
        """Apply wheel torques (N m); finite, already clamped by the caller."""

    def brake(self, decel: float) -> None:
        """HOLD: bring the wheels to rest at ``decel`` m/s^2 (the faster wheel; both slowed
        by one factor, so the path's curvature is kept) and hold them at zero until the next
        :meth:`command`; called every tick while the HOLD lasts. By default :meth:`stop`
        (zero at once: never gentler than asked)."""
        self.stop()

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop the wheels now and keep them stopped until the next command."""

    def wheel_speeds(self) -> WheelSpeeds | None:
        """Newest encoder reading, or None if the base has no encoders / nothing new."""
        return None

    def rearm(self) -> None:  # noqa: B027 - optional
        """The operator's restart after a STOP (a base whose guard latched takes commands
        again); nothing for a base without a latch."""


@dataclass
class RadioCounters:
    sent: int = 0
    received: int = 0
    dropped: int = 0  #: frames the radio itself dropped (queue full, tx failure)
    errors: dict = field(default_factory=dict)


class Radio(_Port):
    """A broadcast radio that never makes the caller wait."""

    counters: RadioCounters

    @abc.abstractmethod
    def send(self, payload: bytes) -> None:
        """Queue one broadcast frame and return at once. PacketError if oversize."""

    @abc.abstractmethod
    def poll(self) -> list[tuple[bytes, RadioMeta]]:
        """Every frame received since the last poll, oldest first; never blocks.

        A driver may take ``poll(limit=n)``: then at most ``n`` frames are returned and the
        rest stay queued in the driver, whose own bounds drop and count a flood
        (:class:`~qbot_runtime.runtime.node.RobotNode` passes its per-tick budget)."""

    @property
    @abc.abstractmethod
    def max_payload(self) -> int:
        """Largest payload in bytes one frame carries."""
