"""A station-run rehearsal end to end: real ``qbot run`` and ``qbot station`` processes over the
XBee emulators at 115200 baud, the wheels watched on the emulated bodies."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import pytest

from qbot_runtime.logs.log_reader import open_log
from qbot_runtime.tools.sil import run_sil, station_metrics

from .conftest import CONFIG
from .log_checks import check_log_schemas

FAST = ["sim.dt=0.002", "particle_filter.particles=1000"]


class WheelWatch:
    """Samples every emulated body's wheel speeds (m/s) every 5 ms, with the wall-clock time,
    from the moment the emulators run: what the wheels did, not what the logs say."""

    def __init__(self):
        self.samples: list[tuple[float, dict]] = []
        self._stop = threading.Event()
        self.emu = None

    def __call__(self, emu):
        self.emu = emu
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self):
        ids = [r.id for r in self.emu.sc.robots]
        while not self._stop.wait(0.005):
            self.samples.append((time.time(), {i: self.emu.world.wheel_speeds(i) for i in ids}))

    def close(self):
        self._stop.set()

    def fastest(self, t0: float, t1: float) -> float:
        """Largest wheel speed of any robot between the wall times t0 and t1."""
        return max((abs(v) for t, s in self.samples if t0 <= t <= t1 for pair in s.values() for v in pair), default=0.0)

    def assert_stopped_after(self, sent: float, within: float = 0.25) -> None:
        """The e-stop on the bodies: every base emulator obeyed a zero set-point within ``within``
        s of the station's first copy and no other after it, and every body then came to rest
        as fast as its wheels decelerate (``wheel_accel_max``), and stayed there."""
        world = self.emu.world
        offset = time.time() - time.monotonic()  # the world stamps set-points on the monotonic clock
        end = self.samples[-1][0]
        for rid in world.bodies:
            after = [(t + offset, left, right) for t, left, right in world.commands(rid) if t + offset >= sent]
            assert after, f"robot {rid}: no set-point after the e-stop"
            t_zero = next((t for t, left, right in after if left == 0.0 and right == 0.0), None)
            assert t_zero is not None and t_zero - sent < within, (rid, None if t_zero is None else t_zero - sent)
            assert all(left == 0.0 and right == 0.0 for t, left, right in after if t >= t_zero), rid
            v = max((abs(x) for t, s in self.samples if t <= t_zero for x in s[rid]), default=0.0)
            rest = t_zero + v / world.bodies[rid].wheel_accel_max + 0.05  # braking, and a physics step or two
            moving = [t for t, s in self.samples if t >= rest and any(abs(x) > 0.0 for x in s[rid])]
            assert not moving, f"robot {rid}: wheels turning {moving[0] - sent:.3f} s after the e-stop"
            assert end > rest + 0.3, "watched too briefly after the e-stop"


def after_start(seconds: float, action):
    """An on_start hook of run_sil: ``action(procs)`` in a thread, ``seconds`` after the station says
    the trial starts (the station is the last process). ``hook.join()`` waits for the action: run_sil
    returns when its processes end, which may come first (the action's own process still running)."""
    threads = []

    def hook(procs):
        def later():
            out = procs[-1].out
            deadline = time.monotonic() + 60
            while "trial starts" not in out.read_text(errors="replace"):
                if time.monotonic() > deadline or procs[-1].proc.poll() is not None:
                    return  # no trial: the station's exit status and output say why
                time.sleep(0.05)
            time.sleep(seconds)
            action(procs)
        threads.append(threading.Thread(target=later, daemon=True))
        threads[-1].start()

    def join(timeout: float = 60.0) -> None:
        for t in threads:
            t.join(timeout)
            assert not t.is_alive(), "the action after the start did not end"

    hook.join = join
    return hook


def _station_result(trial):
    lines = [x for x in (trial / "station.out").read_text().splitlines() if x.startswith("{")]
    return json.loads(lines[-1])["station"]


@pytest.fixture(scope="module")
def estop_trial(tmp_path_factory):
    watch = WheelWatch()
    out = tmp_path_factory.mktemp("station-sil")
    try:
        procs, trial = run_sil(CONFIG / "paper_experiment.yaml", out, 4.0, overrides=FAST, estop_at=2.5,
                               emulation_hook=watch)
    finally:
        watch.close()
    return procs, trial, watch


def test_robots_wait_at_zero_until_the_start_then_move_and_the_estop_stops_every_wheel(estop_trial):
    procs, trial, watch = estop_trial
    assert [p.returncode for p in procs] == [0, 0, 0, 0], [p.out.read_text()[-2000:] for p in procs]
    res = _station_result(trial)
    t0 = res["start_time"]
    m = station_metrics(trial)
    assert m["robots_started"] == [1, 2, 3] and m["estop_reached"]
    # armed and waiting: not a wheel turned before the commanded start (the emulators ran well before)
    assert watch.samples[0][0] < t0 - 1.0
    assert watch.fastest(0.0, t0 - 0.002) == 0.0
    # the trial moved the team
    assert watch.fastest(t0, t0 + 2.4) > 0.1
    # the e-stop: from the station's first copy, every wheel of every body at zero within 0.3 s, and held
    lf = open_log(trial / "station.mcap")
    sent = next(t for _, t, msg in lf.messages("/station/command")
                if msg["seq"] == res["estop_seq"] and msg["event"] == "sent")
    assert t0 + 2.4 < sent < t0 + 2.7
    watch.assert_stopped_after(sent)
    # each robot logged the command, what it did and the STOP it caused
    for rid in (1, 2, 3):
        rf = open_log(trial / f"robot{rid}.mcap")
        events = [msg for _, _, msg in rf.messages("/station")]
        stop = [e for e in events if e["event"] == "command" and e["command"] == "stop" and e["seq"] == res["estop_seq"]]
        assert len(stop) == 1 and stop[0]["result"] == "done"  # carried out once, whatever the resends
        assert [e["to"] for e in events if e["event"] == "phase"] == ["armed", "starting", "running"]
        stops = [msg for _, _, msg in rf.messages("/failsafe") if msg.get("to") == "STOP"]
        assert stops and stops[0]["cause"] == "station_stop"


def test_every_log_of_the_rehearsal_has_typed_channels(estop_trial):
    _, trial, _ = estop_trial
    counts = check_log_schemas(trial / "station.mcap")
    assert {"/station/command", "/station/ack", "/station/heartbeat"} <= set(counts)
    for rid in (1, 2, 3):
        assert counts[f"/robot{rid}/status"] > 0 and counts[f"/robot{rid}/state"] > 0
        assert check_log_schemas(trial / f"robot{rid}.mcap")["/station"] >= 5


def test_merge_lays_the_station_log_beside_the_robots(estop_trial, tmp_path):
    from qbot_runtime.logs.team import merge

    _, trial, _ = estop_trial
    res = merge(trial, tmp_path / "team.mcap")
    assert sorted(res.robots) == [1, 2, 3]
    counts = check_log_schemas(tmp_path / "team.mcap")
    assert counts["/station/command"] > 0 and counts["/station/robot2/status"] > 0 and counts["/robot2/station"] > 0
    assert "/robot1/state" in counts and "/station/robot1/state" in counts  # its own, and as the station heard it


def test_the_estop_reaches_every_robot_when_a_fifth_of_the_packets_are_lost(tmp_path):
    watch = WheelWatch()
    try:
        procs, trial = run_sil(CONFIG / "paper_experiment.yaml", tmp_path, 3.0, overrides=FAST + ["radio.loss=0.2"],
                               estop_at=1.5, emulation_hook=watch, seed=5)
    finally:
        watch.close()
    assert [p.returncode for p in procs] == [0, 0, 0, 0]
    m = station_metrics(trial)
    assert m["robots_started"] == [1, 2, 3] and m["estop_reached"], m
    assert watch.emu.air.copies_lost > 0  # the air did lose packets
    res = _station_result(trial)
    sent = next(t for _, t, msg in open_log(trial / "station.mcap").messages("/station/command")
                if msg["seq"] == res["estop_seq"] and msg["event"] == "sent")
    watch.assert_stopped_after(sent)


#: s from the start of the ``qbot estop`` process to the station's first copy of its STOP, at most.
#: Measured in this test on a 2-core machine shared with other test suites, with two CPU burners:
#: 0.40-1.12 s at load 6-10, 0.79-2.39 s at load 11-14 (other suites' burners too). The bound is
#: that worst with 25 % of margin; the trial (5 s, the tool started 1.5 s in) leaves the tool 3.5 s.
#: Before issue 22 the tool took more than 2.3 s under two burners and missed the trial.
TOOL_TO_STATION = 3.0


def test_qbot_estop_goes_through_the_running_station(tmp_path):
    watch = WheelWatch()
    answers = {}

    def estop(procs):
        answers["station_pid"] = procs[-1].proc.pid
        answers["t"] = time.time()
        answers["run"] = subprocess.run([sys.executable, "-m", "qbot_runtime", "estop",
                                         str(tmp_path / "devices" / "station.yaml"), "--json"],
                                        capture_output=True, text=True, timeout=30)

    estop_later = after_start(2.5, estop)  # 1 s of start delay, then 1.5 s of trial; the trial lasts 5 s

    try:
        procs, trial = run_sil(CONFIG / "paper_experiment.yaml", tmp_path, 5.0, overrides=FAST, on_start=estop_later,
                               emulation_hook=watch)
    finally:
        watch.close()
    estop_later.join()  # the tool may outlive the trial: its answer, not a KeyError
    assert [p.returncode for p in procs] == [0, 0, 0, 0], [p.out.read_text()[-2000:] for p in procs]
    run = answers["run"]
    assert run.returncode == 0, run.stdout + run.stderr
    reply = json.loads(run.stdout.strip().splitlines()[-1])
    assert reply["ok"] and reply["results"] == {"1": "done", "2": "done", "3": "done"}
    step, = reply["steps"]  # through the station alone, verified as the station process itself
    assert step["path"] == "station" and step["verified"] and step["pid"] == answers["station_pid"]
    assert f"through the station (pid {answers['station_pid']}): STOP acknowledged by every robot (1, 2, 3)" \
        in run.stderr
    sent = next(t for _, t, msg in open_log(trial / "station.mcap").messages("/station/command")
                if msg["seq"] == step["seq"] and msg["event"] == "sent")  # the station's first copy
    took = {"tool": step["asked_utc"] - answers["t"], "station": sent - step["asked_utc"], "total": sent - answers["t"]}
    print(f"qbot estop: {took['tool']:.3f} s to ask the station, {took['station']:.3f} s to its first copy")
    assert answers["t"] < step["asked_utc"] < sent < answers["t"] + TOOL_TO_STATION, took
    assert watch.fastest(sent - 0.5, sent) > 0.1  # moving before
    watch.assert_stopped_after(sent)  # and stopped, from any shell


def test_qbot_estop_without_a_station_speaks_over_the_radio_itself(tmp_path):
    from sim_backend.emulators.emulate import Emulation

    with Emulation(CONFIG / "paper_experiment.yaml", tmp_path / "devices", overrides=FAST, station=True) as emu:
        procs = [subprocess.Popen([sys.executable, "-m", "qbot_runtime.tools.cli", "run", str(path), "--no-log",
                                   "--quiet", "--duration", "30"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True) for _, path in sorted(emu.robot_files.items())]
        try:
            run = subprocess.run([sys.executable, "-m", "qbot_runtime.tools.cli", "estop", str(emu.station_file),
                                  "--timeout", "20", "--json"], capture_output=True, text=True, timeout=60)
            assert run.returncode == 0, run.stdout + run.stderr
            reply = json.loads(run.stdout.strip().splitlines()[-1])
            assert reply["ok"] and reply["results"] == {"1": "done", "2": "done", "3": "done"}
            assert [s["path"] for s in reply["steps"]] == ["radio"] and "no station runs" in run.stderr
        finally:
            for p in procs:
                p.send_signal(__import__("signal").SIGINT)
            outs = [p.communicate(timeout=30)[0] for p in procs]
    for out in outs:  # each robot heard the stop while it waited, and carried it out once
        assert out.count("station: stop #1: done") == 1, out


def test_a_station_that_dies_mid_trial_stops_every_wheel(tmp_path):
    """failsafe.station_lost (stop, the default) on the bodies: SIGKILL the station 1.5 s into the
    trial; every robot must stop its wheels once station_timeout (1 s) has passed, and stay stopped."""
    import signal

    watch = WheelWatch()
    killed = {}

    def kill(procs):
        procs[-1].proc.send_signal(signal.SIGKILL)
        killed["t"] = time.time()

    kill_station_later = after_start(2.5, kill)  # 1 s of start delay, then 1.5 s of trial

    try:
        procs, trial = run_sil(CONFIG / "paper_experiment.yaml", tmp_path, 4.0, overrides=FAST,
                               on_start=kill_station_later, emulation_hook=watch)
    finally:
        watch.close()
    kill_station_later.join()
    assert [p.returncode for p in procs[:3]] == [0, 0, 0] and procs[3].returncode == -signal.SIGKILL, \
        [(p.returncode, p.out.read_text(errors="replace")[-2000:]) for p in procs]
    t_kill = killed["t"]
    assert watch.fastest(t_kill - 0.5, t_kill) > 0.1  # the team was moving
    for rid in (1, 2, 3):
        stops = [(t, m) for _, t, m in open_log(trial / f"robot{rid}.mcap").messages("/failsafe")
                 if m.get("to") == "STOP"]
        assert stops and stops[0][1]["cause"] == "station_lost"
        # the last heartbeat left up to one period (0.2 s) before the kill, or two when the station
        # process was late by a few ms on a loaded machine; the robot waited station_timeout for it
        assert t_kill + 0.6 < stops[0][0] < t_kill + 1.5
        lost = [m for _, _, m in open_log(trial / f"robot{rid}.mcap").messages("/station")
                if m.get("event") == "station_lost"]
        assert lost and float(lost[0]["detail"].split()[3]) >= 1.0, lost  # "no heartbeat for 1.000 s"
    # on the bodies: the wheels stop by the time the last robot's STOP and its braking are over, and stay stopped
    last = max(t for rid in (1, 2, 3) for _, t, m in open_log(trial / f"robot{rid}.mcap").messages("/failsafe")
               if m.get("to") == "STOP")
    watch.assert_stopped_after(last - 0.01)
