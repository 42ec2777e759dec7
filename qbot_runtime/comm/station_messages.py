"""The team layer's messages: robot status, station heartbeat, commands and their acks.

Each dataclass is one MAVLink 2 message of the project dialect (``dialects/qbot.xml``,
ids 42101-42105); :class:`~qbot_runtime.comm.mavlink_codec.MavlinkCodec` encodes and decodes
them beside the robots' ``QBOT_STATE``, signed the same way. ``sender`` is the MAVLink system
id of the frame's header (a robot's id, or the station's), never a payload field.

Who may send what (the codec drops the rest as ``wrong_sender``):

- a robot: QBOT_STATE, QBOT_STATUS, QBOT_INFO, QBOT_COMMAND_ACK;
- the station (system id ``security.station_id``): QBOT_STATION_HEARTBEAT, QBOT_COMMAND.

Signed sizes on the air (header 10, CRC 2, signature 13): STATUS 66, INFO 69,
STATION_HEARTBEAT 36, COMMAND 73, COMMAND_ACK 37 bytes, all inside the 84-byte payload of one
unfragmented Zigbee broadcast.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

#: message ids of the dialect
STATE_ID, STATUS_ID, INFO_ID, HEARTBEAT_ID, COMMAND_ID, ACK_ID = 42100, 42101, 42102, 42103, 42104, 42105
ROBOT_MESSAGES = frozenset({STATE_ID, STATUS_ID, INFO_ID, ACK_ID})
STATION_MESSAGES = frozenset({HEARTBEAT_ID, COMMAND_ID})
DEFAULT_STATION_ID = 250
TARGET_BYTES = 32  #: robot ids 0..255 as a bitmap


class Command(enum.IntEnum):
    """QBOT_COMMAND_ID of the dialect."""

    ARM = 1
    START = 2
    HOLD = 3
    STOP = 4
    RESTART = 5
    DISARM = 6

    def __str__(self) -> str:
        return self.name.lower()


class AckResult(enum.IntEnum):
    """QBOT_ACK_RESULT of the dialect."""

    DONE = 0
    REFUSED = 1
    SUPERSEDED = 2

    def __str__(self) -> str:
        return self.name.lower()


class Phase(enum.IntEnum):
    """QBOT_PHASE of the dialect: where a station-run robot is in the trial."""

    WAITING = 0
    ARMED = 1
    STARTING = 2
    RUNNING = 3
    FREE = 4
    ENDED = 5

    def __str__(self) -> str:
        return self.name.lower()


#: QBOT_MODE of the dialect, by the failsafe mode's name
MODES = ("RUN", "HOLD", "STOP")


def _text(value) -> str:
    if isinstance(value, bytes):
        value = value.split(b"\0", 1)[0].decode("utf-8", "replace")
    return str(value).split("\0", 1)[0]


def _fit(text: str, size: int) -> bytes:
    """``text`` as UTF-8 cut to ``size`` bytes without splitting a character."""
    raw = text.encode("utf-8")[:size]
    return raw.decode("utf-8", "ignore").encode("utf-8")


@dataclass(frozen=True)
class RobotStatus:
    """QBOT_STATUS: what the station's table shows of one robot."""

    sender: int
    time: float  #: sender's runtime clock, s (mod 2^32 ms)
    pose: tuple[float, float, float]  #: x, y, yaw (NaN: no pose)
    estimate: tuple[float, float]  #: fused estimate (NaN: none)
    events: int
    overruns: int
    fre: float  #: fre_i so far, %
    battery_mv: int  #: 0 = unknown
    mode: int  #: index into MODES
    phase: int  #: Phase
    cause: int  #: 0 none, else 1 + index into the cause list of the runtime
    flags: int = 0
    neighbours: int = 0

    MSG_ID = STATUS_ID
    FLAG_LOG_FAILED, FLAG_CONFLICT, FLAG_DEVICE_LOST = 1, 2, 4

    def fields(self) -> tuple:
        """The payload in the dialect's declaration order."""
        fre = min(max(int(round(self.fre * 100.0)), 0), 0xFFFF) if math.isfinite(self.fre) else 0
        return (int(round(self.time * 1000.0)) & 0xFFFFFFFF, *map(float, self.pose), *map(float, self.estimate),
                int(self.events) & 0xFFFFFFFF, int(self.overruns) & 0xFFFFFFFF, fre,
                min(max(int(self.battery_mv), 0), 0xFFFF), int(self.mode), int(self.phase), int(self.cause),
                int(self.flags), min(int(self.neighbours), 255))

    @classmethod
    def from_values(cls, sender: int, v: dict) -> "RobotStatus":
        return cls(sender, v["time_boot_ms"] / 1000.0, (v["x"], v["y"], v["yaw"]), (v["px"], v["py"]),
                   v["events"], v["overruns"], v["fre"] / 100.0, v["battery_mv"], v["mode"], v["phase"],
                   v["cause"], v["flags"], v["neighbours"])


@dataclass(frozen=True)
class RobotInfo:
    """QBOT_INFO: software version, trial log name, uptime."""

    sender: int
    uptime_s: int
    version: str
    log_name: str

    MSG_ID = INFO_ID

    def fields(self) -> tuple:
        return (min(max(int(self.uptime_s), 0), 0xFFFFFFFF), _fit(self.version, 8), _fit(self.log_name, 32))

    @classmethod
    def from_values(cls, sender: int, v: dict) -> "RobotInfo":
        return cls(sender, v["uptime_s"], _text(v["version"]), _text(v["log_name"]))


@dataclass(frozen=True)
class StationHeartbeat:
    """QBOT_STATION_HEARTBEAT."""

    sender: int
    time: float  #: station clock, s (mod 2^32 ms)
    session: int
    last_seq: int = 0
    state: int = 0  #: 0 idle, 1 trial running

    MSG_ID = HEARTBEAT_ID

    def fields(self) -> tuple:
        return (int(round(self.time * 1000.0)) & 0xFFFFFFFF, int(self.session) & 0xFFFFFFFF,
                int(self.last_seq) & 0xFFFF, int(self.state) & 0xFF)

    @classmethod
    def from_values(cls, sender: int, v: dict) -> "StationHeartbeat":
        return cls(sender, v["time_boot_ms"] / 1000.0, v["session"], v["last_seq"], v["state"])


def target_bitmap(ids) -> bytes:
    """Robot ids 0..255 as the 32-byte bitmap of QBOT_COMMAND.targets."""
    bits = bytearray(TARGET_BYTES)
    for i in ids:
        i = int(i)
        if not 0 <= i <= 255:
            raise ValueError(f"robot id {i} outside 0..255")
        bits[i // 8] |= 1 << (i % 8)
    return bytes(bits)


def bitmap_ids(bits) -> frozenset[int]:
    """The robot ids of a QBOT_COMMAND.targets bitmap."""
    data = bytes(bits) if not isinstance(bits, (list, tuple)) else bytes(int(b) & 0xFF for b in bits)
    return frozenset(8 * k + b for k, byte in enumerate(data[:TARGET_BYTES]) for b in range(8) if byte >> b & 1)


@dataclass(frozen=True)
class StationCommand:
    """QBOT_COMMAND: ``targets`` None means every robot."""

    sender: int
    session: int
    seq: int
    command: Command
    targets: frozenset[int] | None = None
    start_time: float = 0.0  #: START: UTC seconds (0: at once)

    MSG_ID = COMMAND_ID

    def addressed_to(self, robot: int) -> bool:
        return self.targets is None or robot in self.targets

    def fields(self) -> tuple:
        us = int(round(self.start_time * 1e6)) if self.start_time > 0 else 0
        bits = target_bitmap(()) if self.targets is None else target_bitmap(self.targets)
        return (us, int(self.session) & 0xFFFFFFFF, int(self.seq) & 0xFFFF, int(self.command),
                1 if self.targets is None else 0, list(bits))

    @classmethod
    def from_values(cls, sender: int, v: dict) -> "StationCommand":
        try:
            command = Command(v["command"])
        except ValueError:
            raise ValueError(f"unknown command {v['command']}") from None
        targets = None if v["all"] else bitmap_ids(v["targets"])
        return cls(sender, v["session"], v["seq"], command, targets, v["start_time_us"] / 1e6)

    def describe(self) -> str:
        who = "all" if self.targets is None else ",".join(map(str, sorted(self.targets))) or "nobody"
        when = f" at {self.start_time:.3f}" if self.command is Command.START and self.start_time else ""
        return f"{self.command}{when} -> {who} (#{self.seq})"


@dataclass(frozen=True)
class CommandAck:
    """QBOT_COMMAND_ACK."""

    sender: int
    session: int
    seq: int
    command: int
    result: int  #: AckResult
    duplicate: bool = False
    mode: int = 0
    phase: int = 0
    cause: int = 0

    MSG_ID = ACK_ID

    def fields(self) -> tuple:
        return (int(self.session) & 0xFFFFFFFF, int(self.seq) & 0xFFFF, int(self.command), int(self.result),
                1 if self.duplicate else 0, int(self.mode), int(self.phase), int(self.cause))

    @classmethod
    def from_values(cls, sender: int, v: dict) -> "CommandAck":
        return cls(sender, v["session"], v["seq"], v["command"], v["result"], bool(v["duplicate"]), v["mode"],
                   v["phase"], v["cause"])


#: message id -> dataclass
MESSAGE_TYPES = {cls.MSG_ID: cls for cls in (RobotStatus, RobotInfo, StationHeartbeat, StationCommand, CommandAck)}
