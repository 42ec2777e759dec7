"""One conformance suite per port, run against the in-process sim device and every real driver.

Each rig builds the port under test and a handle on the truth behind it:

- radio: the sim channel, two UDP radios on loopback multicast, two XBee drivers on two
  emulated modules (ptys);
- mocap: the sim mocap, the NatNet driver on the loopback NatNet server (3.1 and 4.1);
- sensor: the sim sensor, the serial-sensor driver on the signal-module emulator (pty);
- base: the sim base, the Create and Kobuki drivers on their emulators (ptys), and the
  Kobuki behind the guard process.

The same assertions run on every rig: what the runtime relies on from the port. With
QBOT_HW_RADIO (two URLs), QBOT_HW_MOCAP, QBOT_HW_SENSOR or QBOT_HW_BASE set, a `hardware` rig
runs them on a real device too.
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import time

import numpy as np
import pytest

from qbot_runtime.config.scenario import MocapSection, RobotModelSection
from qbot_runtime.device_url import open_device
from qbot_runtime.errors import PacketError
from qbot_runtime.ports import PoseSample, SignalSample, WheelSpeeds
from qbot_runtime.algorithm.signal_model import SignalModel
from sim_backend.inprocess.devices import SimClock, SimMocap, SimMotorBase, SimRadioChannel, SimSignalSensor
from sim_backend.dynamics import QbotBody

P = RobotModelSection()


def wait_for(fn, timeout=5.0, step=None):
    """Call ``fn`` until it returns something truthy, or fail after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        out = fn()
        if out:
            return out
        if time.monotonic() > deadline:
            raise AssertionError(f"nothing within {timeout} s")
        (step or (lambda: time.sleep(0.005)))()


# ------------------------------------------------------------------------- real hardware
#: the same suite on real devices, when their URLs are given (off by default; see the README)
HW = {"radio": "QBOT_HW_RADIO", "mocap": "QBOT_HW_MOCAP", "sensor": "QBOT_HW_SENSOR", "base": "QBOT_HW_BASE"}


def hardware(kind: str) -> list[str]:
    """["hardware"] when the environment names a real device of ``kind``, else nothing."""
    return ["hardware"] if os.environ.get(HW[kind]) else []


def needs_truth(rig) -> None:
    """A test that moves what the device measures cannot run on a real device."""
    if getattr(rig, "hardware", False):
        pytest.skip("moves the truth behind the port: emulators only")


# ------------------------------------------------------------------------------------ radio
class SimRadioRig:
    def __init__(self):
        self.clock = SimClock()
        ch = SimRadioChannel(self.clock, 5.0, 0.0, 0.0, np.random.default_rng(0))
        self.a = ch.endpoint(QbotBody(0, 0, 0, 0, 0, P), "a")
        self.b = ch.endpoint(QbotBody(1, 0, 0, 0, 0, P), "b")

    def advance(self):
        self.clock.t += 0.001

    def close(self):
        pass


class UdpRadioRig:
    def __init__(self):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        s.close()
        url = f"udp://239.255.42.100:{port}?ttl=0&iface=127.0.0.1"
        self.a = open_device("radio", url)
        self.b = open_device("radio", url)

    def advance(self):
        time.sleep(0.002)

    def close(self):
        self.a.close()
        self.b.close()


class XBeeRadioRig:
    def __init__(self):
        from sim_backend.emulators.xbee_emulator import XBeeAir, XBeeModuleEmulator

        self.air = XBeeAir(np.random.default_rng(0), range_m=5.0)
        self.mods = [XBeeModuleEmulator(self.air, lambda: (0.0, 0.0), 0x0013A20040000001, node_id="a"),
                     XBeeModuleEmulator(self.air, lambda: (1.0, 0.0), 0x0013A20040000002, node_id="b")]
        for m in self.mods:
            m.start()
        self.a = open_device("radio", f"xbee://{self.mods[0].port}?baud=115200&mode=api2")
        self.b = open_device("radio", f"xbee://{self.mods[1].port}?baud=115200&mode=api2")

    def advance(self):
        time.sleep(0.002)

    def close(self):
        for r in (self.a, self.b):
            r.close()
        for m in self.mods:
            m.close()


class HardwareRadioRig:
    """Two real radios on this computer, QBOT_HW_RADIO="URL_A,URL_B" (e.g. two XBees)."""

    hardware = True

    def __init__(self):
        a, b = (u.strip() for u in os.environ[HW["radio"]].split(","))
        self.a, self.b = open_device("radio", a), open_device("radio", b)

    def advance(self):
        time.sleep(0.002)

    def close(self):
        for r in (self.a, self.b):
            r.close()


@pytest.fixture(params=["sim", "udp", "xbee"] + hardware("radio"))
def radio_rig(request):
    rig = {"sim": SimRadioRig, "udp": UdpRadioRig, "xbee": XBeeRadioRig, "hardware": HardwareRadioRig}[request.param]()
    yield rig
    rig.close()


def _collect(rig, radio, n, timeout=5.0):
    got = []
    deadline = time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        rig.advance()
        got += radio.poll()
    return got


def test_radio_delivers_broadcasts_in_order_not_to_the_sender(radio_rig):
    rig = radio_rig
    assert rig.a.max_payload >= 50  # a signed QBOT_STATE frame
    frames = [bytes([k]) * 40 for k in range(1, 6)]
    got = []
    for f in frames:  # a few ms apart, as a robot's events are (a burst would overflow an XBee)
        assert rig.a.send(f) is None  # returns at once, nothing to wait for
        for _ in range(3):
            rig.advance()
            got += rig.b.poll()
    got += _collect(rig, rig.b, len(frames) - len(got))
    assert [p for p, _ in got] == frames
    assert all(meta.t is not None for _, meta in got)
    rig.advance()
    assert rig.a.poll() == []  # no echo of its own frames
    assert rig.a.counters.sent >= len(frames)


def test_radio_refuses_oversize_payload_with_packet_error(radio_rig):
    rig = radio_rig
    sent = rig.a.counters.sent
    with pytest.raises(PacketError):
        rig.a.send(bytes(rig.a.max_payload + 1))
    assert rig.a.counters.sent == sent
    assert _collect(rig, rig.b, 1, timeout=0.3) == []


def test_radio_poll_is_non_blocking_and_close_idempotent(radio_rig):
    rig = radio_rig
    assert rig.b.poll() == []
    rig.a.close()
    rig.a.close()


# ------------------------------------------------------------------------------------ mocap
class Truth:
    def __init__(self):
        self.x, self.y, self.yaw, self.valid = 1.0, 2.0, 0.5, True

    def set(self, x, y, yaw, valid=True):
        self.x, self.y, self.yaw, self.valid = x, y, yaw, valid


class SimMocapRig:
    def __init__(self):
        self.truth = Truth()
        self.body = QbotBody(1.0, 2.0, 0.5, 0.0, 0.0, P)
        self.clock = SimClock()
        self.port = SimMocap(self.body, MocapSection(rate=120.0), self.clock, np.random.default_rng(0))

    def set(self, x, y, yaw, valid=True):
        self.body.x, self.body.y, self.body.theta = x, y, yaw
        self.port.tracking_valid = valid

    def advance(self):
        self.clock.t += 0.001

    def close(self):
        self.port.close()


class NatNetRig:
    def __init__(self, version):
        from sim_backend.emulators.natnet_server import NatNetServer

        self.truth = Truth()
        t = self.truth
        self.server = NatNetServer(lambda: [(1, "qbot1", t.x, t.y, t.yaw, t.valid), (2, "qbot2", 5.0, 5.0, 0.0, True)],
                                   natnet_version=version, rate_hz=240.0)
        self.server.start()
        self.port = open_device("mocap", f"natnet://127.0.0.1?rigid_body=qbot1&local=127.0.0.1"
                                         f"&command_port={self.server.command_port}")

    def set(self, x, y, yaw, valid=True):
        self.truth.set(x, y, yaw, valid)

    def advance(self):
        time.sleep(0.002)

    def close(self):
        self.port.close()
        self.server.close()


class HardwareMocapRig:
    """The real mocap, QBOT_HW_MOCAP="natnet://MOTIVE?rigid_body=qbot1&..." with the body tracked
    and still: the tests that move the truth cannot run on it."""

    hardware = True

    def __init__(self):
        self.port = open_device("mocap", os.environ[HW["mocap"]])

    def advance(self):
        time.sleep(0.002)

    def close(self):
        self.port.close()


@pytest.fixture(params=["sim", "natnet-3.1", "natnet-4.1"] + hardware("mocap"))
def mocap_rig(request):
    if request.param == "sim":
        rig = SimMocapRig()
    elif request.param == "hardware":
        rig = HardwareMocapRig()
    else:
        major, minor = request.param.split("-")[1].split(".")
        rig = NatNetRig((int(major), int(minor)))
    yield rig
    rig.close()


def _pose_near(rig, x, y, yaw, valid=True, timeout=5.0):
    def check():
        rig.advance()
        p = rig.port.latest()
        if isinstance(p, PoseSample) and p.valid == valid and (
                not valid or (abs(p.x - x) < 1e-4 and abs(p.y - y) < 1e-4 and abs(math.remainder(p.yaw - yaw, math.tau)) < 1e-4)):
            return p
        return None
    return wait_for(check, timeout, step=lambda: None)


def _first_pose(rig, timeout=5.0):
    """The first valid pose: on hardware wherever the body is; on a rig, the truth's start."""
    if getattr(rig, "hardware", False):
        def check():
            rig.advance()
            p = rig.port.latest()
            return p if isinstance(p, PoseSample) and p.valid else None
        return wait_for(check, timeout, step=lambda: None)
    return _pose_near(rig, 1.0, 2.0, 0.5)


def test_mocap_reports_the_pose_and_follows_it(mocap_rig):
    rig = mocap_rig
    needs_truth(rig)
    _pose_near(rig, 1.0, 2.0, 0.5)
    rig.set(-3.0, 4.5, -2.5)
    p = _pose_near(rig, -3.0, 4.5, -2.5)
    assert math.isfinite(p.t)


def test_mocap_never_returns_the_same_frame_twice(mocap_rig):
    rig = mocap_rig
    _first_pose(rig)
    seen = []
    deadline = time.monotonic() + 0.3
    while time.monotonic() < deadline:
        rig.advance()
        p = rig.port.latest()
        if p is not None:
            seen.append(p.t)
    assert seen and len(seen) == len(set(seen)) and seen == sorted(seen)


def test_mocap_tracking_lost_is_flagged(mocap_rig):
    rig = mocap_rig
    needs_truth(rig)
    rig.set(1.0, 2.0, 0.5, valid=False)
    _pose_near(rig, 0, 0, 0, valid=False)


# ----------------------------------------------------------------------------------- sensor
class SimSensorRig:
    def __init__(self):
        self.clock = SimClock()
        self.body = QbotBody(4.0, 0.0, 0.0, 0.0, 0.0, P)
        self.model = SignalModel(noise_variance=0.0)
        self.port = SimSignalSensor(self.body, (0.0, 0.0), self.model, 100.0, self.clock, np.random.default_rng(0))

    def set(self, value):
        # move the body so the noise-free field reads ``value`` at the hand point
        d = math.exp((self.model.offset - value) / self.model.path_coeff)
        self.body.x = d - P.hand_offset

    def advance(self):
        self.clock.t += 0.001

    def close(self):
        self.port.close()


class SerialSensorRig:
    def __init__(self):
        from sim_backend.emulators.signal_emulator import SignalModuleEmulator

        self.value = -70.0
        self.emu = SignalModuleEmulator(lambda: self.value, rate_hz=200.0)
        self.emu.start()
        self.port = open_device("sensor", f"serial-sensor://{self.emu.port}?baud=115200")

    def set(self, value):
        self.value = value

    def advance(self):
        time.sleep(0.002)

    def close(self):
        self.port.close()
        self.emu.close()


class HardwareSensorRig:
    """The real signal module, QBOT_HW_SENSOR="serial-sensor:///dev/ttyACM0?baud=115200"."""

    hardware = True

    def __init__(self):
        self.port = open_device("sensor", os.environ[HW["sensor"]])

    def set(self, value):
        pass  # the field is what it is

    def advance(self):
        time.sleep(0.002)

    def close(self):
        self.port.close()


@pytest.fixture(params=["sim", "serial-sensor"] + hardware("sensor"))
def sensor_rig(request):
    rig = {"sim": SimSensorRig, "serial-sensor": SerialSensorRig, "hardware": HardwareSensorRig}[request.param]()
    yield rig
    rig.close()


def test_sensor_reads_the_field_and_follows_it(sensor_rig):
    rig = sensor_rig
    needs_truth(rig)
    for value in (-72.5, -65.25):
        rig.set(value)

        def check():
            rig.advance()
            s = rig.port.read()
            return s if isinstance(s, SignalSample) and abs(s.value - value) < 1e-3 else None
        wait_for(check, 5.0, step=lambda: None)


def test_sensor_never_returns_a_sample_twice(sensor_rig):
    rig = sensor_rig
    rig.set(-70.0)
    seen = []
    deadline = time.monotonic() + 0.3
    while time.monotonic() < deadline:
        rig.advance()
        s = rig.port.read()
        if s is not None:
            seen.append(s.t)
    assert len(seen) >= 2 and len(seen) == len(set(seen))


# ------------------------------------------------------------------------------------- base
class Wheels:
    """The emulated base's wheels: set-points arrive, speeds follow at once."""

    def __init__(self):
        self.left = self.right = 0.0

    def set(self, left, right):
        self.left, self.right = left, right

    def get(self):
        return self.left, self.right


class SimBaseRig:
    def __init__(self):
        self.clock = SimClock()
        self.body = QbotBody(0, 0, 0, 0, 0, P)
        self.port = SimMotorBase(self.body, P, self.clock)

    def advance(self):
        self.body.step(0.001)
        self.clock.t += 0.001

    def wheel_speeds(self):
        return self.body.wheel_linear_speeds()

    def close(self):
        self.port.close()


class SerialBaseRig:
    def __init__(self, kind):
        from sim_backend.emulators.create_emulator import CreateEmulator
        from sim_backend.emulators.kobuki_emulator import KobukiEmulator

        self.wheels = Wheels()
        guarded = kind.endswith("-guarded")
        kind = kind.removesuffix("-guarded")
        emu_cls = CreateEmulator if kind == "create" else KobukiEmulator
        self.emu = emu_cls(self.wheels.set, self.wheels.get)
        self.emu.start()
        if guarded:  # the same port behind the guard process (drivers/base_guard.py)
            from drivers.base_guard import GuardedBase
            from qbot_runtime.device_url import parse_url

            self.port = GuardedBase.from_url(parse_url(f"{kind}://{self.emu.port}"), P, timeout=1.0)
        else:
            self.port = open_device("base", f"{kind}://{self.emu.port}", robot_model=P)

    def advance(self):
        time.sleep(0.002)

    def wheel_speeds(self):
        return self.wheels.get()

    def close(self):
        with contextlib.suppress(Exception):
            self.port.close()
        self.emu.close()


class HardwareBaseRig:
    """The real base, QBOT_HW_BASE="kobuki:///dev/ttyUSB1" (the robot on blocks: the wheels
    turn); its own encoders are the truth."""

    hardware = True

    def __init__(self):
        self.port = open_device("base", os.environ[HW["base"]], robot_model=P)
        self._last = (0.0, 0.0)

    def advance(self):
        time.sleep(0.002)

    def wheel_speeds(self):
        ws = self.port.wheel_speeds()
        if ws is not None:
            self._last = (ws.left * P.wheel_radius, ws.right * P.wheel_radius)
        return self._last

    def close(self):
        with contextlib.suppress(Exception):
            self.port.close()


@pytest.fixture(params=["sim", "create", "kobuki", "kobuki-guarded"] + hardware("base"))
def base_rig(request):
    if request.param == "hardware":
        rig = HardwareBaseRig()
    else:
        rig = SimBaseRig() if request.param == "sim" else SerialBaseRig(request.param)
    yield rig
    rig.close()


def _drive(rig, tau_l, tau_r, until, timeout=5.0):
    def check():
        rig.port.command(tau_l, tau_r)
        rig.advance()
        return until(*rig.wheel_speeds())
    wait_for(check, timeout, step=lambda: None)


def test_base_forward_torque_drives_both_wheels_forward_then_stop_zeroes(base_rig):
    rig = base_rig
    _drive(rig, 0.02, 0.02, lambda l, r: l > 0.05 and r > 0.05)
    l, r = rig.wheel_speeds()
    assert l == pytest.approx(r, rel=0.05)
    rig.port.stop()

    def stopped():
        rig.advance()
        l, r = rig.wheel_speeds()
        return abs(l) < 1e-3 and abs(r) < 1e-3
    if isinstance(rig, SimBaseRig):  # torque-driven: stop removes the torque, friction is not modelled
        assert (rig.body.tau_l, rig.body.tau_r) == (0.0, 0.0)
    else:
        wait_for(stopped, 5.0, step=lambda: None)


def test_base_differential_torque_turns_left(base_rig):
    rig = base_rig
    _drive(rig, -0.01, 0.01, lambda l, r: r > 0.02 and l < -0.02)


def test_base_reports_wheel_speeds_and_closes_twice(base_rig):
    rig = base_rig
    ws = wait_for(lambda: (rig.advance(), rig.port.wheel_speeds())[1], 5.0, step=lambda: None)
    assert isinstance(ws, WheelSpeeds) and math.isfinite(ws.left) and math.isfinite(ws.right)
    rig.port.close()
    rig.port.close()
