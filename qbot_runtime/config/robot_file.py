"""A robot's own configuration: which scenario it plays, and where its devices are.

One file per robot (``robot1.yaml``)::

    robot_id: 1
    scenario: paper_experiment.yaml       # the team's scenario, relative to this file
    overrides: ["trigger.heartbeat=0.5"]  # optional, as `qbot sim --set`
    devices:
      radio: xbee:///dev/qbot-radio?baud=115200&mode=api2
      mocap: natnet://192.168.1.10?rigid_body=qbot1&up=y&multicast=239.255.42.99
      sensor: serial-sensor:///dev/qbot-sensor?baud=115200
      base: kobuki:///dev/qbot-base
    security:
      key_file: team.key                  # 32-byte MAVLink 2 signing key, relative to this file
      allow_unsigned: false
      max_age: 1.0                        # s; packets older (or newer) than this are dropped
    station:                              # optional: a station-run trial (`qbot station`)
      system_id: 250
      key_file: station.key               # verifies the station's commands

Loading is as strict as the scenario's: one ConfigError naming the file, key and reason,
before any device is opened.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import yaml

from qbot_runtime.config.scenario import Scenario, check_on_air, load_scenario, read_mapping
from qbot_runtime.errors import ConfigError
from qbot_runtime.config.schema import build, key


@dataclass(frozen=True)
class DevicesSection:
    radio: str = key(doc="radio URL: xbee://..., udp://...")
    mocap: str = key(doc="motion capture URL: natnet://...")
    sensor: str = key(doc="signal sensor URL: serial-sensor://...")
    base: str = key(doc="motor base URL: create://..., kobuki://...")


@dataclass(frozen=True)
class SecuritySection:
    key_file: str | None = key(None, "32-byte MAVLink 2 signing key file, relative to the robot file; null = unsigned")
    allow_unsigned: bool = key(False, "accept unsigned packets (only for benches without a key)")
    link_id: int = key(0, "MAVLink 2 signing link id of this robot's radio", (lambda v: 0 <= v <= 255, "must be in 0..255"))
    max_age: float | None = key(1.0, "freshness rule, s: a signed packet whose timestamp is more than this behind or ahead of this robot's clock is dropped (the team's clocks must agree to within it; NTP/chrony); null = off", (lambda v: math.isfinite(v) and v > 0, "must be a positive number of seconds"))


@dataclass(frozen=True)
class StationSection:
    key_file: str = key(doc="32-byte key that verifies the station's commands and heartbeat, relative to the robot file; a key apart from the team's (docs/design.md section 10): the same bytes are refused")
    system_id: int = key(250, "the station's MAVLink system id (not a robot id)", (lambda v: 1 <= v <= 254, "must be in 1..254"))
    start_late_max: float = key(0.5, "a START heard more than this long (s) after its start time is refused: a robot that missed the first copies does not start out of step", (lambda v: 0 < v <= 60, "must be in (0, 60] s"))
    status_rate: float = key(2.0, "robot status messages a second to the station (QBOT_STATUS, 66 bytes signed)", (lambda v: 0.1 <= v <= 20, "must be in [0.1, 20] Hz"))
    info_every: int = key(10, "a QBOT_INFO (version, log file, uptime) after every this many statuses", (lambda v: 1 <= v <= 1000, "must be in 1..1000"))


@dataclass(frozen=True)
class RobotFile:
    robot_id: int = key(doc="this robot's id in the scenario")
    scenario: str = key(doc="the team's scenario file, relative to this file")
    devices: DevicesSection = key(doc="device URLs")
    overrides: list[str] = key([], "scenario overrides, dotted.key=value")
    security: SecuritySection = key(SecuritySection(), "packet signing")
    station: StationSection | None = key(None, "the trial is run by a station (`qbot station`): wait with the motors at zero for its ARM and START, obey HOLD / STOP / RESTART, act on its lost heartbeat; null = no station, run from the start")


@dataclass(frozen=True)
class RobotConfig:
    path: Path
    file: RobotFile
    scenario: Scenario

    @property
    def robot_id(self) -> int:
        return self.file.robot_id

    @property
    def devices(self) -> DevicesSection:
        return self.file.devices

    def resolve(self, relative: str) -> Path:
        p = Path(relative)
        return p if p.is_absolute() else (self.path.parent / p)


def load_robot_config(path: str | Path) -> RobotConfig:
    path = Path(path)
    source = str(path)
    data = read_mapping(path)
    if "robot_id" not in data and "robots" in data:
        raise ConfigError("this is a scenario, not a robot file: give a robot file (robot_id, scenario, devices; "
                          "`qbot emulate` writes them)", source=source)
    rf: RobotFile = build(RobotFile, data, "", source)
    scenario_path = Path(rf.scenario)
    if not scenario_path.is_absolute():
        scenario_path = path.parent / scenario_path
    sc = load_scenario(scenario_path, rf.overrides)
    if rf.robot_id not in [r.id for r in sc.robots]:
        raise ConfigError(f"robot {rf.robot_id} is not in the scenario's team {[r.id for r in sc.robots]}",
                          source=source, key="robot_id")
    check_on_air(sc, "a robot file", source)
    if rf.station is not None and rf.station.system_id in [r.id for r in sc.robots]:
        raise ConfigError(f"the station's system id {rf.station.system_id} is a robot's id", source=source,
                          key="station.system_id")
    return RobotConfig(path, rf, sc)


def dump_robot_file(rf: RobotFile) -> str:
    from qbot_runtime.config.schema import to_data

    return yaml.safe_dump(to_data(rf), sort_keys=False)
