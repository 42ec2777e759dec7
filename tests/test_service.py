"""qbot service: the systemd unit a robot runs under (rendered here, never started)."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from qbot_runtime.errors import ConfigError
from qbot_runtime.tools import service
from qbot_runtime.tools.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _robot_file(tmp_path, station=True, robot_id=3):
    text = f"""robot_id: {robot_id}
scenario: {ROOT / 'config' / 'paper_experiment.yaml'}
devices:
  radio: xbee:///dev/qbot-radio?baud=115200&mode=api2
  mocap: natnet://127.0.0.1?rigid_body=qbot{robot_id}
  sensor: serial-sensor:///dev/qbot-sensor?baud=115200
  base: kobuki:///dev/qbot-base
security:
  key_file: team.key
"""
    if station:
        text += "station:\n  system_id: 250\n  key_file: station.key\n"
    folder = tmp_path / "robot 3 files"  # a space, to check the quoting of ExecStart
    folder.mkdir(exist_ok=True)
    (folder / "team.key").write_bytes(b"\x11" * 32)
    (folder / "station.key").write_bytes(b"\x22" * 32)
    path = folder / f"robot{robot_id}.yaml"
    path.write_text(text)
    return path


def _sections(text):
    out, cur = {}, None
    for line in text.splitlines():
        if line.startswith("["):
            cur = out.setdefault(line.strip("[]"), {})
        elif line and cur is not None:
            k, _, v = line.partition("=")
            cur.setdefault(k, []).append(v)
    return out


#: every key the units use, by section (systemd.unit(5), systemd.service(5), systemd.exec(5), systemd.kill(5))
DOCUMENTED = {"Unit": {"Description", "Wants", "After", "StartLimitIntervalSec"},
              "Service": {"Type", "User", "SupplementaryGroups", "AmbientCapabilities", "CapabilityBoundingSet",
                          "WorkingDirectory", "ExecStart", "Environment", "LimitRTPRIO", "Restart", "RestartSec",
                          "RestartSteps", "RestartMaxDelaySec", "KillSignal", "KillMode", "TimeoutStopSec"},
              "Install": {"WantedBy"}}


@pytest.mark.parametrize("user_mode", [False, True])
@pytest.mark.parametrize("systemd", [252, 254])
def test_the_unit_runs_the_robot_waiting_restarting_and_stopping_gently(tmp_path, user_mode, systemd):
    robot = _robot_file(tmp_path)
    text = service.render_unit(robot, 3, user_mode, robot.parent, "1", python=sys.executable, user="pilot",
                               systemd=systemd)
    sec = _sections(text)
    for name, keys in sec.items():
        assert set(keys) <= DOCUMENTED[name], (name, set(keys) - DOCUMENTED[name])
    s = sec["Service"]
    exec_start = s["ExecStart"][0]
    import shlex

    argv = shlex.split(exec_start)
    assert argv[:4] == [sys.executable, "-m", "qbot_runtime", "run"] and argv[4] == str(robot)
    assert "--realtime" in argv and argv[argv.index("--cpus") + 1] == "1" and argv[argv.index("--robot") + 1] == "3"
    assert s["Restart"] == ["on-failure"] and s["KillSignal"] == ["SIGINT"] and s["KillMode"] == ["mixed"]
    assert ("RestartSteps" in s) == (systemd >= 254)  # the back-off where systemd has it
    assert s["WorkingDirectory"] == [str(robot.parent)]
    assert "time-sync.target" in sec["Unit"]["After"][0]
    if user_mode:
        assert "User" not in s and "AmbientCapabilities" not in s and sec["Install"]["WantedBy"] == ["default.target"]
    else:
        assert s["User"] == ["pilot"] and s["AmbientCapabilities"] == ["CAP_SYS_NICE"]
        assert s["SupplementaryGroups"] == ["dialout"] and sec["Install"]["WantedBy"] == ["multi-user.target"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed here")
def test_systemd_analyze_verifies_the_installed_unit(tmp_path):
    robot = _robot_file(tmp_path)
    import getpass

    text = service.render_unit(robot, 3, False, robot.parent, "1", user=getpass.getuser(), systemd=252)
    unit = tmp_path / service.unit_name(3)
    unit.write_text(text)
    proc = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True)
    problems = [line for line in proc.stderr.splitlines() if unit.name in line or "Unknown" in line]
    assert proc.returncode == 0 and problems == [], proc.stderr


def test_install_writes_the_unit_and_refuses_a_robot_that_would_not_wait(tmp_path, capsys):
    robot = _robot_file(tmp_path)
    out = tmp_path / "units"
    assert main(["service", "install", str(robot), "--out", str(out), "--cpus", "0,1"]) == 0
    unit = out / "qbot-robot3.service"
    assert unit.exists() and "--cpus 0,1" in unit.read_text()
    assert f"wrote {unit}" in capsys.readouterr().out
    lone = _robot_file(tmp_path, station=False, robot_id=2)
    with pytest.raises(ConfigError, match="station"):
        service.install(lone, dest=out)
    assert main(["service", "install", str(lone), "--out", str(out)]) == 2
    assert not (out / "qbot-robot2.service").exists()
    assert main(["service", "install", str(robot), "--out", str(out), "--dir", str(tmp_path / "nope")]) == 2
