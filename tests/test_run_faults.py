"""``qbot run`` under device loss, implausible readings and logging faults.

The devices are ``qbot emulate``'s, named by stable names (symbolic links, as udev rules
give a robot); unplugging one closes its pty and removes its name, replugging brings a new
pty under the same name, as a USB adapter that re-enumerates. The run must fail safe
meanwhile (HOLD for the sensor and the radio, STOP for the base), reopen the device, log
every transition with its cause, and say in its summary what happened. A log that cannot
be written is a failsafe event; a log target that cannot be written at all is refused
before any device opens.
"""

from __future__ import annotations

import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import yaml

from qbot_runtime.logs.log_reader import open_log
from qbot_runtime.tools.replay import replay
from sim_backend.emulators.emulate import Emulation

from .log_checks import check_log_schemas
from .test_failsafe_wheels import CONFIG, OVERRIDES, finish, speed, stopped_for, wait, zero_since


def lab(tmp_path, **kw):
    # a longer hold_timeout than the default 3 s: the reopen back-off of a loaded CI machine
    # must not turn the sensor's and the radio's HOLD into a STOP in the middle of the test
    return Emulation(CONFIG / "paper_experiment.yaml", tmp_path / "dev", seed=4,
                     overrides=OVERRIDES + ["failsafe.hold_timeout=10"], **kw)


def run(robot_file, log, **kw):
    return subprocess.Popen([sys.executable, "-m", "qbot_runtime.tools.cli", "run", str(robot_file), "--log", str(log),
                             "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def records(log):
    return [m for _, _, m in open_log(log).messages(["/failsafe"])]


def wait_record(log, pred, what, proc, timeout=20.0):
    """Wait until the (growing) log holds a /failsafe record for which ``pred`` is true."""
    def seen():
        try:
            return any(pred(r) for r in records(log))
        except Exception:  # noqa: BLE001 - a log still being written: try again
            return False
    wait(seen, timeout, what, proc)


def test_lost_devices_are_reopened_while_the_robot_holds_or_stops(tmp_path):
    log = tmp_path / "r1.mcap"
    with lab(tmp_path) as emu:
        proc = run(emu.robot_files[1], log)
        try:
            wait(lambda: speed(emu) > 0.3, 30, "driving", proc)
            cleared = 0
            for kind in ("sensor", "radio"):
                emu.unplug(kind, 1)
                time.sleep(1.0)
                emu.replug(kind, 1)
                wait_record(log, lambda r: r.get("device") == kind and r.get("event") == "reopened",
                            f"the {kind} reopened", proc)
                cleared += 1
                wait_record(log, lambda r, n=cleared: sum(x.get("cause") == "cleared" for x in records(log)) >= n,
                            f"RUN again after the {kind} came back", proc)
            # readings of 1e300: invalid samples, never filter inputs; HOLD once none is valid for 1 s
            emu.signal_faults[1] = 1e300
            time.sleep(1.5)
            emu.signal_faults.pop(1)
            wait_record(log, lambda r: r.get("cause") == "signal_timeout", "HOLD on invalid readings", proc)
            wait(lambda: speed(emu) > 0.3, 15, "driving again after the readings came back", proc)
            # the base: STOP while it is gone, and STOP (zero held) after it is back, until the restart
            emu.unplug("base", 1)
            time.sleep(1.0)
            emu.replug("base", 1)
            wait(lambda: bool(emu.world.commands(1)) and emu.world.commands(1)[-1][1:] == (0.0, 0.0),
                 15, "the new base told zero", proc)
            t_back = time.monotonic()
            time.sleep(1.0)
            assert zero_since(emu, t_back)  # reopened into STOP: zero, held, no motion
            proc.send_signal(signal.SIGUSR1)
            wait(lambda: speed(emu) > 0.3, 15, "driving after the operator's restart", proc)
        finally:
            out = finish(proc) if proc.poll() is None else ""
    recs = records(log)
    events = [(r["device"], r["event"]) for r in recs if "event" in r and r["event"] in ("lost", "reopened")]
    assert events == [("sensor", "lost"), ("sensor", "reopened"), ("radio", "lost"), ("radio", "reopened"),
                      ("base", "lost"), ("base", "reopened")]
    lost = [r for r in recs if r.get("event") == "lost"]
    assert [r["cause"] for r in lost] == ["sensor_lost", "radio_lost", "base_lost"]
    modes = [(r["to"], r["cause"]) for r in recs if "to" in r]
    for expected in [("HOLD", "sensor_lost"), ("HOLD", "radio_lost"), ("HOLD", "signal_timeout"),
                     ("STOP", "base_lost"), ("RUN", "restart")]:
        assert expected in modes, (expected, modes)
    invalid = [r for r in recs if r.get("event") == "invalid_reading"]
    assert invalid and invalid[0]["value"] == 1e300
    summary = [m for _, _, m in open_log(log).messages(["/summary"])][0]["counters"]
    assert summary["invalid_readings"] >= 100  # 1.5 s at the module's 100 Hz
    # the robot reported it in plain words at the end
    assert "sensor: 1 lost, 1 reopened" in out and "base: 1 lost, 1 reopened" in out
    assert "reading(s) outside the plausible range dropped" in out
    # every record of the faults (device events, transitions, timing) has its typed schema
    counts = check_log_schemas(log)
    assert counts["/failsafe"] >= 12 and counts["/timing"] >= 3
    # the log holds what the failsafe judged: a replay takes the same decisions, tick by tick
    res = replay(log)
    assert res.identical and res.compared > 1000, res.as_dict()


def _untouched(emu) -> bool:
    """No byte reached any emulated serial device and no guard opened the base."""
    pty = [*emu.bases.values(), *emu.sensors.values()]
    return (all(d.counters["rx_bytes"] == 0 for d in pty) and not emu.world.commands(1)
            and all(x.counters.frames_in == 0 and x.counters.wrong_baud_bytes == 0 for x in emu.xbees.values()))


def test_a_log_target_that_cannot_be_written_is_refused_before_any_device(tmp_path):
    with lab(tmp_path) as emu:
        for target, says in (("/dev/full", "No space left on device"),
                             ("/proc/qbot-not-a-folder/r1.mcap", "cannot create the log folder")):
            proc = run(emu.robot_files[1], target)
            out, err = proc.communicate(timeout=60)
            assert proc.returncode == 2, err
            lines = [line for line in err.splitlines() if line.strip()]
            assert len(lines) == 1 and target.split("/")[1] in lines[0] and says in lines[0], err
            assert "Traceback" not in err
        assert _untouched(emu)
    assert Path("/dev/full").exists()  # the refused target is never removed


def _file_limit(limit: int):
    def apply():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG instead
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return apply


def test_a_log_that_fills_up_mid_run_is_a_failsafe_event(tmp_path):
    """The disk fills (a file size limit: writes past it fail with EFBIG, as ENOSPC would)."""
    log = tmp_path / "r1.mcap"
    with lab(tmp_path) as emu:
        robot = yaml.safe_load(emu.robot_files[1].read_text())
        robot["overrides"] = list(robot.get("overrides", [])) + ["failsafe.log_error=stop"]
        robot_file = emu.robot_files[1].with_name("robot1-logstop.yaml")
        robot_file.write_text(yaml.safe_dump(robot))
        proc = run(robot_file, log, preexec_fn=_file_limit(400_000))
        try:
            wait(lambda: speed(emu) > 0.3, 30, "driving", proc)
            wait(lambda: stopped_for(emu, 0.5), 30, "the wheels stopped when the log filled", proc)
            time.sleep(0.5)
        finally:
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=30)
    assert proc.returncode == 3, err
    assert "the trial log cannot be written" in err and "the trial log failed" in err
    line = next(x for x in out.splitlines() if "log: writing failed" in x)
    seen_after = float(line.split("seen ")[1].split(" s")[0])
    assert 0.0 <= seen_after < 1.0  # detected within a second of the failed write
    assert "ended in STOP (log_error)" in out
    assert log.stat().st_size <= 400_000
    info = open_log(log)
    assert "/tick" in info.channels  # what was written before the disk filled is readable


def test_two_senders_with_one_id_are_loud_and_a_replay_is_refused(tmp_path):
    """Robot 1 runs; on its air two radios both send as robot 2 (signed with the team key),
    then a capture of robot 3 recorded before robot 1 started is replayed."""
    from qbot_runtime.device_url import open_device
    from qbot_runtime.comm.mavlink_codec import MavlinkCodec, load_key
    from qbot_runtime.comm.packets import StateMessage
    from sim_backend.emulators.xbee_emulator import XBeeModuleEmulator

    log = tmp_path / "r1.mcap"
    with lab(tmp_path) as emu:
        key = load_key(emu.robot_files[1].parent / "team.key")
        # a capture of robot 3, made now, before robot 1 starts
        capture = [MavlinkCodec(3, key=key).encode(StateMessage(3, k * 0.05, (1.0, 1.5), (0.0, 0.0), (3.0, 3.0), k, k))
                   for k in range(40)]
        time.sleep(1.2)  # older than security.max_age (1 s) by the time it is replayed
        extra = [XBeeModuleEmulator(emu.air, (lambda: (1.2, 1.0)), address64=0x0013A200400000A0 + i,
                                    baud=115200, api_mode=2, node_id=f"twin{i}").start() for i in range(2)]
        radios = [open_device("radio", f"xbee://{m.port}?baud=115200&mode=api2") for m in extra]
        proc = run(emu.robot_files[1], log)
        try:
            wait(lambda: speed(emu) > 0.3, 30, "driving", proc)
            codecs = [MavlinkCodec(2, key=key, link_id=i) for i in range(2)]
            for k in range(60):  # two robots configured as robot 2, 20 Hz each
                for i, (radio, codec) in enumerate(zip(radios, codecs)):
                    pos = (1.2 + 0.7 * i, 1.0)
                    radio.send(codec.encode(StateMessage(2, k * 0.05, pos, (0.0, 0.0), (3.0, 3.0), k, k)))
                time.sleep(0.05)
            for frame in capture:  # the replay
                radios[0].send(frame)
                time.sleep(0.01)
            time.sleep(0.5)
        finally:
            out = finish(proc) if proc.poll() is None else ""
            for r in radios:
                r.close()
            for m in extra:
                m.close()
    recs = records(log)
    conflict = [r for r in recs if r.get("event") == "id_conflict"]
    assert conflict and conflict[0]["robot"] == 2 and len(conflict[0]["sources"]) >= 1
    assert "identity conflict: robot id 2" in out
    heard = [m["decoded"] for _, _, m in open_log(log).messages(["/radio/rx"])]
    senders = {m["sender"] for m in heard}
    assert 3 not in senders  # the replayed capture never became a neighbour
    xs = {round(m["x"], 3) for m in heard if m["sender"] == 2}
    assert len(xs) == 1  # only the first source of id 2 was taken: no robot jumping 0.7 m
    check_log_schemas(log)  # the id_conflict records too
