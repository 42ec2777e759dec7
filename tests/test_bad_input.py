"""Bad input to the commands that start robots: one line naming the file, key or flag, exit
status 2, before any device opens and with nothing half-started (issue: 117 inputs tried,
16 gave tracebacks, hangs or were accepted although wrong).

The robot files point at live emulators (``qbot emulate``'s devices); after every refused
input no byte has reached any of them and no guard process was started.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest
import yaml

from qbot_runtime.tools.cli import main
from qbot_runtime.config.scenario import load_scenario
from qbot_runtime.errors import ConfigError
from qbot_runtime.config.limits import check_memory
from sim_backend.emulators.emulate import Emulation

from .conftest import CONFIG


@pytest.fixture(scope="module")
def emu(tmp_path_factory):
    with Emulation(CONFIG / "paper_experiment.yaml", tmp_path_factory.mktemp("bad") / "dev", seed=5,
                   overrides=["sim.dt=0.005", "particle_filter.particles=500"]) as e:
        yield e
        pty = [*e.bases.values(), *e.sensors.values()]
        assert all(d.counters["rx_bytes"] == 0 for d in pty), "a refused input reached a device"
        assert all(x.counters.frames_in == 0 for x in e.xbees.values()), "a refused input reached the radio"
        assert not e.world.commands(1)


def robot_file(emu, tmp_path, name="robot1.yaml", **change):
    """Robot 1's file with ``change`` applied (devices.<kind>=URL, overrides=[...])."""
    doc = yaml.safe_load(emu.robot_files[1].read_text())
    doc["scenario"] = str(emu.robot_files[1].parent / doc["scenario"])
    doc["security"]["key_file"] = str(emu.robot_files[1].parent / doc["security"]["key_file"])
    for k, v in change.items():
        if k.startswith("device_"):
            doc["devices"][k.removeprefix("device_")] = v
        else:
            doc[k] = v
    path = tmp_path / name
    path.write_text(yaml.safe_dump(doc))
    return path


def one_line(capsys, rc_expected=2):
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def run_main(args) -> int:
    try:
        return main(args)
    except SystemExit as exc:  # argparse
        return exc.code


def test_robot_file_that_is_not_utf8(emu, tmp_path, capsys):
    path = tmp_path / "robot1.yaml"
    path.write_bytes(emu.robot_files[1].read_bytes() + b"# caf\xe9\n")
    assert run_main(["run", str(path), "--no-log"]) == 2
    line = one_line(capsys)
    assert str(path) in line and "not UTF-8 text (byte 0xe9 on line" in line


@pytest.mark.parametrize("override,key,reason", [
    ("particle_filter.particles=1000000000", "particle_filter.particles", "must be in 1..100000000"),
    ("particle_filter.particles=100000000000000000000", "particle_filter.particles", "must be in 1..100000000"),
    ("sim.dt=1e-9", "sim.dt", "must be in [1e-05, 0.1] s"),
    ("sim.dt=1e-12", "sim.dt", "must be in [1e-05, 0.1] s"),
    ("sim.dt=30", "sim.dt", "must be in [1e-05, 0.1] s"),
    ("sim.duration=1e8", "sim.duration", "at most 1e+09"),
    ("failsafe.watchdog_timeout=0.005", "failsafe.watchdog_timeout", "at least two control periods"),
    ("failsafe.guard_timeout=0.001", "failsafe.guard_timeout", "must be in [0.02, 10] s"),
    ("failsafe.reopen_backoff=1e300", "failsafe.reopen_backoff", "must be in (0, 60] s"),
    ("failsafe.watchdog_timeout=1e300", "failsafe.watchdog_timeout", "must be in (0, 10] s"),
    ("failsafe.signal_min=1e6", "failsafe.signal_min", "leaves no plausible reading"),
])
def test_scenario_values_out_of_range(emu, tmp_path, capsys, override, key, reason):
    path = robot_file(emu, tmp_path, overrides=["sim.dt=0.005", override])
    assert run_main(["run", str(path), "--no-log"]) == 2
    line = one_line(capsys)
    assert key in line and reason in line


@pytest.mark.parametrize("kind,url,says", [
    ("sensor", "serial-sensor://{dev}/robot1-sensor?timeout=inf", "timeout=inf must be a number in (0, 60]"),
    ("sensor", "serial-sensor://{dev}/robot1-sensor?baud=12345", "baud=12345 must be one of"),
    ("sensor", "serial-sensor://{dev}/robot1-sensor?timout=1", "unknown option(s) timout"),
    ("base", "kobuki://{dev}/robot1-base?rate=1000000000", "rate=1000000000 must be a number in [5, 200]"),
    ("base", "kobuki://{dev}/robot1-base?v_max=nan", "v_max=nan must be a number in [0.01, 0.7]"),
    ("base", "kobuki://{dev}/robot1-base?accel=-1", "accel=-1 must be a number in [0.05, 20]"),
    ("base", "create://{dev}/robot1-base?baud=1", "baud=1 must be one of"),
    ("base", "kobuki://?v_max=0.5", "no serial device path"),
    ("base", "kobuki://{dev}/robot1-base?rate=0.001", "rate=0.001 must be a number in [5, 200]"),
    ("base", "kobuki://{dev}/robot1-base?ticks_per_m=1e-300", "ticks_per_m=1e-300 must be a number in [100, 1e+06]"),
    ("mocap", "natnet://127.0.0.1?rigid_body=qbot1&timeout=inf", "timeout=inf must be a number in (0, 60]"),
    ("mocap", "natnet://127.0.0.1?rigid_body=qbot1&command_port=70000", "command_port=70000 must be a number in [1, 65535]"),
])
def test_device_options_out_of_range(emu, tmp_path, capsys, kind, url, says):
    dev = emu.device_path("base", 1).parent
    path = robot_file(emu, tmp_path, **{f"device_{kind}": url.format(dev=dev)})
    assert run_main(["run", str(path), "--no-log"]) == 2
    line = one_line(capsys)
    assert says in line, line


@pytest.mark.parametrize("value", ["nan", "inf", "-1", "0", "1e999", "soon"])
def test_duration_flag(emu, capsys, value):
    assert run_main(["run", str(emu.robot_files[1]), "--no-log", "--duration", value]) == 2
    line = one_line(capsys)
    assert "--duration" in line and value in line


def test_emulate_and_sim_refuse_what_no_robot_could_run(tmp_path, capsys):
    assert run_main(["emulate", str(CONFIG / "paper_case1.yaml"), "--out", str(tmp_path / "e"),
                     "--set", "particle_filter.particles=1000000000"]) == 2
    assert "particle_filter.particles: must be in" in one_line(capsys)
    assert not (tmp_path / "e").exists()
    assert run_main(["sim", str(CONFIG / "paper_case1.yaml"), "--set", "particle_filter.particles=100000000",
                     "--jobs", "8", "--runs", "8", "--quiet"]) == 2
    line = one_line(capsys)
    assert "particle_filter.particles" in line and "of memory available" in line


def test_memory_check_counts_filters_and_processes():
    sc = load_scenario(CONFIG / "paper_case1.yaml", ["particle_filter.particles=1000000"])
    check_memory(sc, 3, 2, available=10**10)  # 3 x 2 x 1e6 x 160 B = 0.96 GB of 10 GB: fits
    with pytest.raises(ConfigError, match=r"particle_filter.particles: 1000000 particles for 3 filter\(s\) in each "
                                          r"of 40 processes need about 19.2 GB; this machine has 10 GB"):
        check_memory(sc, 3, 40, available=10**10)


def test_memory_check_counts_a_large_teams_arrays_in_the_simulator():
    """The batch world's views of every pair grow as n^3: 1 000 robots need about 1.3 GB a
    process beyond their filters, which a simulator's check counts and a robot's does not."""
    from qbot_runtime.config.limits import team_bytes
    from qbot_runtime.config.scenario import grid_team

    sc = grid_team(load_scenario(CONFIG / "paper_case1.yaml", ["particle_filter.particles=100",
                                                               "arena.y_max=60"]), 1000, spacing=0.5, cols=40)
    assert 1.2e9 < team_bytes(sc) < 1.4e9
    check_memory(sc, 1000, 2, available=10**10)  # 2 x (1.3 GB + 16 MB): fits in 10 GB
    check_memory(sc, 1000, 2, available=10**9)  # a robot's check: its filter only
    with pytest.raises(ConfigError, match=r"robots: a team of 1000 robots needs about 2.\d+ GB in the simulator "
                                          r"\(2 processes at once\); this machine has 1 GB"):
        check_memory(sc, 1000, 2, available=10**9, team_arrays=True)


def test_sigint_while_a_device_opens(tmp_path):
    """The mocap server never answers (a long open timeout): Ctrl-C still ends qbot run at
    once, closing what it opened; the base (opened last) was never touched."""
    with Emulation(CONFIG / "paper_experiment.yaml", tmp_path / "dev", seed=5,
                   overrides=["sim.dt=0.005", "particle_filter.particles=500"]) as own:
        path = robot_file(own, tmp_path, device_mocap="natnet://127.0.0.2?rigid_body=qbot1&command_port=1&timeout=30")
        proc = subprocess.Popen([sys.executable, "-m", "qbot_runtime.tools.cli", "run", str(path), "--no-log", "--quiet"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 20
        while own.xbees[1].counters.frames_in == 0 and time.monotonic() < deadline:
            time.sleep(0.05)  # the radio (opened first) answered its AT queries
        time.sleep(1.0)  # now waiting for the mocap
        assert proc.poll() is None
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
        assert time.monotonic() - t0 < 3.0
        assert proc.returncode == 130 and "interrupted" in err and "Traceback" not in err
        assert own.bases[1].counters["rx_bytes"] == 0 and not own.world.commands(1)


def test_an_existing_file_is_never_overwritten_by_a_log(emu, tmp_path, capsys):
    victim = tmp_path / "robot1.yaml"
    victim.write_text(emu.robot_files[1].read_text())
    before = victim.read_bytes()
    assert run_main(["run", str(robot_file(emu, tmp_path, name="r.yaml")), "--log", str(victim)]) == 2
    line = one_line(capsys)
    assert f"--log {victim}: exists" in line and "--overwrite" in line
    assert victim.read_bytes() == before
