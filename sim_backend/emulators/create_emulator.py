"""A byte-level iRobot Create (Open Interface) on a pseudo-terminal.

The pty plumbing (raw master, termios speed check, non-blocking writes) is
:class:`~sim_backend.emulators.pty_device.PtyEmulator`.

:class:`CreateEmulator` implements the OI opcodes the Qbot uses, with the mode state
machine of the Create OI specification:

=========  ===============  =========================================================
opcode     arguments        effect
=========  ===============  =========================================================
128        -                Start: Off/any -> Passive (wheels stop when leaving Safe/Full)
131        -                Safe (from Passive or Full; ignored in Off)
132        -                Full (from Passive or Safe; ignored in Off)
145        Rh Rl Lh Ll      Drive Direct, int16 mm/s big-endian, right first, clamped to
                            +-500; obeyed in Safe and Full only, ignored in Off/Passive
142        id               Sensors: the packet's data bytes (any mode but Off)
148        n id...          Stream: a frame every 15 ms (n = 0 stops it)
150        0|1              pause / resume the stream
129, 136,  fixed lengths    accepted and ignored (baud, demo, drive, LEDs, song play)
137, 139,
141
140        song n 2n        accepted and ignored
=========  ===============  =========================================================

Stream frame: ``19, n, [id, data]..., checksum`` (low byte of the sum of all bytes = 0).
Packets: 7 bumps/drops (0), 19 distance (mm) and 20 angle (degrees) since last read,
21 charging state, 22 voltage mV, 23 current mA, 24 temperature C, 25 charge mAh,
26 capacity mAh, 35 OI mode, 39/40 requested velocity/radius (Drive; 0 here), 41/42
requested right/left velocity mm/s, 43/44 left/right encoder counts (uint16, Create 2 OI:
508.8 counts per revolution of a 72 mm wheel). Unknown opcodes and packet ids are
skipped and counted.

The emulator is decoupled from any simulated world by two callables: Drive Direct calls
``set_wheel_speeds(v_left, v_right)`` (m/s) and odometry packets integrate
``get_wheel_speeds() -> (v_left, v_right)`` (m/s) every 15 ms.
"""

from __future__ import annotations

import math
import struct
import threading

from sim_backend.emulators.pty_device import PtyEmulator, WheelGetter, WheelSetter

# ---- the Create --------------------------------------------------------------------------

OFF, PASSIVE, SAFE, FULL = 0, 1, 2, 3
FRAME_PERIOD = 0.015
AXLE_M = 0.258  #: Create wheel separation, for the angle packet
MM_PER_COUNT = math.pi * 72.0 / 508.8

_FIXED_ARGS = {128: 0, 129: 1, 130: 0, 131: 0, 132: 0, 133: 0, 134: 0, 135: 0, 136: 1, 137: 4,
               138: 1, 139: 3, 141: 1, 142: 1, 144: 3, 145: 4, 147: 1, 150: 1, 151: 1, 153: 1, 154: 0}
_PACKET_FMT = {7: ">B", 19: ">h", 20: ">h", 21: ">B", 22: ">H", 23: ">h", 24: ">b", 25: ">H",
               26: ">H", 35: ">B", 39: ">h", 40: ">h", 41: ">h", 42: ">h", 43: ">H", 44: ">H"}


def _i16(x: float) -> int:
    return max(-32768, min(32767, int(round(x))))


class CreateEmulator(PtyEmulator):
    """An iRobot Create on a pty (see the module docstring)."""

    def __init__(self, set_wheel_speeds: WheelSetter, get_wheel_speeds: WheelGetter, baud: int = 57600, *,
                 voltage_mv: int = 15200, charge_mah: int = 2400, capacity_mah: int = 3000):
        super().__init__(baud, FRAME_PERIOD)
        self._set, self._get = set_wheel_speeds, get_wheel_speeds
        self.mode = OFF
        self.voltage_mv, self.charge_mah, self.capacity_mah = voltage_mv, charge_mah, capacity_mah
        self.requested = (0, 0)  #: last Drive Direct obeyed: (left, right) mm/s
        self.stream_ids: list[int] = []
        self.paused = False
        self.frames_sent = 0
        self.drive_commands = 0
        self.ignored_commands = 0
        self._buf = bytearray()
        self._distance = 0.0  # m since packet 19 was last read
        self._angle = 0.0  # rad since packet 20 was last read
        self._enc = [0.0, 0.0]  # encoder counts, float accumulators
        self._last_tick: float | None = None
        self._lock = threading.Lock()

    # ---- parsing the driver's bytes -----------------------------------------------------
    def _on_bytes(self, data: bytes) -> None:
        buf = self._buf
        buf += data
        while buf:
            op = buf[0]
            if op in (148, 149):
                if len(buf) < 2 or len(buf) < 2 + buf[1]:
                    return
                cmd = bytes(buf[:2 + buf[1]])
            elif op == 140:
                if len(buf) < 3 or len(buf) < 3 + 2 * buf[2]:
                    return
                cmd = bytes(buf[:3 + 2 * buf[2]])
            elif op in _FIXED_ARGS:
                if len(buf) < 1 + _FIXED_ARGS[op]:
                    return
                cmd = bytes(buf[:1 + _FIXED_ARGS[op]])
            else:
                self.counters["unknown_opcodes"] += 1
                del buf[:1]
                continue
            del buf[:len(cmd)]
            self._execute(cmd)

    def _execute(self, cmd: bytes) -> None:
        op, args = cmd[0], cmd[1:]
        with self._lock:
            if op == 128:
                self._enter(PASSIVE)
                return
            if self.mode == OFF:
                self.ignored_commands += 1
                return
            if op == 131:
                self._enter(SAFE)
            elif op == 132:
                self._enter(FULL)
            elif op == 145:
                if self.mode not in (SAFE, FULL):
                    self.ignored_commands += 1
                    return
                right, left = struct.unpack(">hh", args)
                right, left = max(-500, min(500, right)), max(-500, min(500, left))
                self.requested = (left, right)
                self.drive_commands += 1
                self._set(left / 1000.0, right / 1000.0)
            elif op == 142:
                if args[0] in _PACKET_FMT:
                    self._write(self._packet_data(args[0]))
                else:
                    self.counters["unknown_packets"] += 1
            elif op == 148:
                ids = list(args[1:])
                if all(i in _PACKET_FMT for i in ids):
                    self.stream_ids = ids
                    self.paused = False
                else:
                    self.counters["unknown_packets"] += 1
            elif op == 150:
                self.paused = args[0] == 0
            else:
                self.counters["ignored_opcodes"] += 1

    def _enter(self, mode: int) -> None:
        if mode == PASSIVE and self.mode in (SAFE, FULL) and self.requested != (0, 0):
            self.requested = (0, 0)
            self._set(0.0, 0.0)
        self.mode = mode

    # ---- sensors ------------------------------------------------------------------------
    def _on_tick(self, now: float) -> None:
        dt = FRAME_PERIOD if self._last_tick is None else min(now - self._last_tick, 0.1)
        self._last_tick = now
        v_l, v_r = self._get()
        with self._lock:
            self._distance += 0.5 * (v_l + v_r) * dt
            self._angle += (v_r - v_l) / AXLE_M * dt
            self._enc[0] += v_l * dt * 1000.0 / MM_PER_COUNT
            self._enc[1] += v_r * dt * 1000.0 / MM_PER_COUNT
            if not self.stream_ids or self.paused or self.mode == OFF:
                return
            body = b"".join(self._packet_data(i, with_id=True) for i in self.stream_ids)
        head = bytes([19, len(body)]) + body
        self._write(head + bytes([(-sum(head)) & 0xFF]))
        self.frames_sent += 1

    def _packet_data(self, pid: int, with_id: bool = False) -> bytes:
        if pid == 7:
            value = 0
        elif pid == 19:  # each of distance and angle resets when it is read
            value = _i16(self._distance * 1000.0)
            self._distance = 0.0
        elif pid == 20:
            value = _i16(math.degrees(self._angle))
            self._angle = 0.0
        elif pid == 21:
            value = 0
        elif pid == 22:
            value = self.voltage_mv
        elif pid == 23:
            value = -200 - int(abs(self.requested[0]) + abs(self.requested[1]))
        elif pid == 24:
            value = 25
        elif pid == 25:
            value = self.charge_mah
        elif pid == 26:
            value = self.capacity_mah
        elif pid == 35:
            value = self.mode
        elif pid in (39, 40):
            value = 0
        elif pid == 41:
            value = self.requested[1]
        elif pid == 42:
            value = self.requested[0]
        else:  # 43, 44
            value = int(math.floor(self._enc[0 if pid == 43 else 1])) & 0xFFFF
        data = struct.pack(_PACKET_FMT[pid], value)
        return bytes([pid]) + data if with_id else data
