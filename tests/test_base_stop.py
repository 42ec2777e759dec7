"""STOP means zero on the wheels, held; HOLD's brake never follows the encoders (issue: the Kobuki
STOP crept on at the wheels' own speed); the guard process stops the wheels of a client
that goes silent or dies.

Each base driver runs against its byte-level emulator over a pty, in this process or
behind the guard process; the emulator's wheels
obey the set-points 50 ms late (:class:`sim_backend.emulators.realtime.LaggingWheels`), the way a
real motor controller lags, and feed the encoders the driver reads back."""

from __future__ import annotations

import time

import pytest

from drivers.base_guard import GuardedBase
from qbot_runtime.config.scenario import RobotModelSection
from qbot_runtime.device_url import open_device, parse_url
from sim_backend.emulators.create_emulator import CreateEmulator
from sim_backend.emulators.kobuki_emulator import KobukiEmulator
from sim_backend.emulators.realtime import LaggingWheels

MODEL = RobotModelSection()
BASES = {
    "kobuki": (KobukiEmulator, "kobuki://{port}?v_max=0.5&accel=1.0"),
    "create-encoders": (CreateEmulator, "create://{port}?v_max=0.5&accel=1.0&wheels=encoders"),
    "create-requested": (CreateEmulator, "create://{port}?v_max=0.5&accel=1.0"),
}


@pytest.fixture(params=sorted(BASES) + ["kobuki-guarded"])
def rig(request):
    name = request.param.removesuffix("-guarded")
    emu_cls, url = BASES[name]
    wheels = LaggingWheels(delay=0.05)
    emu = emu_cls(wheels.set, wheels.get).start()
    url = url.format(port=emu.port)
    if request.param.endswith("-guarded"):  # the serial port owned by the guard process
        base = GuardedBase.from_url(parse_url(url), MODEL, timeout=0.2)
    else:
        base = open_device("base", url, robot_model=MODEL)
    yield base, wheels, emu
    base.close()
    emu.close()


def drive_for(base, seconds: float, tau=(0.05, 0.05)) -> None:
    """A 1 kHz control loop commanding constant torques (the driver's own clock)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        base.command(*tau)
        time.sleep(0.001)


def watch(wheels, seconds: float, every: float = 0.005):
    """(t, commanded, wheel speeds) sampled for ``seconds``."""
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        out.append((time.monotonic(), wheels.commanded(), wheels.get()))
        time.sleep(every)
    return out


def test_stop_zeroes_set_point_and_wheels_within_100_ms_and_holds_for_3_s(rig):
    base, wheels, emu = rig
    drive_for(base, 1.0)
    assert min(wheels.get()) > 0.3  # moving fast when the stop comes
    t_stop = time.monotonic()
    base.stop()
    samples = watch(wheels, 3.1)
    zero = [(t, c, w) for t, c, w in samples if c == (0.0, 0.0) and w == (0.0, 0.0)]
    assert zero, "the wheels never stopped"
    t_zero = zero[0][0]
    assert t_zero - t_stop <= 0.1
    after = [(c, w) for t, c, w in samples if t >= t_zero]
    assert all(c == (0.0, 0.0) and w == (0.0, 0.0) for c, w in after), "a set-point crept back after the stop"
    assert samples[-1][0] - t_zero >= 2.9
    # the writer kept sending zero at the command rate, not once
    sent = [w for w in wheels.history if w[0] > t_zero]
    assert len(sent) >= 2.5 * 50 and all(w[1:] == (0.0, 0.0) for w in sent)
    # the wheels rolled only what the 50 ms lag lets them: 0.5 m/s x (50 ms + the wire)
    s_l, s_r = wheels.travel(t_stop)
    assert 0.0 < 0.5 * (s_l + s_r) < 0.05


def test_a_command_after_the_stop_drives_again_from_rest(rig):
    base, wheels, emu = rig
    drive_for(base, 0.5)
    base.stop()
    watch(wheels, 0.3)
    assert wheels.get() == (0.0, 0.0)
    drive_for(base, 0.5)
    assert min(wheels.commanded()) > 0.05  # the latch is released by a command


def test_hold_brakes_from_the_set_point_not_from_the_encoders():
    """A loaded wheel reaches only half its set-point: following the encoders (RUN) drags
    the set-point down, HOLD's brake slows it at its own rate from what the wheels were told."""
    wheels = LaggingWheels(delay=0.02, gain=0.5)
    with KobukiEmulator(wheels.set, wheels.get) as emu:
        base = open_device("base", f"kobuki://{emu.port}?v_max=0.4&accel=5&follow_tau=0.1", robot_model=MODEL)
        try:
            drive_for(base, 1.0, tau=(0.2, 0.2))
            v0 = min(wheels.commanded())
            assert v0 > 0.3
            start = time.monotonic()
            while time.monotonic() < start + 0.2:
                base.brake(0.5)  # gentle, so the encoders (at half the set-point) would pull faster
                time.sleep(0.001)
            braked, elapsed = wheels.commanded(), time.monotonic() - start
            # 0.5 m/s^2 for the time braked, from the set-point, within a send period or two (50 Hz);
            # following the encoders would have taken it towards v0 / 2 in that time (follow_tau 0.1 s)
            assert max(braked) == pytest.approx(v0 - 0.5 * elapsed, abs=0.03)
            assert min(braked) > v0 / 2 + 0.05
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                base.command(0.0, 0.0)  # RUN with zero torque: the set-point follows the wheels
                time.sleep(0.001)
            followed = wheels.commanded()
            assert max(followed) < 0.8 * min(braked)
        finally:
            base.close()


def guarded_kobuki(wheels, timeout=0.2):
    emu = KobukiEmulator(wheels.set, wheels.get).start()
    base = GuardedBase.from_url(parse_url(f"kobuki://{emu.port}?v_max=0.5"), MODEL, timeout=timeout)
    return emu, base


def test_the_guard_stops_a_silent_client_latches_and_drives_again_only_when_rearmed():
    wheels = LaggingWheels(delay=0.0)
    emu, base = guarded_kobuki(wheels)
    try:
        drive_for(base, 1.0)
        assert min(wheels.commanded()) > 0.3
        t_silent = time.monotonic()  # the client stops commanding (a frozen loop)
        samples = watch(wheels, 0.6)
        zero = [t for t, c, _ in samples if c == (0.0, 0.0)]
        assert zero and 0.15 < zero[0] - t_silent <= 0.25
        assert all(c == (0.0, 0.0) for t, c, _ in samples if t >= zero[0])
        time.sleep(0.3)
        assert base.link.guard_stops == 1 and base.link_stop_count == 1 and "no set-point" in base.link_stops[0]
        assert base.model.stopped  # the model restarts from rest, not from before the stall
        # the thawed client commands again: the guard stays latched, the wheels stay at zero
        drive_for(base, 0.5)
        assert wheels.commanded() == (0.0, 0.0)
        time.sleep(0.3)
        assert base.info()["guard_ignored"] > 50 and base.info()["guard_latched"] is True
        base.rearm()  # the operator's restart
        drive_for(base, 0.5)
        assert min(wheels.commanded()) > 0.05  # driving again
    finally:
        base.close()
        emu.close()


def test_the_guard_stops_the_wheels_when_its_client_is_killed(tmp_path):
    """A client process holding a GuardedBase is SIGKILLed while driving."""
    import os
    import signal
    import subprocess
    import sys

    wheels = LaggingWheels(delay=0.0)
    with KobukiEmulator(wheels.set, wheels.get) as emu:
        code = f"""
import time
from drivers.base_guard import GuardedBase
from qbot_runtime.config.scenario import RobotModelSection
from qbot_runtime.device_url import parse_url
base = GuardedBase.from_url(parse_url("kobuki://{emu.port}?v_max=0.5"), RobotModelSection(), timeout=5.0)
print(base.link.proc.pid, flush=True)
while True:
    base.command(0.05, 0.05)
    time.sleep(0.001)
"""
        client = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
        try:
            guard_pid = int(client.stdout.readline())
            end = time.monotonic() + 10
            while min(wheels.commanded()) < 0.3 and time.monotonic() < end:
                time.sleep(0.01)
            assert min(wheels.commanded()) >= 0.3
            t_kill = time.monotonic()
        finally:
            os.kill(client.pid, signal.SIGKILL)  # the guard's timeout is 5 s: the end-of-file must do it
        client.wait(5)
        samples = watch(wheels, 0.5)
        zero = [t for t, c, _ in samples if c == (0.0, 0.0)]
        assert zero and zero[0] - t_kill <= 0.1
        assert all(c == (0.0, 0.0) for t, c, _ in samples if t >= zero[0])
        end = time.monotonic() + 5
        while time.monotonic() < end and not _exited(guard_pid):
            time.sleep(0.05)
        assert _exited(guard_pid), "the guard did not exit after its client died"
        assert emu.last_control == (0, 0)


def _exited(pid: int) -> bool:
    """The process is gone or a zombie (exited, not yet reaped by whoever adopted it)."""
    from pathlib import Path

    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return True
    return state in ("Z", "X")
