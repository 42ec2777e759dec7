"""``qbot emulate``: the simulated world behind every device a team of robots would open.

For a scenario with n robots this starts

- a :class:`~sim_backend.emulators.realtime.RealtimeWorld` integrating the n bodies against the wall
  clock,
- one XBee module emulator per robot on a pty, sharing one simulated air (range, loss,
  latency and 250 kb/s airtime from the scenario's ``radio`` section),
- one NatNet server on loopback streaming every robot's rigid body (``qbot1``, ``qbot2``...)
  at the scenario's mocap rate (120 Hz unless it says otherwise),
- one base emulator per robot on a pty (Kobuki by default, or Create), driving the body's
  wheels (``wheel_delay`` and ``wheel_accel`` model the base's motor controller),
- one signal module per robot on a pty, printing the field's readings at the robot's hand,

then writes, into the output folder, a copy of the scenario, a fresh 32-byte signing key
(``team.key``, from the operating system's random source: a key is a secret, not a
simulation draw) and one robot file per robot (``robot<ID>.yaml``) whose device URLs point
at those emulators. :meth:`Emulation.start` returns once every emulator runs.

The robot files name the serial devices by stable names, ``OUT/dev/robot<ID>-radio``,
``-base`` and ``-sensor``: symbolic links to the ptys, as udev rules give a robot
``/dev/qbot-radio``. :meth:`Emulation.unplug` and :meth:`Emulation.replug` take a device
away and bring a new one back under the same name (a USB adapter that re-enumerates).

Other faults for tests and rehearsals: :attr:`Emulation.mocap_faults` (a robot's rigid
body missing, untracked, NaN or offset), :attr:`Emulation.signal_faults` (a signal module
printing a fixed value), a base emulator's ``muted`` flag (Kobuki: no feedback; Create:
``paused``), :meth:`~sim_backend.emulators.realtime.RealtimeWorld.teleport`.
"""

from __future__ import annotations

import gc
import math
import os
import shutil
import time
from pathlib import Path

import numpy as np

from qbot_runtime.config.scenario import check_on_air, load_scenario
from qbot_runtime.config.robot_file import DevicesSection, RobotFile, SecuritySection, StationSection, dump_robot_file
from qbot_runtime.config.station_file import StationFile, dump_station_file

from sim_backend.emulators.create_emulator import CreateEmulator
from sim_backend.emulators.kobuki_emulator import KobukiEmulator
from sim_backend.emulators.natnet_server import NatNetServer
from sim_backend.emulators.realtime import RealtimeWorld
from sim_backend.emulators.signal_emulator import SignalModuleEmulator
from sim_backend.emulators.xbee_emulator import XBeeAir, XBeeModuleEmulator

BASES = ("kobuki", "create")
SERIAL_KINDS = ("radio", "base", "sensor")


class Emulation:
    """Every emulated device of a scenario's team, and the robot files that name them."""

    def __init__(self, scenario_path: str | Path, out_dir: str | Path, *, seed: int = 0,
                 base: str = "kobuki", natnet_version: tuple[int, int] = (4, 1),
                 mocap_rate: float | None = None, sensor_rate: float = 100.0,
                 physics_rate: float = 500.0, overrides: list[str] | tuple[str, ...] = (),
                 wheel_delay: float = 0.0, wheel_accel: float | None = None, station: bool = False):
        if base not in BASES:
            raise ValueError(f"base must be one of {BASES}, got {base!r}")
        self.scenario_path = Path(scenario_path)
        self.overrides = list(overrides)
        self.sc = load_scenario(self.scenario_path, self.overrides)
        check_on_air(self.sc, "qbot emulate", str(self.scenario_path))  # robot files, XBee radios
        self.out = Path(out_dir).absolute()  # device URLs need absolute paths (xbee://sil/... would name a host)
        self.seed = seed
        self.base_kind = base
        self.natnet_version = natnet_version
        self.mocap_rate = mocap_rate or min(self.sc.mocap.rate, 120.0)
        self.sensor_rate = sensor_rate
        self._seqs = np.random.SeedSequence(seed).spawn(3)  # the air's stream, the world's, the mocap's faults
        self.world = RealtimeWorld(self.sc, self._seqs[1], physics_rate, wheel_accel=wheel_accel,
                                   wheel_delay=wheel_delay)
        #: fault injection per robot id: "silent" (no rigid body in the frames), "invalid"
        #: (tracking-valid flag off), "nan" (a NaN pose), (dx, dy) added to the pose, or
        #: ("drift", vx, vy): the pose reported from where the body was when the fault began,
        #: moving at (vx, vy) m/s whatever the body does (a spoofed or mis-calibrated stream)
        self.mocap_faults: dict[int, object] = {}
        self._drifts: dict[int, tuple] = {}
        #: fault injection per robot id: the signal module prints this value instead of the field's
        self.signal_faults: dict[int, float] = {}
        self.devices: list = []
        self.robot_files: dict[int, Path] = {}
        self.xbees: dict[int, XBeeModuleEmulator] = {}
        self.bases: dict = {}
        self.sensors: dict[int, SignalModuleEmulator] = {}
        self.natnet: NatNetServer | None = None
        #: with ``station``: the station's XBee module (``OUT/dev/station-radio``, in reach of every
        #: robot), ``station.key``, ``station.yaml``, and a station section in every robot file
        self.station = bool(station)
        self.station_radio: XBeeModuleEmulator | None = None
        self.station_file: Path | None = None
        self._tables = {"radio": self.xbees, "base": self.bases, "sensor": self.sensors}

    def start(self) -> "Emulation":
        sc = self.sc
        # The emulators' threads keep real time only while the host process lets them run. A
        # full garbage collection of a large heap (a test runner after hundreds of tests, a
        # notebook) holds the GIL for a second: the NatNet stream stops and every robot's pose
        # goes stale. Collect once now and move everything alive out of the collector's reach
        # (gc.freeze), so later collections walk only what is new; close() puts it back.
        self._froze = gc.get_freeze_count() == 0
        if self._froze:
            gc.collect()
            gc.freeze()
        try:
            self.world.start()
            air = XBeeAir(np.random.default_rng(self._seqs[0]), range_m=sc.radio.range, loss=sc.radio.loss,
                          latency=max(sc.radio.latency, 0.002))
            self.air = air
            ids = [r.id for r in sc.robots]
            self.natnet = NatNetServer(self._bodies, natnet_version=self.natnet_version,
                                       rate_hz=self.mocap_rate, host="127.0.0.1",
                                       rng=np.random.default_rng(self._seqs[2]))
            self._start(self.natnet)
            (self.out / "dev").mkdir(parents=True, exist_ok=True)
            for rid in ids:
                for kind in SERIAL_KINDS:
                    self.replug(kind, rid)
            if self.station:
                self._station_radio()
            self._write_files()
        except BaseException:
            self.close()
            raise
        return self

    def _start(self, dev):
        dev.start()
        self.devices.append(dev)
        return dev

    # -- serial devices under stable names (as udev rules give them) ------------------------
    def device_path(self, kind: str, rid: int) -> Path:
        """The stable name of a robot's serial device: ``OUT/dev/robot<ID>-<kind>``, a
        symbolic link to the emulator's pty (the robot files use these names)."""
        return self.out / "dev" / f"robot{rid}-{kind}"

    def _make(self, kind: str, rid: int):
        if kind == "radio":
            return XBeeModuleEmulator(self.air, (lambda: self.world.hand(rid)), address64=0x0013A20040000000 + rid,
                                      baud=115200, api_mode=2, node_id=f"qbot{rid}")
        if kind == "sensor":
            return SignalModuleEmulator((lambda: self._reading(rid)), rate_hz=self.sensor_rate)
        setter = (lambda vl, vr: self.world.set_wheel_speeds(rid, vl, vr))
        getter = (lambda: self.world.wheel_speeds(rid))
        return KobukiEmulator(setter, getter) if self.base_kind == "kobuki" else CreateEmulator(setter, getter)

    def _reading(self, rid: int) -> float:
        fault = self.signal_faults.get(rid)
        return self.world.reading(rid) if fault is None else float(fault)

    def unplug(self, kind: str, rid: int) -> None:
        """The device goes away, as a USB adapter that is pulled: its pty closes and its
        stable name disappears."""
        table = self._tables[kind]
        dev = table.pop(rid, None)
        if dev is not None:
            dev.close()
            self.devices.remove(dev)
        try:
            self.device_path(kind, rid).unlink()
        except FileNotFoundError:
            pass

    def replug(self, kind: str, rid: int):
        """A new device (a new pty) under the same stable name, as after a re-enumeration."""
        if rid in self._tables[kind]:
            self.unplug(kind, rid)
        dev = self._start(self._make(kind, rid))
        self._tables[kind][rid] = dev
        _stable_name(self.device_path(kind, rid), dev.port)
        return dev

    #: the station module's 64-bit address: the robots' base + 256, which no robot's is (a robot's
    #: radio is base + its id, 1..254)
    STATION_ADDRESS = 0x0013A20040000100

    def _station_radio(self) -> None:
        """The station's module: at the arena's centre, heard everywhere in the arena."""
        a = self.sc.arena
        centre = ((a.x_min + a.x_max) / 2.0, (a.y_min + a.y_max) / 2.0)
        reach = 2.0 * math.hypot(a.x_max - a.x_min, a.y_max - a.y_min)
        dev = self._start(XBeeModuleEmulator(self.air, (lambda: centre), address64=self.STATION_ADDRESS, baud=115200,
                                             api_mode=2, node_id="station", range_m=reach))
        self.station_radio = dev
        _stable_name(self.out / "dev" / "station-radio", dev.port)

    def _bodies(self):
        out = []
        for r in self.sc.robots:
            x, y, yaw = self.world.pose(r.id)
            fault, valid = self.mocap_faults.get(r.id), True
            if fault == "silent":
                continue
            if fault == "invalid":
                valid = False
            elif fault == "nan":
                x = float("nan")
            elif isinstance(fault, tuple) and fault[:1] == ("drift",):
                start = self._drifts.setdefault(r.id, (time.monotonic(), x, y, yaw))
                dt = time.monotonic() - start[0]
                x, y, yaw = start[1] + fault[1] * dt, start[2] + fault[2] * dt, start[3]
            elif isinstance(fault, tuple):
                x, y = x + fault[0], y + fault[1]
            if not (isinstance(fault, tuple) and fault[:1] == ("drift",)):
                self._drifts.pop(r.id, None)
            out.append((r.id, f"qbot{r.id}", x, y, yaw, valid))
        return out

    def _write_files(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(self.scenario_path, self.out / "scenario.yaml")
        key_path = self.out / "team.key"
        fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)  # never readable by others
        with os.fdopen(fd, "wb") as fh:
            fh.write(os.urandom(32))
        station = None
        if self.station:
            fd = os.open(self.out / "station.key", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "wb") as fh:
                fh.write(os.urandom(32))  # a key apart: a robot's team key cannot command the team
            station = StationSection(key_file="station.key")
            sf = StationFile(scenario="scenario.yaml", radio=f"xbee://{self.out / 'dev' / 'station-radio'}?baud=115200&mode=api2",
                             overrides=self.overrides, key_file="station.key", team_key_file="team.key",
                             log_dir="station-logs")
            self.station_file = self.out / "station.yaml"
            self.station_file.write_text("# written by `qbot emulate --station`: the station's radio is an emulator\n"
                                         + dump_station_file(sf))
        base_scheme = "kobuki" if self.base_kind == "kobuki" else "create"
        for r in self.sc.robots:
            devices = DevicesSection(
                radio=f"xbee://{self.device_path('radio', r.id)}?baud=115200&mode=api2",
                mocap=(f"natnet://127.0.0.1?rigid_body=qbot{r.id}&up=y&local=127.0.0.1"
                       f"&command_port={self.natnet.command_port}"),
                sensor=f"serial-sensor://{self.device_path('sensor', r.id)}?baud=115200",
                base=f"{base_scheme}://{self.device_path('base', r.id)}",
            )
            rf = RobotFile(robot_id=r.id, scenario="scenario.yaml", devices=devices,
                           overrides=self.overrides, security=SecuritySection(key_file="team.key"), station=station)
            path = self.out / f"robot{r.id}.yaml"
            path.write_text("# written by `qbot emulate`: devices point at the emulators\n" + dump_robot_file(rf))
            self.robot_files[r.id] = path

    def close(self) -> None:
        for dev in reversed(self.devices):
            try:
                dev.close()
            except Exception:  # noqa: BLE001 - closing everything matters more than one error
                pass
        self.devices.clear()
        self.world.close()
        if getattr(self, "_froze", False):
            self._froze = False
            gc.unfreeze()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()


def _stable_name(link: Path, target: str) -> None:
    """Point ``link`` at ``target`` in one step (a new symbolic link renamed over the old)."""
    tmp = link.with_name(link.name + ".new")
    try:
        tmp.unlink()
    except FileNotFoundError:
        pass
    os.symlink(target, tmp)
    os.replace(tmp, link)
