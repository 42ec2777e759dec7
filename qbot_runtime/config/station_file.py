"""The station's configuration: the team it runs, its radio, its keys (``qbot station CONFIG``).

One file on the lab laptop (``station.yaml``)::

    scenario: scenario.yaml          # the team's scenario, relative to this file
    radio: xbee:///dev/qbot-radio?baud=115200&mode=api2   # or udp://239.255.42.100:15500?...
    system_id: 250                   # the station's MAVLink system id (not a robot id)
    key_file: station.key            # signs the commands and the heartbeat
    team_key_file: team.key          # verifies the robots' statuses and acks
    heartbeat_rate: 5.0
    resend_interval: 0.05
    stop_burst: 3
    command_timeout: 3.0
    log_dir: logs                    # the station's MCAP log goes here

Loading is as strict as the robot files': one ConfigError naming the file, key and reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import yaml

from qbot_runtime.config.scenario import Scenario, check_on_air, load_scenario, read_mapping
from qbot_runtime.config.schema import build, key, to_data
from qbot_runtime.errors import ConfigError


@dataclass(frozen=True)
class StationFile:
    scenario: str = key(doc="the team's scenario file, relative to this file")
    radio: str = key(doc="the station's radio URL: xbee://..., udp://...")
    key_file: str = key(doc="32-byte key that signs the station's commands and heartbeat (the robots' station.key_file); a key apart from the team's")
    overrides: list[str] = key([], "scenario overrides, dotted.key=value (as the robot files')")
    system_id: int = key(250, "the station's MAVLink system id (the robots' station.system_id)", (lambda v: 1 <= v <= 254, "must be in 1..254"))
    team_key_file: str | None = key(None, "32-byte team key that verifies the robots' frames; null with allow_unsigned only")
    allow_unsigned: bool = key(False, "accept unsigned robot frames (benches without a key)")
    max_age: float | None = key(1.0, "freshness rule, s: as the robots' security.max_age", (lambda v: math.isfinite(v) and v > 0, "must be a positive number of seconds"))
    link_id: int = key(0, "MAVLink 2 signing link id of the station's radio", (lambda v: 0 <= v <= 255, "must be in 0..255"))
    heartbeat_rate: float = key(5.0, "station heartbeats a second (36 bytes signed each); the robots' failsafe.station_timeout must span several", (lambda v: 0.5 <= v <= 50, "must be in [0.5, 50] Hz"))
    resend_interval: float = key(0.05, "s between two copies of a command some addressed robot has not acknowledged", (lambda v: 0.005 <= v <= 5, "must be in [0.005, 5] s"))
    stop_burst: int = key(3, "copies of a STOP sent back to back, each time it is sent (fresh signed frames): with 20 % of the air's packets lost, all of one burst are lost 1 time in 125", (lambda v: 1 <= v <= 10, "must be in 1..10"))
    command_timeout: float = key(3.0, "s after which a command still unacknowledged is reported with the robots that did not answer", (lambda v: 0.05 <= v <= 600, "must be in [0.05, 600] s"))
    start_delay: float = key(1.0, "s from the START command to the start time it carries (so that every robot hears it before)", (lambda v: 0 <= v <= 600, "must be in [0, 600] s"))
    robot_timeout: float = key(2.0, "a robot not heard for this long shows as silent in the table", (lambda v: 0.1 <= v <= 600, "must be in [0.1, 600] s"))
    log_dir: str = key("logs", "folder of the station's MCAP log, relative to this file")


@dataclass(frozen=True)
class StationConfig:
    path: Path
    file: StationFile
    scenario: Scenario

    def resolve(self, relative: str) -> Path:
        p = Path(relative)
        return p if p.is_absolute() else (self.path.parent / p)

    @property
    def robots(self) -> list[int]:
        return [r.id for r in self.scenario.robots]


def load_station_config(path: str | Path) -> StationConfig:
    path = Path(path)
    source = str(path)
    data = read_mapping(path)
    if "robot_id" in data:
        raise ConfigError("this is a robot file, not a station file (scenario, radio, key_file...; "
                          "`qbot emulate --station` writes one)", source=source)
    if "robots" in data:
        raise ConfigError("this is a scenario, not a station file", source=source)
    sf: StationFile = build(StationFile, data, "", source)
    scenario_path = Path(sf.scenario)
    if not scenario_path.is_absolute():
        scenario_path = path.parent / scenario_path
    sc = load_scenario(scenario_path, sf.overrides)
    check_on_air(sc, "the station", source)
    if sf.system_id in [r.id for r in sc.robots]:
        raise ConfigError(f"the station's system id {sf.system_id} is a robot's id", source=source, key="system_id")
    if sf.team_key_file is None and not sf.allow_unsigned:
        raise ConfigError("no team_key_file and allow_unsigned is false", source=source, key="team_key_file")
    return StationConfig(path, sf, sc)


def dump_station_file(sf: StationFile) -> str:
    return yaml.safe_dump(to_data(sf), sort_keys=False)
