"""iRobot Create Open Interface (OI) motor base: the original Qbot's base.

URL: ``create:///dev/ttyS0?baud=57600&mode=safe`` with options

==============  =========  ==============================================================
``baud``        57600      serial speed, 8N1 (the Create's default)
``mode``        safe       OI mode to drive in: ``safe`` (131) or ``full`` (132)
``timeout``     1.0        s to wait for the first sensor-stream frame on open
``v_max``       0.5        |wheel speed| limit, m/s (the OI accepts -500..500 mm/s)
``accel``       1.0        |wheel acceleration| limit of the set-point ramp, m/s^2
``rate``        50         Drive Direct commands per second
``wheels``      requested  ``requested``: packets 41/42; ``encoders``: packets 43/44
``follow_tau``  0.25       s, encoder following (``wheels=encoders`` only), see base_model
==============  =========  ==============================================================

Wire format (Create OI specification; all multi-byte values big-endian):

* Commands: ``128`` Start (OI -> Passive), ``131`` Safe, ``132`` Full,
  ``145 Rh Rl Lh Ll`` Drive Direct (int16 right then left wheel velocity, mm/s, -500..500;
  **right first**), ``148 n id1 .. idn`` Stream, ``150 0|1`` pause/resume the stream,
  ``142 id`` Sensors (one query).
* Stream frame, every 15 ms: ``19, n, id1, data1.., id2, data2.., checksum`` where n counts
  the bytes between n and the checksum and the low byte of the sum of every byte of the
  frame, checksum included, is 0.
* Packets streamed: 35 OI mode (uint8: 0 Off, 1 Passive, 2 Safe, 3 Full), 22 voltage
  (uint16 mV), 25 battery charge and 26 capacity (uint16 mAh), and for the wheels either
  41/42 requested right/left velocity (int16 mm/s; what the base was last told by Drive
  Direct: the original Create reports no encoder counts) or, with ``wheels=encoders``,
  43/44 left/right encoder counts (uint16, rolling over; Create 2 OI: 508.8 counts per
  revolution of a 72 mm wheel), differenced over the 15 ms frame period and averaged over
  four frames.

On open the driver sends Start, the mode command and the stream request, and waits
``timeout`` s for one valid frame (else DeviceInitError naming the device: wrong baud,
base off). Bad checksums and unknown bytes are dropped and counted. On close it sends
Drive Direct 0 0, pauses the stream and sends Start, which leaves the OI in Passive.
"""

from __future__ import annotations

import math
import struct
from collections import deque

from qbot_runtime.device_url import DeviceURL
from qbot_runtime.errors import DeviceInitError

from qbot_runtime.comm.framing import ResyncParser

from .base_model import BaseLimits, SerialWheelLink, SpeedBase

START, SAFE, FULL, DRIVE_DIRECT, SENSORS, STREAM, PAUSE_RESUME = 128, 131, 132, 145, 142, 148, 150
STREAM_HEADER = 19
FRAME_PERIOD = 0.015  #: s between stream frames
MODES = {0: "off", 1: "passive", 2: "safe", 3: "full"}
MAX_MM_S = 500
MM_PER_COUNT = math.pi * 72.0 / 508.8  #: Create 2 OI encoder resolution

#: packet id -> struct format of its data (big-endian)
PACKETS: dict[int, str] = {
    7: ">B", 19: ">h", 20: ">h", 21: ">B", 22: ">H", 23: ">h", 24: ">b", 25: ">H", 26: ">H",
    35: ">B", 39: ">h", 40: ">h", 41: ">h", 42: ">h", 43: ">H", 44: ">H",
}
BAUDS = (300, 600, 1200, 2400, 4800, 9600, 14400, 19200, 28800, 38400, 57600, 115200)  #: the OI's
OPTIONS = ("baud", "mode", "timeout", "v_max", "accel", "rate", "wheels", "follow_tau")
INFO_IDS = (35, 22, 25, 26)
REQUESTED_IDS = INFO_IDS + (41, 42)
ENCODER_IDS = INFO_IDS + (43, 44)


def _mm(v: float) -> int:
    return max(-MAX_MM_S, min(MAX_MM_S, int(round(v * 1000.0))))


def drive_direct(v_left: float, v_right: float) -> bytes:
    """Drive Direct for wheel speeds in m/s: ``145, R hi, R lo, L hi, L lo`` (clamped)."""
    return struct.pack(">Bhh", DRIVE_DIRECT, _mm(v_right), _mm(v_left))


def stream_request(ids) -> bytes:
    """``148, n, ids...``."""
    ids = list(ids)
    return bytes([STREAM, len(ids), *ids])


def stream_frame(values: dict[int, int]) -> bytes:
    """A stream frame carrying ``values`` (id -> integer), with its checksum."""
    body = b"".join(bytes([i]) + struct.pack(PACKETS[i], v) for i, v in values.items())
    head = bytes([STREAM_HEADER, len(body)]) + body
    return head + bytes([(-sum(head)) & 0xFF])


class CreateStreamParser(ResyncParser):
    """Complete, checksummed stream frames carrying exactly ``ids`` (:mod:`qbot_runtime.comm.framing`).

    A frame whose length byte is not the one the requested ids imply (``malformed``), whose
    checksum fails (``bad_checksum``) or whose packet ids differ from the request
    (``malformed``) is rejected, and the search resumes one byte after its header.
    """

    HEADER = bytes([STREAM_HEADER])
    head_bytes = 2
    length_counter = "malformed"

    def __init__(self, ids):
        super().__init__()
        self.ids = tuple(ids)
        self._fmts = [(i, struct.Struct(PACKETS[i])) for i in self.ids]
        self.n = sum(1 + f.size for _, f in self._fmts)

    def _frame_length(self, buf, i):
        return self.n + 3 if buf[i + 1] == self.n else None

    def _check(self, frame: bytes):
        if sum(frame) & 0xFF:
            return "bad_checksum"
        values = self._decode(frame[2:-1])
        return "malformed" if values is None else values

    def _decode(self, body: bytes) -> dict[int, int] | None:
        values, pos = {}, 0
        for pid, fmt in self._fmts:
            if body[pos] != pid:
                return None
            values[pid] = fmt.unpack_from(body, pos + 1)[0]
            pos += 1 + fmt.size
        return values


class CreateLink(SerialWheelLink):
    """The Create OI: Drive Direct out, the sensor stream in (see the module docstring)."""

    def __init__(self, path: str, *,
                 baud: int = 57600, mode: str = "safe", timeout: float = 1.0, v_max: float = 0.5,
                 accel: float = 1.0, rate: float = 50.0, wheels: str = "requested",
                 follow_tau: float = 0.25, where: str | None = None):
        where = where or f"create://{path}"
        if mode not in ("safe", "full"):
            raise DeviceInitError(f"{where}: option mode={mode!r} must be 'safe' or 'full'")
        if wheels not in ("requested", "encoders"):
            raise DeviceInitError(f"{where}: option wheels={wheels!r} must be 'requested' or 'encoders'")
        if not 0 < v_max <= MAX_MM_S / 1000.0:
            raise DeviceInitError(f"{where}: option v_max={v_max!r} must be in (0, 0.5] m/s")
        self.mode_wanted = mode
        self.wheels = wheels
        self.parser = CreateStreamParser(REQUESTED_IDS if wheels == "requested" else ENCODER_IDS)
        self.oi_mode: int | None = None
        self.voltage_mv: int | None = None
        self.charge_mah: int | None = None
        self.capacity_mah: int | None = None
        self.mode_changes = 0
        self._counts: tuple[int, int] | None = None
        self._deltas: deque[tuple[int, int]] = deque(maxlen=4)
        limits = BaseLimits(v_max=v_max, accel=accel, rate=rate, follow_tau=follow_tau)
        super().__init__(where, path, baud, limits, timeout)

    def _handshake(self) -> bytes:
        return bytes([START, SAFE if self.mode_wanted == "safe" else FULL]) + stream_request(self.parser.ids)

    def _speed_bytes(self, v_l: float, v_r: float) -> bytes:
        return drive_direct(v_l, v_r)

    @classmethod
    def zero_bytes(cls) -> bytes:
        return drive_direct(0.0, 0.0)  # Drive Direct 0 0 (the OI is in Safe or Full mode already)

    def _shutdown_bytes(self) -> bytes:
        return bytes([PAUSE_RESUME, 0, START])

    def _check_ready(self) -> str | None:
        if MODES.get(self.oi_mode) != self.mode_wanted:
            return (f"the OI reports mode {MODES.get(self.oi_mode, self.oi_mode)!r} after asking for "
                    f"{self.mode_wanted!r} (wheel dropped or cliff?)")
        return None

    def _feed(self, data: bytes) -> None:
        for values in self.parser.feed(data):
            mode = values[35]
            if self.oi_mode is not None and mode != self.oi_mode:
                self.mode_changes += 1
            self.oi_mode = mode
            self.voltage_mv, self.charge_mah, self.capacity_mah = values[22], values[25], values[26]
            if self.wheels == "requested":
                self._publish(values[42] / 1000.0, values[41] / 1000.0, FRAME_PERIOD)
            else:
                self._encoders(values[43], values[44])
            self._feedback()

    def _encoders(self, left: int, right: int) -> None:
        if self._counts is not None:
            dl = ((left - self._counts[0] + 0x8000) & 0xFFFF) - 0x8000
            dr = ((right - self._counts[1] + 0x8000) & 0xFFFF) - 0x8000
            self._deltas.append((dl, dr))
            n = len(self._deltas)
            span = n * FRAME_PERIOD
            k = MM_PER_COUNT / 1000.0 / span
            self._publish(k * sum(d[0] for d in self._deltas), k * sum(d[1] for d in self._deltas), FRAME_PERIOD)
        self._counts = (left, right)

    def _extra_info(self) -> dict:
        charge, cap = self.charge_mah, self.capacity_mah
        return {
            "oi_mode": MODES.get(self.oi_mode, self.oi_mode), "mode_wanted": self.mode_wanted,
            "mode_changes": self.mode_changes, "wheels": self.wheels,
            "voltage_v": None if self.voltage_mv is None else self.voltage_mv / 1000.0,
            "battery_charge_mah": charge, "battery_capacity_mah": cap,
            "battery_fraction": (charge / cap) if charge is not None and cap else None,
            "frames": self.parser.frames, "bad_checksum": self.parser.bad_checksum,
            "malformed": self.parser.malformed, "skipped_bytes": self.parser.skipped_bytes,
        }


class CreateBase(SpeedBase):
    """The iRobot Create behind the MotorBase port (see the module docstring for the wire)."""

    link_class = CreateLink

    @classmethod
    def url_options(cls, url: DeviceURL) -> dict:
        opts = cls.common_options(url, OPTIONS, BAUDS, 57600, 0.5, MAX_MM_S / 1000.0)
        mode, wheels = url.option("mode", "safe", str), url.option("wheels", "requested", str)
        if mode not in ("safe", "full"):
            raise DeviceInitError(f"{url.text}: option mode={mode!r} must be 'safe' or 'full'")
        if wheels not in ("requested", "encoders"):
            raise DeviceInitError(f"{url.text}: option wheels={wheels!r} must be 'requested' or 'encoders'")
        opts.update(mode=mode, wheels=wheels)
        return opts

    @classmethod
    def settings(cls, options: dict) -> tuple[BaseLimits, bool]:
        limits = BaseLimits(v_max=options["v_max"], accel=options["accel"], rate=options["rate"],
                            follow_tau=options["follow_tau"])
        return limits, options["wheels"] == "encoders"

    @property
    def parser(self) -> CreateStreamParser:
        return self.link.parser
