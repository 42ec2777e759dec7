"""``qbot sil``: rehearse a field trial with one real ``qbot run`` process per robot.

It starts the simulated world and every device emulator, as ``qbot emulate`` does (XBee
modules on ptys, a NatNet server on loopback, base and signal-module emulators on ptys),
then one ``qbot run`` process per robot whose robot file points its drivers at those
emulators, in real time. Nothing in the robot processes knows it is simulated. After the
duration every robot stops by itself (and is interrupted if it does not); the logs are in
one trial folder, and the ``qbot report`` table is printed. A robot process that crashes is
reported with the end of its error output, and the others keep running.

With a station (the default), the emulation adds the station's XBee module and the robots
wait for it: a ``qbot station --start`` process arms and starts the team, runs the trial for
the duration (an e-stop at ``estop_at`` s after the start if asked) and stops it, as in a
field trial. :func:`station_metrics` then reads from the logs how closely the robots started
(``start_skew_ms``: the spread of their first moving tick) and how fast the e-stop reached
the wheels (``estop_latency_ms``: from the station's first copy of the STOP to the tick that
commanded the base to zero, per robot).

Layout of ``--out DIR``::

    DIR/devices/   robot<ID>.yaml, team.key, scenario.yaml (written by the emulation);
                   station.yaml, station.key with a station
    DIR/trial/     robot<ID>.mcap, robot<ID>.out (each process's output and status lines);
                   station.mcap, station.out with a station

``progress(elapsed, {robot id: status})`` is called twice a second while the robots run, with
each robot's newest status (mode, loop rate, neighbours heard) read from its output.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from qbot_runtime.registry import resolve


@dataclass
class RobotProcess:
    robot: int
    proc: subprocess.Popen
    log: Path
    out: Path
    returncode: int | None = None


def run_sil(config: str | Path, out_dir: Path, duration: float, *, base: str = "kobuki",
            overrides: list[str] | tuple[str, ...] = (), seed: int = 0, grace: float = 20.0,
            on_start=None, progress=None, station: bool = True, estop_at: float | None = None,
            emulation_hook=None, web: int | None = None) -> tuple[list[RobotProcess], Path]:
    """Run the rehearsal; returns the processes (robots, then the station's with robot id 0)
    with their return codes, and the trial folder. ``emulation_hook(emu)`` is called once the
    emulators run (fault injection in tests)."""
    out_dir = Path(out_dir)
    trial = out_dir / "trial"
    trial.mkdir(parents=True, exist_ok=True)
    Emulation = resolve("sim.emulation")
    robots: list[RobotProcess] = []
    with Emulation(config, out_dir / "devices", seed=seed, base=base, overrides=list(overrides),
                   station=station) as emu:
        if emulation_hook is not None:
            emulation_hook(emu)
        try:
            _start_and_wait(emu, robots, trial, duration, grace, on_start, progress, estop_at, web)
        finally:
            for r in robots:  # never leave a robot process behind the emulators
                if r.proc.poll() is None:
                    r.proc.kill()
                    r.returncode = r.proc.wait()
    return robots, trial


def robot_status(r: RobotProcess) -> str:
    """The robot's newest status line (``qbot run`` writes one every 0.5 s into its output),
    shortened to its mode, rate and neighbours; or how it ended."""
    code = r.proc.poll()
    if code is not None:
        return "done" if code == 0 else f"exited {code}"
    try:
        with open(r.out, "rb") as fh:
            fh.seek(max(0, r.out.stat().st_size - 400))
            tail = fh.read().decode("utf-8", "replace")
    except OSError:
        return "starting"
    lines = [x for x in tail.replace("\r", "\n").split("\n") if x.strip()]
    status = next((x for x in reversed(lines) if " Hz " in x), None)
    if status is None:
        return "starting"
    parts = [p.strip() for p in status.split("|")]
    head = " ".join(parts[0].split()[:3])  # mode, rate, "Hz"
    nbrs = next((p for p in parts if p.startswith("nbrs")), "")
    return f"{head} {nbrs}".strip()


STATION_STARTUP = 60.0  #: s the station may take before the start: every robot heard, armed, started


def _start_and_wait(emu, robots, trial, duration, grace, on_start, progress=None, estop_at=None, web=None) -> None:
    for rid, path in sorted(emu.robot_files.items()):
        log = trial / f"robot{rid}.mcap"
        out = trial / f"robot{rid}.out"
        with open(out, "w") as fh:
            proc = subprocess.Popen([sys.executable, "-m", "qbot_runtime.tools.cli", "run", str(path), "--log", str(log),
                                     "--duration", f"{duration:g}"],
                                    stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        robots.append(RobotProcess(rid, proc, log, out))
    startup = 0.0
    if emu.station_file is not None:
        startup = STATION_STARTUP
        log, out = trial / "station.mcap", trial / "station.out"
        cmd = [sys.executable, "-m", "qbot_runtime.tools.cli", "station", str(emu.station_file), "--start",
               "--duration", f"{duration:g}", "--log", str(log)]
        if estop_at is not None:
            cmd += ["--estop-at", f"{estop_at:g}"]
        if web is not None:
            cmd += ["--web", str(int(web))]
        with open(out, "w") as fh:
            proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        robots.append(RobotProcess(0, proc, log, out))
    if on_start is not None:
        on_start(robots)
    t0 = time.monotonic()
    deadline = t0 + duration + grace + startup
    while progress is not None and any(r.proc.poll() is None for r in robots) and time.monotonic() < deadline:
        progress(time.monotonic() - t0, {r.robot: robot_status(r) for r in robots if r.robot})
        time.sleep(0.5)
    for r in robots:
        try:
            r.returncode = r.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            r.proc.send_signal(signal.SIGINT)
            try:
                r.returncode = r.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                r.proc.kill()
                r.returncode = r.proc.wait()


def station_metrics(trial: Path) -> dict | None:
    """Start skew and e-stop latency of a station-run rehearsal, from its logs (None without a
    station log). Times are the logs' UTC times: on one machine (SIL) one clock; on robots,
    NTP-synchronised clocks (their offset adds to these figures).

    ``start_skew_ms``: max - min over robots of the first moving tick's time; per robot
    ``start_late_ms``: that tick after the commanded start time. ``estop_latency_ms``: per
    robot, from the station's first copy of the e-stop to the robot's STOP transition with
    cause ``station_stop`` (the tick that told the base to stop), and ``estop_latency_max_ms``;
    ``estop_reached``: every robot stopped for it.
    """
    from qbot_runtime.logs.log_reader import open_log

    station_log = trial / "station.mcap"
    if not station_log.is_file():
        return None
    result = json.loads(next((x for x in reversed((trial / "station.out").read_text(errors="replace").splitlines())
                              if x.startswith("{")), "{}")) if (trial / "station.out").is_file() else {}
    trial_info = result.get("station", {})
    estop_seq = trial_info.get("estop_seq")
    sent_utc = None
    lf = open_log(station_log)
    if "/station/command" in lf.channels:
        for _, t, msg in lf.messages("/station/command"):
            if estop_seq is not None and msg.get("seq") == estop_seq and msg.get("event") == "sent" and sent_utc is None:
                sent_utc = t
    moving, latency = {}, {}
    for path in sorted(trial.glob("robot*.mcap")):
        rf = open_log(path)
        rid = int(path.stem.removeprefix("robot"))
        if "/station" in rf.channels:
            for _, t, msg in rf.messages("/station"):
                if msg.get("event") == "moving" and rid not in moving:
                    moving[rid] = (msg.get("utc", t), msg.get("start_time"))
        if sent_utc is not None and "/failsafe" in rf.channels:
            for _, t, msg in rf.messages("/failsafe"):
                if msg.get("to") == "STOP" and msg.get("cause") == "station_stop" and t >= sent_utc - 1.0:
                    latency[rid] = round((t - sent_utc) * 1000.0, 3)
                    break
    out = {"start_time": trial_info.get("start_time"), "robots_started": sorted(moving)}
    if moving:
        times = [m[0] for m in moving.values()]
        out["start_skew_ms"] = round((max(times) - min(times)) * 1000.0, 3)
        out["start_late_ms"] = {str(r): round((m[0] - m[1]) * 1000.0, 3) for r, m in sorted(moving.items())
                                if m[1] is not None}
    if estop_seq is not None:
        out["estop_latency_ms"] = {str(r): v for r, v in sorted(latency.items())}
        out["estop_latency_max_ms"] = max(latency.values()) if latency else None
        out["estop_reached"] = sorted(latency) == sorted(moving) and bool(latency)
    return out


def crash_report(r: RobotProcess, lines: int = 8) -> str:
    try:
        text = r.out.read_text(errors="replace").replace("\r", "\n")
    except OSError:
        text = ""
    tail = [x for x in text.splitlines() if x.strip() and " Hz " not in x][-lines:]  # not the status lines
    who = "the station" if r.robot == 0 else f"robot {r.robot}"
    return f"{who} exited with status {r.returncode}" + ("".join("\n    " + t for t in tail) if tail else "")
