"""`qbot emulate`, `qbot preflight`, and three robots' real drivers on the emulators.

Nothing here takes an in-process shortcut: the robots open their devices by the URLs in the
robot files that the emulation wrote (XBee modules and bases and signal modules on ptys, the
NatNet server on loopback) and speak the devices' bytes.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from qbot_runtime.tools.cli import main
from qbot_runtime.device_url import open_device
from qbot_runtime.comm.mavlink_codec import MavlinkCodec, load_key
from qbot_runtime.runtime.node import RobotNode
from qbot_runtime.tools.preflight import run_preflight
from qbot_runtime.algorithm.robot import RobotCore
from qbot_runtime.config.robot_file import load_robot_config
from sim_backend.emulators.emulate import Emulation

from .conftest import CONFIG

FAST = ["sim.dt=0.01", "particle_filter.particles=1000"]


@pytest.fixture(scope="module")
def emulation(tmp_path_factory):
    out = tmp_path_factory.mktemp("emu")
    with Emulation(CONFIG / "paper_experiment.yaml", out, seed=1, overrides=FAST) as emu:
        yield emu


def test_emulate_writes_a_robot_file_per_robot(emulation):
    assert sorted(emulation.robot_files) == [1, 2, 3]
    for rid, path in emulation.robot_files.items():
        rc = load_robot_config(path)
        assert rc.robot_id == rid and rc.devices.radio.startswith("xbee:///")
        assert rc.devices.mocap.startswith("natnet://127.0.0.1?rigid_body=qbot")
        assert len(load_key(rc.resolve(rc.file.security.key_file))) == 32


def test_preflight_passes_against_the_emulators(emulation, tmp_path):
    for path in emulation.robot_files.values():
        reports = run_preflight(load_robot_config(path), wait_s=2.0)
        assert [r.kind for r in reports] == ["radio", "mocap", "sensor", "base", "key"]
        assert all(r.ok for r in reports), [(r.kind, r.error) for r in reports]
        radio = reports[0].info
        assert radio["max_payload"] == 84 and radio["firmware"]
        assert reports[1].info["tracked"] is True
        base = reports[3].info  # opened as qbot run opens it: behind its guard process
        assert base["guard_pid"] > 0 and base["guard_timeout"] == 0.2 and base["battery_v"] > 0
    out = tmp_path / "pf.json"
    rc = main(["preflight", str(emulation.robot_files[2]), "--json", str(out), "--log-dir", str(tmp_path)])
    doc = json.loads(out.read_text())
    assert doc["devices_ok"] is True and doc["robot"] == 2
    # and the computer's own checks: the emulated devices' files, this machine's clock and disk
    host = {(h["kind"], h["info"].get("device")): h for h in doc["host"]}
    assert {k for k in host} == {("access", "radio"), ("access", "sensor"), ("access", "base"),
                                 ("clock", None), ("disk", None)}
    assert all(h["ok"] for k, h in host.items() if k[0] in ("access", "disk"))
    assert doc["ok"] is host[("clock", None)]["ok"]  # a clock no daemon set fails the check, and only it
    assert rc == (0 if doc["ok"] else 1)


def _edited(path, tmp_path, overrides=(), **devices):
    import yaml

    data = yaml.safe_load(path.read_text())
    data["devices"].update(devices)
    data["overrides"] = list(data.get("overrides", [])) + list(overrides)
    data["scenario"] = str(path.parent / data["scenario"])
    data["security"]["key_file"] = str(path.parent / data["security"]["key_file"])
    new = tmp_path / "robot.yaml"
    new.write_text(yaml.safe_dump(data))
    return new


class _BaseThatCannotStop:
    """A base whose link died after its last feedback: stop() and close() fail."""

    closed = []

    @classmethod
    def from_url(cls, url, **context):
        return cls()

    def wheel_speeds(self):
        from qbot_runtime.ports import WheelSpeeds

        return WheelSpeeds(time.monotonic(), 0.0, 0.0)

    def info(self):
        return {"model": "test base"}

    def stop(self):
        from qbot_runtime.errors import DeviceIOError

        raise DeviceIOError("the serial link is gone")

    def close(self):
        type(self).closed.append(True)
        raise OSError(5, "Input/output error")


def test_preflight_reports_a_base_that_cannot_be_stopped_and_goes_on(emulation, tmp_path, monkeypatch):
    from qbot_runtime import device_url

    monkeypatch.setitem(device_url.SCHEMES["base"], "stuck", f"{__name__}:_BaseThatCannotStop")
    # an in-process test double cannot run behind the guard process: the guard is off for it
    bad = _edited(emulation.robot_files[1], tmp_path, base="stuck:///dev/null", overrides=["failsafe.guard=false"])
    reports = run_preflight(load_robot_config(bad), wait_s=0.5)
    assert [r.kind for r in reports] == ["radio", "mocap", "sensor", "base", "key"]
    base = reports[3]
    assert not base.ok and "stop failed: the serial link is gone" in base.error and "close failed" in base.error
    assert _BaseThatCannotStop.closed == [True]  # close was tried after stop failed
    assert reports[4].ok  # the checks after the base still ran


def test_preflight_names_what_is_missing(emulation, tmp_path, capsys):
    path = emulation.robot_files[1]
    bad = _edited(path, tmp_path, sensor="serial-sensor:///dev/does-not-exist?baud=115200")
    assert main(["preflight", str(bad), "--wait", "0.5"]) == 1
    out = capsys.readouterr().out
    assert "[FAIL] sensor" in out and "/dev/does-not-exist" in out and "missing or failing: sensor" in out
    # a module that does not answer at the configured baud rate
    slow = _edited(path, tmp_path, radio=load_robot_config(path).devices.radio.replace("115200", "9600"))
    assert main(["preflight", str(slow), "--wait", "0.5"]) == 1
    assert "[FAIL] radio" in capsys.readouterr().out


def test_preflight_refuses_a_key_of_the_wrong_size(emulation, tmp_path, capsys):
    key = tmp_path / "short.key"
    key.write_bytes(b"\x01" * 16)
    import yaml

    bad = _edited(emulation.robot_files[3], tmp_path)
    data = yaml.safe_load(bad.read_text())
    data["security"]["key_file"] = str(key)
    bad.write_text(yaml.safe_dump(data))
    assert main(["preflight", str(bad), "--wait", "0.5"]) == 1
    out = capsys.readouterr().out
    assert "[FAIL] key" in out and "short.key" in out


def test_unknown_url_scheme_is_one_clear_error(emulation, tmp_path, capsys):
    bad = _edited(emulation.robot_files[1], tmp_path, base="segway:///dev/ttyS9")
    assert main(["preflight", str(bad), "--wait", "0.5"]) == 1
    assert "unknown base URL scheme 'segway'" in capsys.readouterr().out


def test_three_robots_exchange_signed_states_and_read_poses(emulation):
    nodes, codecs, devices = [], [], []
    try:
        for rid, path in sorted(emulation.robot_files.items()):
            rc = load_robot_config(path)
            radio = open_device("radio", rc.devices.radio)
            mocap = open_device("mocap", rc.devices.mocap)
            sensor = open_device("sensor", rc.devices.sensor)
            base = open_device("base", rc.devices.base, robot_model=rc.scenario.robot_model)
            devices += [radio, mocap, sensor, base]
            codec = MavlinkCodec(rid, key=load_key(rc.resolve(rc.file.security.key_file)))
            core = RobotCore(rc.scenario, rid, np.random.default_rng(rid))
            nodes.append(RobotNode(core, mocap, sensor, base, radio, codec))
            codecs.append(codec)
        dt = nodes[0].core.dt
        t0 = time.monotonic()
        k = 0
        outs = None
        while time.monotonic() - t0 < 3.0:  # three seconds of the robots' own loop at 100 Hz
            outs = [node.tick(k * dt) for node in nodes]
            k += 1
            delay = t0 + k * dt - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        for node, codec, out in zip(nodes, codecs, outs):
            others = {1, 2, 3} - {node.core.id}
            assert set(node.core.neighbours.senders()) == others  # heard both others over the XBee air
            assert codec.counters.accepted >= 2 and codec.counters.bad_signature == 0
            assert node.bad_packets == 0 and node.core.pf.updates > 10  # signal readings arrived
            truth = emulation.world.hand(node.core.id)
            assert out.has_state and np.hypot(out.hand[0] - truth[0], out.hand[1] - truth[1]) < 0.05
            assert all(np.isfinite(out.tau))
    finally:
        for dev in devices:
            dev.close()


def test_qbot_emulate_prints_ready_and_stops_on_sigint(tmp_path):
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "qbot_runtime.tools.cli", "emulate", str(CONFIG / "paper_case1.yaml"),
                             "--out", str(tmp_path), "--base", "create", "--set", "particle_filter.particles=100"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines = []
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if line.strip() == "ready" or not line:
                break
        assert lines[-1].strip() == "ready", lines
        assert sorted(p.name for p in tmp_path.glob("robot*.yaml")) == ["robot1.yaml", "robot2.yaml", "robot3.yaml"]
        assert load_robot_config(tmp_path / "robot2.yaml").devices.base.startswith("create:///")
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
        assert proc.returncode == 0 and "stopped" in out and "Traceback" not in err
    finally:
        if proc.poll() is None:
            proc.kill()


def test_emulate_refuses_a_team_the_radio_cannot_address(tmp_path):
    """Robot ids over 254 (a batch-simulator study) have no XBee/MAVLink address: qbot emulate
    says so before it starts any emulator or writes a robot file."""
    from qbot_runtime.errors import ConfigError
    from sim_backend.emulators.emulate import Emulation

    from .conftest import CONFIG

    with pytest.raises(ConfigError, match=r"robots\.0\.id: robot id 300 is over 254: qbot emulate"):
        Emulation(CONFIG / "paper_case1.yaml", tmp_path / "out", overrides=["robots.0.id=300"])
    assert not (tmp_path / "out").exists()
