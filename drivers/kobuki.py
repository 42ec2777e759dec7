"""Yujin Kobuki motor base: the Qbot 2's base.

URL: ``kobuki:///dev/ttyUSB0`` with options

===============  ========  =============================================================
``baud``         115200    serial speed, 8N1
``timeout``      1.0       s to wait for the first feedback packet on open
``v_max``        0.7       |wheel speed| limit, m/s
``accel``        1.0       |wheel acceleration| limit of the set-point ramp, m/s^2
``rate``         50        Base Control commands per second
``wheelbase``    0.230     m, the wheel separation the firmware uses to turn
                           (speed, radius) back into wheel speeds
``ticks_per_m``  11724.41  encoder ticks per metre of wheel travel (Yujin)
``follow_tau``   0.25      s, encoder following, see :mod:`drivers.base_model`
===============  ========  =============================================================

Wire format (Kobuki protocol specification; multi-byte values little-endian)::

    0xAA 0x55 len [sub-id, sub-len, data...]... checksum

``len`` counts the payload bytes (the sub-payloads); ``checksum`` is the XOR of ``len``
and every payload byte. Commands sent: Base Control, sub-id 1, sub-len 4,
``int16 speed (mm/s), int16 radius (mm)``. Feedback, streamed by the base every 20 ms
(50 Hz): Basic Sensor Data, sub-id 1, sub-len 15: ``uint16 timestamp (ms, wrapping),
uint8 bumper, uint8 wheel drop, uint8 cliff, uint16 left encoder, uint16 right encoder,
int8 left PWM, int8 right PWM, uint8 buttons, uint8 charger, uint8 battery (0.1 V),
uint8 over-current``. Other sub-payloads are skipped by their length. A packet whose
checksum fails or whose sub-payload lengths do not add up to ``len`` is dropped and
counted; the search resumes one byte after its header.

Wheel speeds to (speed, radius), as the Kobuki docs do it (b = ``wheelbase``):

* equal wheel speeds (straight): ``radius = 0, speed = v``
* opposite wheel speeds (pure rotation): ``radius = +1`` (counter-clockwise) or ``-1``,
  ``speed = |v_r - v_l| / 2`` (= b |omega| / 2); the firmware drives
  ``v_l = -radius * speed, v_r = radius * speed``
* otherwise ``radius = b/2 (v_r + v_l) / (v_r - v_l)`` (= v / omega) and ``speed`` is the
  speed of the outer wheel (the larger one for v >= 0, the smaller for v < 0); a radius
  beyond int16 is sent as straight, one below 1.5 mm as pure rotation. The radius has
  1 mm resolution, so the inner wheel is off by up to 0.5 mm x speed b / (|r| + b/2)^2
  and a near-spin command loses up to 1.5 mm x |omega| of forward speed.

Measured speeds come from encoder deltas between consecutive feedback packets (uint16
wraparound handled) over the base's own timestamp delta.
"""

from __future__ import annotations

import struct

from qbot_runtime.device_url import DeviceURL
from qbot_runtime.errors import DeviceInitError

from qbot_runtime.comm.framing import ResyncParser

from .base_model import BaseLimits, SerialWheelLink, SpeedBase

HEADER = b"\xaa\x55"
BASE_CONTROL = 1
BASIC_SENSOR_DATA = 1
BASIC_SENSOR_FMT = struct.Struct("<HBBBHHbbBBBB")  # 15 bytes
TICKS_PER_M = 11724.41
INT16_MAX = 32767


def checksum(body: bytes) -> int:
    """XOR of ``len`` and the payload bytes (everything after the two header bytes)."""
    cs = 0
    for b in body:
        cs ^= b
    return cs


def packet(payload: bytes) -> bytes:
    """``0xAA 0x55 len payload checksum``."""
    if len(payload) > 255:
        raise ValueError("Kobuki payload longer than 255 bytes")
    body = bytes([len(payload)]) + payload
    return HEADER + body + bytes([checksum(body)])


def base_control(speed_mm: int, radius_mm: int) -> bytes:
    """The Base Control sub-payload: ``1, 4, int16 speed, int16 radius``."""
    return struct.pack("<BBhh", BASE_CONTROL, 4, speed_mm, radius_mm)


def speed_radius(v_left: float, v_right: float, wheelbase: float = 0.230) -> tuple[int, int]:
    """(speed mm/s, radius mm) for wheel linear speeds in m/s (see the module docstring)."""
    vl, vr = v_left * 1000.0, v_right * 1000.0
    clamp = lambda x: max(-INT16_MAX, min(INT16_MAX, int(round(x))))  # noqa: E731
    if round(vl) == round(vr):
        return clamp(0.5 * (vl + vr)), 0
    if round(vl) == -round(vr):
        return clamp(0.5 * abs(vr - vl)), (1 if vr > vl else -1)
    radius = 0.5 * wheelbase * 1000.0 * (vr + vl) / (vr - vl)
    if abs(radius) > INT16_MAX:
        return clamp(0.5 * (vl + vr)), 0
    if abs(radius) < 1.5:
        return clamp(0.5 * abs(vr - vl)), (1 if vr > vl else -1)
    speed = max(vl, vr) if vl + vr >= 0 else min(vl, vr)
    return clamp(speed), int(round(radius))


def wheels_from_speed_radius(speed: int, radius: int, wheelbase: float = 0.230) -> tuple[float, float]:
    """What the firmware does with (speed, radius): wheel linear speeds (m/s, left, right)."""
    if radius == 0:
        return speed / 1000.0, speed / 1000.0
    if radius in (1, -1):
        return -radius * speed / 1000.0, radius * speed / 1000.0
    half = 0.5 * wheelbase * 1000.0
    r = abs(radius)
    inner = speed * (r - half) / (r + half)
    if radius > 0:
        return inner / 1000.0, speed / 1000.0
    return speed / 1000.0, inner / 1000.0


def sub_payloads(payload: bytes) -> list[tuple[int, bytes]] | None:
    """Split a payload into (sub-id, data); None if the lengths do not add up."""
    out, pos = [], 0
    while pos < len(payload):
        if pos + 2 > len(payload):
            return None
        sid, n = payload[pos], payload[pos + 1]
        if pos + 2 + n > len(payload):
            return None
        out.append((sid, bytes(payload[pos + 2:pos + 2 + n])))
        pos += 2 + n
    return out or None


class KobukiPacketParser(ResyncParser):
    """Complete, checksummed, well-formed Kobuki packets (:mod:`qbot_runtime.comm.framing`);
    each packet comes out as its sub-payloads. A length below 3 or sub-payload lengths that
    do not add up are ``malformed``; the search resumes one byte after the header."""

    HEADER = HEADER
    head_bytes = 3
    length_counter = "malformed"

    @property
    def packets(self) -> int:
        return self.frames

    def _frame_length(self, buf, i):
        n = buf[i + 2]
        return n + 4 if n >= 3 else None

    def _check(self, frame: bytes):
        body = frame[2:]  # len, payload, checksum
        if checksum(body):
            return "bad_checksum"
        subs = sub_payloads(body[1:-1])
        return "malformed" if subs is None else subs


BAUDS = (9600, 19200, 38400, 57600, 115200, 230400)
OPTIONS = ("baud", "timeout", "v_max", "accel", "rate", "wheelbase", "ticks_per_m", "follow_tau")


class KobukiLink(SerialWheelLink):
    """The Kobuki's serial protocol: Base Control out, Basic Sensor Data in (module docstring)."""

    def __init__(self, path: str, *, baud: int = 115200, timeout: float = 1.0, v_max: float = 0.7,
                 accel: float = 1.0, rate: float = 50.0, wheelbase: float = 0.230,
                 ticks_per_m: float = TICKS_PER_M, follow_tau: float = 0.25, where: str | None = None):
        where = where or f"kobuki://{path}"
        for name, value in (("wheelbase", wheelbase), ("ticks_per_m", ticks_per_m)):
            if not value > 0:
                raise DeviceInitError(f"{where}: option {name}={value!r} must be > 0")
        self.wheelbase, self.ticks_per_m = wheelbase, ticks_per_m
        self.parser = KobukiPacketParser()
        self.sensors: dict | None = None
        self._prev: tuple[int, int, int] | None = None  # timestamp, left, right
        limits = BaseLimits(v_max=v_max, accel=accel, rate=rate, follow_tau=follow_tau)
        super().__init__(where, path, baud, limits, timeout)

    def _handshake(self) -> bytes:
        return packet(base_control(0, 0))

    def _speed_bytes(self, v_l: float, v_r: float) -> bytes:
        return packet(base_control(*speed_radius(v_l, v_r, self.wheelbase)))

    @classmethod
    def zero_bytes(cls) -> bytes:
        return packet(base_control(0, 0))  # Base Control, speed 0: the wheels stop

    def _feed(self, data: bytes) -> None:
        for subs in self.parser.feed(data):
            for sid, body in subs:
                if sid == BASIC_SENSOR_DATA and len(body) == BASIC_SENSOR_FMT.size:
                    self._basic(BASIC_SENSOR_FMT.unpack(body))
                    self._feedback()

    def _basic(self, f) -> None:
        ts, bumper, drop, cliff, left, right, pwm_l, pwm_r, buttons, charger, battery, oc = f
        self.sensors = {"timestamp_ms": ts, "bumper": bumper, "wheel_drop": drop, "cliff": cliff,
                        "left_encoder": left, "right_encoder": right, "left_pwm": pwm_l,
                        "right_pwm": pwm_r, "buttons": buttons, "charger": charger,
                        "battery_v": battery / 10.0, "over_current": oc}
        if self._prev is not None:
            dt_ms = (ts - self._prev[0]) & 0xFFFF
            if 0 < dt_ms <= 1000:
                dl = ((left - self._prev[1] + 0x8000) & 0xFFFF) - 0x8000
                dr = ((right - self._prev[2] + 0x8000) & 0xFFFF) - 0x8000
                k = 1.0 / self.ticks_per_m / (dt_ms / 1000.0)
                self._publish(dl * k, dr * k, dt_ms / 1000.0)
        self._prev = (ts, left, right)

    def _extra_info(self) -> dict:
        s = self.sensors or {}
        return {"battery_v": s.get("battery_v"), "charger": s.get("charger"),
                "bumper": s.get("bumper"), "wheel_drop": s.get("wheel_drop"), "cliff": s.get("cliff"),
                "over_current": s.get("over_current"), "packets": self.parser.packets,
                "bad_checksum": self.parser.bad_checksum, "malformed": self.parser.malformed,
                "skipped_bytes": self.parser.skipped_bytes}


class KobukiBase(SpeedBase):
    """The Kobuki behind the MotorBase port (see the module docstring for the wire)."""

    link_class = KobukiLink

    @classmethod
    def url_options(cls, url: DeviceURL) -> dict:
        opts = cls.common_options(url, OPTIONS, BAUDS, 115200, 0.7, 0.7)
        opts["wheelbase"] = url.number("wheelbase", 0.230, 0.05, 1.0)
        opts["ticks_per_m"] = url.number("ticks_per_m", TICKS_PER_M, 100.0, 1e6, lo_open=False)
        return opts

    @classmethod
    def settings(cls, options: dict) -> tuple[BaseLimits, bool]:
        return BaseLimits(v_max=options["v_max"], accel=options["accel"], rate=options["rate"],
                          follow_tau=options["follow_tau"]), True

    @property
    def parser(self) -> KobukiPacketParser:
        return self.link.parser
