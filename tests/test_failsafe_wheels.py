"""Every STOP of the failsafe table, measured on the emulated body's wheels, not in the mode log.

One ``qbot run`` process (robot 1 of the experiment scenario, stretched over a 20 m arena
so it keeps driving at about 0.5 m/s) runs against ``qbot emulate``'s devices. The
emulated Kobuki's wheels obey 50 ms late (a motor controller's lag) and brake hard, so what
the body rolls after a STOP is what the software let it roll. One fault after another is
injected into the emulators (the mocap stream reports the robot driving out of the arena,
loses the body, drops its tracking flag, jumps 30 m, reports a NaN pose, the base's feedback
stops) and, in-process, the controller produces a NaN torque; each must bring a STOP whose
set-points are zero on the wheels from 0.1 s on, held. A STOP straight from RUN lets the
body roll under 5 cm; one that a HOLD (a brake at 1.5 m/s^2) came before, under 15 cm from
the HOLD on. The operator's restart (SIGUSR1) then drives again.

The guard process is tested the same way: SIGSTOP and SIGKILL of ``qbot run`` leave the
wheels commanded zero within 0.25 s (a process thawed after a second sees the gap in its
ticks, and stays in STOP, cause ``loop_stall``, until the operator's restart).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from qbot_runtime.logs.log_reader import open_log
from sim_backend.emulators.emulate import Emulation

CONFIG = Path(__file__).resolve().parents[1] / "config"
OVERRIDES = ["sim.dt=0.002", "particle_filter.particles=1000", "arena.x_max=20", "arena.y_max=20",
             "source=[18,18]", "leader.v_max=0.5", "robot_model.v_max=0.5"]


def lab(tmp_path, extra=()):
    return Emulation(CONFIG / "paper_experiment.yaml", tmp_path / "dev", seed=3, overrides=OVERRIDES + list(extra),
                     wheel_delay=0.05, wheel_accel=20.0)


def start_robot(emu, log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "qbot_runtime.tools.cli", "run", str(emu.robot_files[1]),
                             "--log", str(log), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def speed(emu, window: float = 0.1, at: float | None = None) -> float:
    """The body's mean speed over the last ``window`` s before ``at`` (now)."""
    at = time.monotonic() if at is None else at
    return emu.world.travel(1, at - window, at) / window


def wait(pred, timeout: float, what: str, proc=None) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"qbot run exited ({proc.returncode}) while waiting for {what}: {proc.stderr.read()}")
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def zero_since(emu, t: float) -> bool:
    """Every set-point obeyed after ``t`` is zero, and there is at least one."""
    cmds = [c for c in emu.world.commands(1) if c[0] > t]
    return bool(cmds) and all(c[1:] == (0.0, 0.0) for c in cmds)


def stopped_for(emu, seconds: float) -> bool:
    return zero_since(emu, time.monotonic() - seconds)


def finish(proc) -> str:
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    return out


FAULTS = [
    # a stream that reports the robot driving out of the arena at a speed it could have: the
    # pose gate takes it, the geofence stops it (early in the run, near the arena's corner)
    ("pose drives out of the arena", "geofence", lambda emu: emu.mocap_faults.__setitem__(1, ("drift", -0.5, -0.5)),
     lambda emu: emu.mocap_faults.pop(1)),
    ("mocap stream loses the body", "mocap_timeout", lambda emu: emu.mocap_faults.__setitem__(1, "silent"),
     lambda emu: emu.mocap_faults.pop(1)),
    ("tracking lost", "mocap_timeout", lambda emu: emu.mocap_faults.__setitem__(1, "invalid"),
     lambda emu: emu.mocap_faults.pop(1)),
    # 30 m in one frame: no robot moves so fast; refused before the estimator (mocap_implausible,
    # a HOLD), and with no valid pose for mocap_timeout a STOP
    ("pose jumps 30 m", "mocap_timeout", lambda emu: emu.mocap_faults.__setitem__(1, (30.0, 0.0)),
     lambda emu: emu.mocap_faults.pop(1)),
    # the NatNet driver reads a NaN pose as an untracked body: HOLD, then STOP by the timeout
    ("NaN pose", "mocap_timeout", lambda emu: emu.mocap_faults.__setitem__(1, "nan"),
     lambda emu: emu.mocap_faults.pop(1)),
    ("base feedback silent", "base_timeout", lambda emu: setattr(emu.bases[1], "muted", True),
     lambda emu: setattr(emu.bases[1], "muted", False)),
]


def test_every_stop_cause_zeroes_the_wheels_and_holds_them(tmp_path):
    log = tmp_path / "r1.mcap"
    with lab(tmp_path) as emu:
        proc = start_robot(emu, log)
        try:
            marks = []
            for what, cause, inject, clear in FAULTS:
                wait(lambda: speed(emu) > 0.4, 30, f"driving before '{what}'", proc)
                inject(emu)
                wait(lambda: stopped_for(emu, 0.3), 5, f"the wheels stopped after '{what}'", proc)
                time.sleep(2.0)
                marks.append((what, cause, time.monotonic()))
                clear(emu)
                # the cause clears (fresh poses, feedback again; a pose stream the gate refused is
                # taken again after mocap_timeout + 0.1 s of poses that agree with each other)
                time.sleep(1.0)
                proc.send_signal(signal.SIGUSR1)  # the operator's restart
            wait(lambda: speed(emu) > 0.2, 30, "driving again after the last restart", proc)
        finally:
            if proc.poll() is None:
                finish(proc)
    transitions = [m for _, _, m in open_log(log).messages(["/failsafe"]) if "to" in m]
    stops = [(m["t"], m["cause"]) for m in transitions if m["to"] == "STOP"]
    assert [c for _, c in stops] == [f[1] for f in FAULTS]
    for (t_stop, cause), (what, _, t_end) in zip(stops, marks):
        # the fault's first transition out of RUN: a STOP, or the HOLD (braking) that came before it
        t_first = max(m["t"] for m in transitions if m["t"] <= t_stop and m["from"] == "RUN")
        v = speed(emu, 0.1, at=t_first)
        rolled = emu.world.travel(1, t_first, t_end)
        assert v > 0.3, (what, v)  # it was driving (about 0.5 m/s, the base weaving) when the fault came
        if t_first == t_stop:
            assert rolled < 0.05, (what, rolled)  # < 5 cm with the 50 ms wheel lag
        else:  # braked at hold_decel (1.5 m/s^2): 8 cm from 0.5 m/s, 2.5 cm of wheel lag, a tick or two
            assert rolled < 0.15, (what, rolled)
        held = [c for c in emu.world.commands(1) if t_stop + 0.1 < c[0] < t_end]
        assert len(held) > 50 and all(c[1:] == (0.0, 0.0) for c in held), what  # zero, at the command rate


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(entry.name))
    return out


def test_sigstop_of_the_run_process_is_caught_by_the_guard(tmp_path):
    log = tmp_path / "r1.mcap"
    with lab(tmp_path) as emu:
        proc = start_robot(emu, log)
        try:
            wait(lambda: speed(emu) > 0.4, 30, "driving", proc)
            t_freeze = time.monotonic()
            os.kill(proc.pid, signal.SIGSTOP)
            time.sleep(1.0)
            os.kill(proc.pid, signal.SIGCONT)
            t_thaw = time.monotonic()
            # zero commanded within 0.25 s of the freeze, and held while frozen
            assert zero_since(emu, t_freeze + 0.25)
            frozen = [c for c in emu.world.commands(1) if t_freeze + 0.25 < c[0] < t_thaw]
            assert len(frozen) > 30 and all(c[1:] == (0.0, 0.0) for c in frozen)
            assert emu.world.travel(1, t_freeze + 0.3, t_thaw) < 0.05
            # thawed, the loop sees a second between two ticks: STOP (loop_stall), still zero
            time.sleep(1.0)
            assert zero_since(emu, t_freeze + 0.25)
            proc.send_signal(signal.SIGUSR1)  # the operator's restart
            wait(lambda: speed(emu) > 0.2, 10, "driving again after the restart", proc)
        finally:
            if proc.poll() is None:
                finish(proc)
    records = [m for _, _, m in open_log(log).messages(["/failsafe", "/watchdog"])]
    guard = [m for m in records if m.get("event") == "guard_stop"]
    assert guard and "no set-point" in guard[0]["detail"]
    modes = [(m["to"], m["cause"]) for m in records if "to" in m]
    stop = modes.index(("STOP", "loop_stall"))  # (a loaded machine may add mocap_stale HOLDs around it)
    assert ("RUN", "restart") in modes[stop:]
    # the thawed client read what its guard said meanwhile: a healthy guard is never taken for a hung one
    assert not [m for m in records if m.get("event") == "lost"]
    from .log_checks import check_log_schemas
    assert check_log_schemas(log)["/watchdog"] >= 1  # the guard's stop, typed like the rest


def test_a_freeze_shorter_than_the_stall_limit_that_the_guard_catches_still_stops_the_run(tmp_path):
    """guard_timeout 0.05 s, watchdog_timeout 0.2 s, a 0.12 s freeze: the guard stops the
    wheels, the thawed loop's own tick gap is no stall; the guard's latch and its report
    keep the wheels at zero, and the run goes to STOP until the operator's restart."""
    import yaml

    log = tmp_path / "r1.mcap"
    with lab(tmp_path) as emu:
        doc = yaml.safe_load(emu.robot_files[1].read_text())
        doc["overrides"] = list(doc.get("overrides", [])) + ["failsafe.guard_timeout=0.05"]
        robot = emu.robot_files[1].with_name("robot1-shortguard.yaml")
        robot.write_text(yaml.safe_dump(doc))
        proc = subprocess.Popen([sys.executable, "-m", "qbot_runtime.tools.cli", "run", str(robot), "--log", str(log),
                                 "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            for _ in range(3):
                wait(lambda: speed(emu) > 0.4, 30, "driving", proc)
                t_freeze = time.monotonic()
                os.kill(proc.pid, signal.SIGSTOP)
                time.sleep(0.12)
                os.kill(proc.pid, signal.SIGCONT)
                time.sleep(1.0)
                assert zero_since(emu, t_freeze + 0.1)  # never driven again by itself
                assert emu.world.travel(1, t_freeze + 0.15) < 0.05
                proc.send_signal(signal.SIGUSR1)  # the operator's restart
        finally:
            if proc.poll() is None:
                finish(proc)
    modes = [(m["to"], m["cause"]) for _, _, m in open_log(log).messages(["/failsafe"]) if "to" in m]
    assert modes.count(("STOP", "loop_stall")) == 3 and modes.count(("RUN", "restart")) == 3


def test_sigkill_of_the_run_process_leaves_the_wheels_stopped(tmp_path):
    log = tmp_path / "r1.mcap"
    with lab(tmp_path) as emu:
        proc = start_robot(emu, log)
        try:
            wait(lambda: speed(emu) > 0.4, 30, "driving", proc)
            guards = _children(proc.pid)
            assert len(guards) == 1  # the guard process owns the base's port
            t_kill = time.monotonic()
            proc.kill()
            proc.wait(timeout=5)
            time.sleep(2.0)
            assert zero_since(emu, t_kill + 0.25)
            assert emu.world.travel(1, t_kill + 0.3) < 0.05
            assert emu.bases[1].last_control == (0, 0)
            # the guard closed the base and exited on its own
            wait(lambda: not Path(f"/proc/{guards[0]}").exists()
                 or "Z" in Path(f"/proc/{guards[0]}/stat").read_text().rsplit(")", 1)[1].split()[0], 5,
                 "the guard to exit")
        finally:
            if proc.poll() is None:
                proc.kill()


def test_a_non_finite_command_stops_the_wheels(tmp_path):
    """The controller yields a NaN torque (a bug, not a device): STOP non_finite, zero held."""
    import threading

    from qbot_runtime.config.robot_file import load_robot_config
    from qbot_runtime.runtime.robot_runtime import RobotRuntime

    # this loop shares the test's process (and its GIL) with every emulator: on a loaded machine
    # it can miss 0.2 s, which is a loop_stall STOP of its own; the stall rule is tested elsewhere
    with lab(tmp_path, extra=["failsafe.watchdog_timeout=1.0"]) as emu:
        rt = RobotRuntime(load_robot_config(emu.robot_files[1]), log_path=tmp_path / "r1.mcap", status=False)
        rt.open()
        step = rt.core.step
        poison = threading.Event()

        def poisoned(inp):
            out = step(inp)
            if poison.is_set():
                out.tau = (math.nan, out.tau[1])
            return out
        rt.core.step = poisoned
        runner = threading.Thread(target=rt.run, daemon=True)
        runner.start()
        try:
            wait(lambda: speed(emu) > 0.4, 30, "driving")
            poison.set()
            wait(lambda: stopped_for(emu, 0.3), 5, "the wheels stopped")
            t_end = time.monotonic() + 2.0
            time.sleep(2.0)
        finally:
            rt.stop_event.set()
            runner.join(10)
            rt.close()
    stops = [(m["t"], m["cause"]) for _, _, m in open_log(tmp_path / "r1.mcap").messages(["/failsafe"])
             if m.get("to") == "STOP"]
    assert [c for _, c in stops] == ["non_finite"]
    t_stop = stops[0][0]
    assert speed(emu, 0.1, at=t_stop) > 0.3  # driving when the STOP came
    assert emu.world.travel(1, t_stop, t_end) < 0.05
    held = [c for c in emu.world.commands(1) if t_stop + 0.1 < c[0] < t_end]
    assert len(held) > 50 and all(c[1:] == (0.0, 0.0) for c in held)
