"""``qbot sil``: rehearse a field trial with one real ``qbot run`` process per robot.

It starts the simulated world and every device emulator, as ``qbot emulate`` does (XBee
modules on ptys, a NatNet server on loopback, base and signal-module emulators on ptys),
then one ``qbot run`` process per robot whose robot file points its drivers at those
emulators, in real time. Nothing in the robot processes knows it is simulated. After the
duration every robot stops by itself (and is interrupted if it does not); the logs are in
one trial folder, and the ``qbot report`` table is printed. A robot process that crashes is
reported with the end of its error output, and the others keep running.

Layout of ``--out DIR``::

    DIR/devices/   robot<ID>.yaml, team.key, scenario.yaml (written by the emulation)
    DIR/trial/     robot<ID>.mcap, robot<ID>.out (each process's output)
"""

from __future__ import annotations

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
            on_start=None) -> tuple[list[RobotProcess], Path]:
    """Run the rehearsal; returns the robot processes (with return codes) and the trial folder."""
    out_dir = Path(out_dir)
    trial = out_dir / "trial"
    trial.mkdir(parents=True, exist_ok=True)
    Emulation = resolve("sim.emulation")
    robots: list[RobotProcess] = []
    with Emulation(config, out_dir / "devices", seed=seed, base=base, overrides=list(overrides)) as emu:
        try:
            _start_and_wait(emu, robots, trial, duration, grace, on_start)
        finally:
            for r in robots:  # never leave a robot process behind the emulators
                if r.proc.poll() is None:
                    r.proc.kill()
                    r.returncode = r.proc.wait()
    return robots, trial


def _start_and_wait(emu, robots, trial, duration, grace, on_start) -> None:
    for rid, path in sorted(emu.robot_files.items()):
        log = trial / f"robot{rid}.mcap"
        out = trial / f"robot{rid}.out"
        with open(out, "w") as fh:
            proc = subprocess.Popen([sys.executable, "-m", "qbot_runtime.tools.cli", "run", str(path), "--log", str(log),
                                     "--duration", f"{duration:g}", "--quiet"],
                                    stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        robots.append(RobotProcess(rid, proc, log, out))
    if on_start is not None:
        on_start(robots)
    deadline = time.monotonic() + duration + grace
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


def crash_report(r: RobotProcess, lines: int = 8) -> str:
    try:
        tail = r.out.read_text().strip().splitlines()[-lines:]
    except OSError:
        tail = []
    return f"robot {r.robot} exited with status {r.returncode}" + ("".join("\n    " + t for t in tail) if tail else "")
