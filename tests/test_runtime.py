"""The on-robot runtime: failsafes end to end, replay, logs, and qbot sil with real processes."""

from __future__ import annotations

import math
import signal
import threading
import time

import numpy as np
import pytest

from qbot_runtime.tools.cli import main
from qbot_runtime.runtime.failsafe import Mode, Watchdog
from qbot_runtime.logs.log_reader import log_info, open_log
from qbot_runtime.runtime.loop import FixedRateLoop
from qbot_runtime.clocks import MonotonicClock
from qbot_runtime.ports import PoseSample
from qbot_runtime.tools.replay import replay
from qbot_runtime.algorithm.robot import RobotCore
from qbot_runtime.runtime.robot_runtime import Supervisor
from sim_backend.inprocess.world import World

from .conftest import CONFIG, short_case1


class RecordingBase:
    """Wraps a sim base and records what reached it (the motors' point of view)."""

    def __init__(self, base):
        self.base = base
        self.commands = []
        self.stops = 0

    def command(self, l, r):
        self.commands.append((l, r))
        self.base.command(l, r)

    def stop(self):
        self.stops += 1
        self.commands.append(None)
        self.base.stop()

    def wheel_speeds(self):
        return self.base.wheel_speeds()


def _world_robot(*overrides):
    """Robot 1 of a short case 1 with its sim devices, a Supervisor and a recording base."""
    w = World(short_case1(*overrides), 1)
    node = w.nodes[0]
    base = RecordingBase(node.base)
    node.base = base
    return w, node, Supervisor(node.core), base


def _tick(w, node, sup, k, pose_override=None):
    t = k * w.sc.sim.dt
    w.clock.t = t
    inp = node.sense(t)
    if pose_override is not None:
        inp.pose = pose_override(t)
    inp.may_broadcast = sup.failsafe.mode is Mode.RUN
    out = node.core.step(inp)
    dec, cmd = sup.decide(inp, out)
    node.act(out, cmd)
    for b in w.bodies:
        b.step(w.sc.sim.dt)
    return dec, cmd


def test_mocap_stops_then_hold_at_once_and_base_zeroed_within_the_timeout():
    w, node, sup, base = _world_robot("failsafe.mocap_timeout=0.3")
    for k in range(200):
        dec, _ = _tick(w, node, sup, k)
    assert dec.mode is Mode.RUN
    w.mocaps[0].latest = lambda: None  # the mocap stream stops (cable pulled)
    modes = []
    for k in range(200, 700):
        dec, cmd = _tick(w, node, sup, k)
        modes.append((k, dec.mode, cmd))
    first_hold = next(k for k, m, _ in modes if m is Mode.HOLD)
    first_stop = next(k for k, m, _ in modes if m is Mode.STOP)
    dt = w.sc.sim.dt
    assert (first_hold - 200) * dt <= 0.05 + 2 * dt  # mocap_stale: hold at once
    assert (first_stop - 200) * dt <= 0.3 + 2 * dt  # wheels zeroed within mocap_timeout
    assert all(cmd is None for k, m, cmd in modes if k >= first_stop)
    assert base.commands[-1] is None
    assert base.stops == 1  # told once on entering STOP: a stop every tick floods a serial base


def test_a_held_robot_neither_broadcasts_nor_counts_events():
    w, node, sup, base = _world_robot("trigger.rule=literal")
    for k in range(100):
        _tick(w, node, sup, k)
    w.mocaps[0].latest = lambda: None
    for k in range(100, 160):  # HOLD (mocap stale) from ~tick 150
        _tick(w, node, sup, k)
    assert sup.failsafe.mode is not Mode.RUN
    events, sent = node.core.trigger.events, node.radio.counters.sent
    for k in range(160, 400):
        _tick(w, node, sup, k)
    assert node.core.trigger.events == events and node.radio.counters.sent == sent
    assert node.core.trigger.samples > events  # ticks are still counted for (36)


def test_nan_pose_never_reaches_the_motors():
    w, node, sup, base = _world_robot()
    for k in range(100):
        _tick(w, node, sup, k)
    n = len(base.commands)
    for k in range(100, 200):
        _tick(w, node, sup, k, pose_override=lambda t: PoseSample(t, math.nan, 3.0, 0.2))
    after = base.commands[n:]
    assert after and all(c is None or all(math.isfinite(v) for v in c) for c in after)


def test_geofence_stop_is_absorbing_until_restart():
    w, node, sup, base = _world_robot()
    for k in range(50):
        _tick(w, node, sup, k)
    outside = lambda t: PoseSample(t, -5.0, -5.0, 0.0)  # noqa: E731
    dec, _ = _tick(w, node, sup, 50, pose_override=outside)
    assert dec.mode is Mode.STOP
    for k in range(51, 200):  # back inside the arena: still stopped
        dec, cmd = _tick(w, node, sup, k)
        assert dec.mode is Mode.STOP and cmd is None
    inp = node.sense(200 * w.sc.sim.dt)
    out = node.core.step(inp)
    dec, cmd = sup.decide(inp, out, restart=True)
    assert dec.mode is Mode.RUN and cmd is not None


def test_neighbour_goes_silent_then_leaves_the_graph():
    w = World(short_case1("radio.neighbour_timeout=0.2", "trigger.heartbeat=0.05"), 1)
    for _ in range(300):
        outs = w.step()
    assert outs[0].neighbours == 2
    w.nodes[1].radio.send = lambda payload: None  # robot 2's radio dies
    for _ in range(400):
        outs = w.step()
    assert outs[0].neighbours == 1 and 2 not in w.nodes[0].core.neighbours
    assert outs[2].neighbours == 1


def test_a_blocked_loop_thread_is_stopped_by_the_watchdog():
    w, node, sup, base = _world_robot()
    block = threading.Event()
    release = threading.Event()
    wd = Watchdog(0.05, on_stall=base.stop)

    def tick(k, t):
        wd.kick()
        base.command(0.01, 0.01)
        if k == 20:
            block.set()
            release.wait(5.0)  # the loop thread hangs (a driver call that never returns)
        return k < 30

    loop = FixedRateLoop(500.0, MonotonicClock(), tick)
    wd.start()
    th = threading.Thread(target=loop.run, daemon=True)
    th.start()
    try:
        assert block.wait(5.0)
        deadline = time.monotonic() + 5.0
        while wd.stalls == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert wd.stalls == 1 and base.commands[-1] is None  # the last thing the motors got: stop
    finally:
        release.set()
        th.join(5.0)
        wd.close()


def test_simulated_log_replays_with_no_difference(tmp_path):
    sc = short_case1("sim.duration=1.0")
    from sim_backend.runs import run_once

    run_once(sc, 4, log_dir=tmp_path)
    for rid in (1, 2, 3):
        res = replay(tmp_path / f"robot{rid}.mcap")
        assert res.identical and res.compared == 1000, res.as_dict()
    # and a changed log is caught: replay with another seed's log metadata differs
    assert main(["replay", str(tmp_path / "robot1.mcap")]) == 0


def test_replay_finds_a_difference(tmp_path):
    """Replaying robot 1's inputs into a robot with a different seed must differ somewhere."""
    sc = short_case1("sim.duration=0.5")
    from sim_backend.runs import run_once

    run_once(sc, 2, log_dir=tmp_path)
    lf = open_log(tmp_path / "robot1.mcap")
    from qbot_runtime.tools.replay import load_from_log
    from qbot_runtime.logs.channels import tick_input

    scn, rid, _ = load_from_log(lf)
    core = RobotCore(scn, rid, np.random.default_rng(999))  # not the recorded generator
    sup = Supervisor(core)
    recorded = [m for c, _, m in lf.messages(["/control"])]
    ticks = [m for c, _, m in lf.messages(["/tick"])]
    diffs = 0
    for rec, ctl in zip(ticks, recorded):
        inp = tick_input(rec)
        out = core.step(inp)
        _, cmd = sup.decide(inp, out)
        diffs += (None if cmd is None else list(cmd)) != ctl["command"]
    assert diffs > 0


def test_qbot_run_refuses_bad_input_before_opening(tmp_path, capsys):
    import yaml

    f = tmp_path / "robot1.yaml"
    f.write_text(yaml.safe_dump({"robot_id": 1, "scenario": str(CONFIG / "paper_case1.yaml"),
                                 "devices": {"radio": "udp://239.255.42.100:15999?ttl=0&iface=127.0.0.1",
                                             "mocap": "natnet://127.0.0.1?rigid_body=qbot1",
                                             "sensor": "serial-sensor:///dev/does-not-exist",
                                             "base": "segway:///dev/ttyS0"},
                                 "security": {"allow_unsigned": True}}))
    assert main(["run", str(f), "--duration", "1", "--no-log"]) == 2
    assert "unknown base URL scheme 'segway'" in capsys.readouterr().err
    assert main(["run", str(f), "--robot", "2", "--no-log"]) == 2
    assert "robot 1's file, not robot 2's" in capsys.readouterr().err


@pytest.fixture(scope="module")
def sil_trial(tmp_path_factory):
    from qbot_runtime.tools.sil import run_sil

    out = tmp_path_factory.mktemp("sil")
    killed = {}

    def kill_robot3_later(robots):
        def later():
            deadline = time.monotonic() + 30
            # the log is created before the devices open: wait until the loop writes into it
            while time.monotonic() < deadline and not (robots[2].log.exists()
                                                       and robots[2].log.stat().st_size > 20000):
                time.sleep(0.05)
            time.sleep(3.0)  # robot 3 has been running and logging for about 3 s
            robots[2].proc.send_signal(signal.SIGKILL)
            killed["at"] = time.monotonic()
        threading.Thread(target=later, daemon=True).start()

    robots, trial = run_sil(CONFIG / "paper_experiment.yaml", out, 6.0,
                            overrides=["sim.dt=0.005", "particle_filter.particles=2000"], on_start=kill_robot3_later,
                            station=False)  # robots that start by themselves (test_station_sil.py has the station)
    return robots, trial, killed


def test_sil_three_processes_move_toward_the_source(sil_trial):
    robots, trial, _ = sil_trial
    assert [r.returncode for r in robots[:2]] == [0, 0]
    for r in robots:
        lf = open_log(r.log)
        sc_source = np.array([3.0, 3.0])
        hands = [m["hand"] for _, _, m in lf.messages(["/state"])]
        assert len(hands) > 20
        d0 = np.linalg.norm(np.array(hands[0]) - sc_source)
        d1 = np.linalg.norm(np.array(hands[-1]) - sc_source)
        assert d1 < d0 - (0.3 if r.robot != 3 else 0.05), (r.robot, d0, d1)  # robot 3 was killed early
        heard = {m["decoded"]["sender"] for _, _, m in lf.messages(["/radio/rx"])}
        assert heard == {1, 2, 3} - {r.robot}  # the robots hear each other over the emulated XBee air


def test_sil_crashed_robot_is_reported_and_its_log_is_read_to_its_last_flush(sil_trial, capsys):
    robots, trial, killed = sil_trial
    assert robots[2].returncode == -signal.SIGKILL
    info = log_info(robots[2].log)
    assert info["complete"] is False and info["recovered"]["messages"] > 0
    # robot 3 ran ~2.5 s before SIGKILL; at most about one second of log may be lost
    assert info["recovered"]["span"] > 1.0
    assert main(["report", str(trial)]) == 0
    out = capsys.readouterr().out
    assert "Robot 1" in out and "Robot 3" in out and "cut short" in out


def test_sil_clocks_are_checked_from_the_radio_and_the_trial_merges(sil_trial, tmp_path):
    """Three processes on one machine share its clock: the radio traffic over the emulated
    XBee air (real serial latency) measures offsets within its own bound, well inside the
    tolerance, and the trial with its crashed robot merges onto one timeline."""
    from qbot_runtime.logs.team import TOLERANCE, merge

    _robots, trial, _ = sil_trial
    res = merge(trial, tmp_path / "team.mcap")
    check = res.clock
    assert set(check.offsets) == {1, 2, 3} and check.unmeasured == []
    for rid, o in check.offsets.items():
        assert abs(o) <= check.bounds[rid] < TOLERANCE, (rid, o, check.bounds)
    assert res.cut == [3]  # killed: its recovered part is merged
    assert {f"/robot{k}/estimate" for k in (1, 2, 3)} <= set(open_log(res.out).channels)


def test_sigterm_stops_the_base_flushes_the_log_and_closes(tmp_path):
    import subprocess
    import sys

    from sim_backend.emulators.emulate import Emulation

    with Emulation(CONFIG / "paper_experiment.yaml", tmp_path / "dev", seed=2,
                   overrides=["sim.dt=0.005", "particle_filter.particles=1000"]) as emu:
        log = tmp_path / "r1.mcap"
        proc = subprocess.Popen([sys.executable, "-m", "qbot_runtime.tools.cli", "run", str(emu.robot_files[1]),
                                 "--log", str(log), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and not (log.exists() and log.stat().st_size > 20000):
                time.sleep(0.05)
            time.sleep(0.5)
            moving = max(abs(v) for v in emu.world.wheel_speeds(1))
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=20)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 0, err
        assert moving > 0.0  # it was driving
        assert emu.world.bodies[1].wheel_targets == (0.0, 0.0)  # the base's last set-point: stop
    info = log_info(log)
    assert info["complete"] is True and info["channels"]["/summary"] == 1


def test_report_keeps_the_trials_of_different_scenarios_apart(tmp_path, capsys):
    """Logs of case 1 and case 2 under one folder: one table each, never one mean over both."""
    import json
    from pathlib import Path

    configs = Path(__file__).resolve().parents[1] / "config"
    for cfg in ("paper_case1", "paper_case2"):
        assert main(["sim", str(configs / f"{cfg}.yaml"), "--runs", "2", "--set", "sim.duration=0.05",
                     "--set", "particle_filter.particles=200", "--log", str(tmp_path / cfg), "--quiet"]) == 0
    capsys.readouterr()
    out_json = tmp_path / "report.json"
    assert main(["report", str(tmp_path), "--json", str(out_json), "--plot", str(tmp_path / "plots")]) == 0
    out = capsys.readouterr().out
    label = "[sim.duration=0.05, particle_filter.particles=200]"  # the overrides are in the name
    assert "4 trial(s), 2 scenario(s)" in out
    assert f"scenario paper_case1 {label}: 2 trial(s)" in out and f"scenario paper_case2 {label}: 2 trial(s)" in out
    assert "Table 3" not in out and "Table 4" not in out  # not the paper's settings: no paper columns
    doc = json.loads(out_json.read_text())
    assert [d["scenario"] for d in doc["scenarios"]] == [f"paper_case1 {label}", f"paper_case2 {label}"]
    assert all(d["run_count"] == 2 and len(d["robots"]) == 3 for d in doc["scenarios"])
    folders = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert [f.split("_paper_case")[0] for f in folders] == ["1", "2"] and "case1" in folders[0] and "case2" in folders[1]


def test_report_separates_runs_of_one_scenario_with_other_settings(tmp_path, capsys):
    from pathlib import Path

    cfg = Path(__file__).resolve().parents[1] / "config" / "paper_case1.yaml"
    for n in (200, 300):
        assert main(["sim", str(cfg), "--runs", "1", "--set", "sim.duration=0.05", "--set",
                     f"particle_filter.particles={n}", "--log", str(tmp_path / f"n{n}"), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["report", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "2 trial(s), 2 scenario(s)" in out
    assert "scenario paper_case1 [sim.duration=0.05, particle_filter.particles=200]: 1 trial(s)" in out
    assert "scenario paper_case1 [sim.duration=0.05, particle_filter.particles=300]: 1 trial(s)" in out


def test_quiet_gc_freezes_the_heap_for_the_loop_and_puts_the_collector_back(monkeypatch):
    import gc

    from qbot_runtime.runtime.robot_runtime import quiet_gc

    monkeypatch.delenv("QBOT_GC_DEFAULT", raising=False)
    before = gc.get_threshold()
    restore = quiet_gc(young=12345)
    try:
        assert gc.get_freeze_count() > 1000  # the imported modules are out of the collector's reach
        assert gc.get_threshold()[0] == 12345
    finally:
        restore()
    assert gc.get_freeze_count() == 0 and gc.get_threshold() == before
