"""A byte-level Yujin Kobuki on a pseudo-terminal.

Wire format (Kobuki protocol specification; multi-byte values little-endian)::

    0xAA 0x55 len [sub-id, sub-len, data...]... checksum      checksum = XOR(len, payload)

Received: packets are found in a byte buffer, checked (checksum, sub-payload lengths) and
their sub-payloads executed; bad packets are dropped and counted. Base Control (sub-id 1,
4 bytes: int16 speed mm/s, int16 radius mm) becomes wheel speeds as the firmware does it,
with the wheel separation b = 230 mm:

* radius 0: both wheels at ``speed``
* radius +-1: pure rotation, ``v_l = -radius * speed, v_r = radius * speed``
* otherwise the outer wheel runs at ``speed`` and the inner at
  ``speed (|radius| - b/2) / (|radius| + b/2)``; radius > 0 turns left (right wheel outer).

Other sub-payloads are skipped by their length (counted as ``ignored_subpayloads``).

Sent every 20 ms (50 Hz) while the driver's baud matches: one packet with Basic Sensor
Data (sub-id 1, 15 bytes): uint16 timestamp (ms since start, wrapping), bumper, wheel
drop, cliff, uint16 left and right encoder (11724.41 ticks per metre, wrapping), int8 left
and right PWM, buttons, charger, battery (0.1 V), over-current.

Decoupled from any simulated world by ``set_wheel_speeds(v_left, v_right)`` (m/s), called
on every Base Control, and ``get_wheel_speeds() -> (v_left, v_right)`` (m/s), integrated
into the encoder counts every 20 ms.
"""

from __future__ import annotations

import struct
import threading

from sim_backend.emulators.pty_device import PtyEmulator, WheelGetter, WheelSetter

PERIOD = 0.020
WHEELBASE_MM = 230.0
TICKS_PER_M = 11724.41
_BASIC = struct.Struct("<HBBBHHbbBBBB")


def firmware_wheel_speeds(speed: int, radius: int) -> tuple[float, float]:
    """(v_left, v_right) in m/s for a Base Control (speed mm/s, radius mm)."""
    if radius == 0:
        return speed / 1000.0, speed / 1000.0
    if radius in (1, -1):
        return -radius * speed / 1000.0, radius * speed / 1000.0
    half = WHEELBASE_MM / 2.0
    inner = speed * (abs(radius) - half) / (abs(radius) + half)
    return (inner / 1000.0, speed / 1000.0) if radius > 0 else (speed / 1000.0, inner / 1000.0)


class KobukiEmulator(PtyEmulator):
    """A Kobuki on a pty (see the module docstring)."""

    def __init__(self, set_wheel_speeds: WheelSetter, get_wheel_speeds: WheelGetter, baud: int = 115200, *,
                 encoders: tuple[int, int] = (0, 0), battery_dv: int = 162):
        super().__init__(baud, PERIOD)
        self._set, self._get = set_wheel_speeds, get_wheel_speeds
        self._enc = [float(encoders[0]), float(encoders[1])]
        self.battery_dv = battery_dv
        self.last_control: tuple[int, int] | None = None  #: (speed, radius) last obeyed
        self.muted = False  #: fault injection: the feedback stream stops (encoders still count)
        self.controls = 0
        self.packets_sent = 0
        self.bad_checksum = 0
        self.malformed = 0
        self._buf = bytearray()
        self._t0: float | None = None
        self._last: float | None = None
        self._lock = threading.Lock()

    def _on_bytes(self, data: bytes) -> None:
        buf = self._buf
        buf += data
        while True:
            start = buf.find(b"\xaa\x55")
            if start < 0:
                del buf[:max(0, len(buf) - 1)]
                return
            del buf[:start]
            if len(buf) < 3:
                return
            n = buf[2]
            if len(buf) < n + 4:
                return
            cs = 0
            for b in buf[2:n + 4]:
                cs ^= b
            if cs:
                self.bad_checksum += 1
                del buf[:1]
                continue
            payload = bytes(buf[3:n + 3])
            subs, pos = [], 0
            while pos + 2 <= len(payload) and pos + 2 + payload[pos + 1] <= len(payload):
                subs.append((payload[pos], payload[pos + 2:pos + 2 + payload[pos + 1]]))
                pos += 2 + payload[pos + 1]
            if pos != len(payload) or not subs:
                self.malformed += 1
                del buf[:1]
                continue
            del buf[:n + 4]
            for sid, body in subs:
                if sid == 1 and len(body) == 4:
                    speed, radius = struct.unpack("<hh", body)
                    with self._lock:
                        self.last_control = (speed, radius)
                        self.controls += 1
                    self._set(*firmware_wheel_speeds(speed, radius))
                else:
                    self.counters["ignored_subpayloads"] += 1

    def _on_tick(self, now: float) -> None:
        if self._t0 is None:
            self._t0 = now
        dt = PERIOD if self._last is None else min(now - self._last, 0.1)
        self._last = now
        v_l, v_r = self._get()
        self._enc[0] += v_l * dt * TICKS_PER_M
        self._enc[1] += v_r * dt * TICKS_PER_M
        if self.muted or not self.baud_matches():
            return
        ts = int((now - self._t0) * 1000.0) & 0xFFFF
        left, right = (int(round(e)) & 0xFFFF for e in self._enc)
        pwm_l, pwm_r = (max(-127, min(127, int(v * 200))) for v in (v_l, v_r))
        body = _BASIC.pack(ts, 0, 0, 0, left, right, pwm_l, pwm_r, 0, 0, self.battery_dv, 0)
        payload = bytes([1, len(body)]) + body
        framed = bytes([len(payload)]) + payload
        cs = 0
        for b in framed:
            cs ^= b
        self._write(b"\xaa\x55" + framed + bytes([cs]))
        self.packets_sent += 1
