"""Safety round 3, measured on the emulated body: a hung guard, a HOLD that brakes, poses that make sense.

Robot 1 drives at about 0.3 m/s (the leader's speed) on ``qbot emulate``'s devices, the base's
wheels obeying 50 ms late. Each fault is judged by the set-points the emulated base obeyed
and by the body's travel, not by the mode log:

* the base guard process frozen (SIGSTOP): zero on the wheels within 0.5 s of the hang,
  held; a new guard; STOP (``base_lost``) naming the hung guard; Kobuki and Create;
* every HOLD cause (the radio or the sensor unplugged, NaN and 1e300 readings): the robot
  brakes to rest, travel after the HOLD under 0.15 m, zero held while it waits; a device
  replugged after 2 s is back before ``hold_timeout`` and the robot drives on;
* a quarter of the NatNet frames with four bits flipped: no step of the estimated state
  faster than 2 m/s, the implausible poses counted.
"""

from __future__ import annotations

import math
import os
import signal
import time

import pytest

from qbot_runtime.logs.log_reader import open_log
from qbot_runtime.tools.replay import replay
from sim_backend.emulators.emulate import Emulation

from .log_checks import check_log_schemas
from .test_failsafe_wheels import (CONFIG, OVERRIDES, _children, finish, speed, start_robot, wait,
                                   zero_since)

SLOW = OVERRIDES + ["leader.v_max=0.3"]


def lab(tmp_path, base="kobuki", extra=()):
    return Emulation(CONFIG / "paper_experiment.yaml", tmp_path / "dev", seed=5, base=base,
                     overrides=SLOW + list(extra), wheel_delay=0.05, wheel_accel=20.0)


#: the HOLD test isolates the causes it injects: on a machine whose both cores are busy, the
#: robot's own process can go 55-130 ms without reading a pose (measured), a mocap_stale HOLD
#: of its own that would come first (the stale rule is tested on the bodies elsewhere)
NOT_STALE = ["failsafe.mocap_stale=0.3"]


def transitions(log):
    return [m for _, _, m in open_log(log).messages(["/failsafe"]) if "to" in m]


@pytest.mark.parametrize("base", ["kobuki", "create"])
def test_a_hung_guard_is_killed_and_the_wheels_are_zero_within_half_a_second(tmp_path, base):
    log = tmp_path / "r1.mcap"
    with lab(tmp_path, base) as emu:
        proc = start_robot(emu, log)
        guard = None
        try:
            wait(lambda: speed(emu) > 0.2, 30, "driving", proc)
            (guard,) = _children(proc.pid)
            t_hang = time.monotonic()
            os.kill(guard, signal.SIGSTOP)
            time.sleep(2.0)
            # every set-point the base obeyed from 0.5 s after the hang on is zero, and it was told often
            assert zero_since(emu, t_hang + 0.5)
            held = [c for c in emu.world.commands(1) if t_hang + 0.5 < c[0]]
            assert len(held) > 30
            assert emu.world.travel(1, t_hang + 0.6) < 0.01  # at rest (0.5 s + the wheels' 50 ms lag)
            # the hung guard is gone and a new one owns the port
            gone = not os.path.exists(f"/proc/{guard}") or open(f"/proc/{guard}/stat").read().rsplit(")", 1)[1].split()[0] == "Z"
            assert gone
            new = _children(proc.pid)
            assert len(new) == 1 and new[0] != guard
            proc.send_signal(signal.SIGUSR1)  # the operator's restart: the new guard takes set-points
            wait(lambda: speed(emu) > 0.2, 15, "driving again after the restart", proc)
        finally:
            if guard is not None:
                try:
                    os.kill(guard, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            if proc.poll() is None:
                finish(proc)
    recs = [m for _, _, m in open_log(log).messages(["/failsafe"])]
    lost = [r for r in recs if r.get("event") == "lost"]
    assert len(lost) == 1 and lost[0]["device"] == "base" and "the base guard hung" in lost[0]["detail"]
    modes = [(r["to"], r["cause"]) for r in recs if "to" in r]
    assert ("STOP", "base_lost") in modes and modes[-1] == ("RUN", "restart")
    assert any(r.get("event") == "reopened" and r["device"] == "base" for r in recs)


def _unplug(kind):
    def inject(emu):
        emu.unplug(kind, 1)

    def clear(emu):
        emu.replug(kind, 1)
    return inject, clear


def _readings(value):
    def inject(emu):
        emu.signal_faults[1] = value

    def clear(emu):
        emu.signal_faults.pop(1)
    return inject, clear


HOLDS = [("radio unplugged", "radio_lost", *_unplug("radio")),
         ("sensor unplugged", "sensor_lost", *_unplug("sensor")),
         ("NaN readings", "signal_timeout", *_readings(math.nan)),
         ("readings of 1e300", "signal_timeout", *_readings(1e300))]


def test_every_hold_cause_brakes_to_rest_and_a_device_back_within_2_s_clears_it(tmp_path):
    log = tmp_path / "r1.mcap"
    with lab(tmp_path, extra=NOT_STALE) as emu:
        proc = start_robot(emu, log)
        marks = []
        try:
            for what, cause, inject, clear in HOLDS:
                wait(lambda: speed(emu) > 0.25, 30, f"driving before '{what}'", proc)
                t0 = time.monotonic()
                inject(emu)
                # readings keep the robot going until signal_timeout (1 s): the HOLD comes then
                time.sleep(2.0 + (1.0 if cause == "signal_timeout" else 0.0))
                clear(emu)
                marks.append((what, cause, t0, time.monotonic()))
                wait(lambda: speed(emu) > 0.2, 15, f"driving again after '{what}'", proc)
        finally:
            out = finish(proc) if proc.poll() is None else ""
    trs = transitions(log)
    for what, cause, t0, t_clear in marks:
        hold = next(m for m in trs if m["t"] > t0 and m["to"] == "HOLD")
        assert hold["cause"] == cause, (what, hold)
        t_hold = hold["t"]
        assert speed(emu, 0.1, at=t_hold) > 0.2, what  # it was driving when the HOLD came
        rolled = emu.world.travel(1, t_hold, t_clear)
        assert rolled < 0.15, (what, rolled)  # 0.3 m/s at 1.5 m/s^2 is 3 cm; the wheels lag 1.5 cm
        # braked down to zero (the faster wheel at 1.5 m/s^2: at most 0.7 / 1.5 s from the
        # Kobuki's top wheel speed), then told zero while it waits, and at rest
        cmds = [c for c in emu.world.commands(1) if t_hold < c[0] < t_clear]
        t_zero = next(c[0] for c in cmds if c[1:] == (0.0, 0.0))
        assert t_zero - t_hold < 0.7 / 1.5 + 0.1, what
        braking = [max(abs(c[1]), abs(c[2])) for c in cmds if c[0] < t_zero]
        assert all(b >= a - 1e-9 for a, b in zip(braking[1:], braking)), what  # never faster again
        waiting = [c for c in cmds if c[0] > t_zero]
        assert len(waiting) > 20 and all(c[1:] == (0.0, 0.0) for c in waiting), what
        assert emu.world.travel(1, t_zero + 0.1, t_clear) < 0.005, what
        # cleared into RUN, never turned into a STOP: the replugged device was back before hold_timeout
        after = [m for m in trs if m["t"] > t_hold][:1]
        assert after and (after[0]["to"], after[0]["cause"]) == ("RUN", "cleared"), (what, after)
        assert after[0]["t"] - t_hold < 3.0
    assert not any(m["to"] == "STOP" for m in trs)
    assert "sensor: 1 lost, 1 reopened" in out and "radio: 1 lost, 1 reopened" in out
    check_log_schemas(log)


def test_bit_flipped_mocap_frames_never_reach_the_estimator(tmp_path):
    log = tmp_path / "r1.mcap"
    with lab(tmp_path) as emu:
        proc = start_robot(emu, log)
        try:
            wait(lambda: speed(emu) > 0.25, 30, "driving", proc)
            t0 = time.monotonic()
            emu.natnet.flip_bits = 4
            emu.natnet.flip_rate = 0.25
            time.sleep(8.0)
            emu.natnet.flip_rate = 0.0
            flipped = emu.natnet.frames_flipped
            travelled = emu.world.travel(1, t0)
        finally:
            out = finish(proc) if proc.poll() is None else ""
    assert flipped > 150  # a quarter of 8 s at 120 Hz
    summary = [m for _, _, m in open_log(log).messages(["/summary"])][0]["counters"]
    assert summary["implausible_poses"] >= 5  # the flips did reach robot 1's pose
    assert "implausible pose(s) dropped" in out
    states = [m for _, _, m in open_log(log).messages(["/state"])]
    worst = max(math.hypot(b["pose"][0] - a["pose"][0], b["pose"][1] - a["pose"][1]) / (b["t"] - a["t"])
                for a, b in zip(states, states[1:]) if b["t"] > a["t"])
    assert worst < 2.0, worst  # a Qbot tops out at 0.7 m/s
    assert travelled > 1.0  # it drove on, on the good frames
    check_log_schemas(log)
    res = replay(log)  # the gate's decisions are in the log: a replay takes the same ones
    assert res.identical and res.compared > 1000, res.as_dict()
