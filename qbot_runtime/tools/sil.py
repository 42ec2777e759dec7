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
    DIR/trial/     robot<ID>.mcap, robot<ID>.out (each process's output and status lines)

``progress(elapsed, {robot id: status})`` is called twice a second while the robots run, with
each robot's newest status (mode, loop rate, neighbours heard) read from its output.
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
            on_start=None, progress=None) -> tuple[list[RobotProcess], Path]:
    """Run the rehearsal; returns the robot processes (with return codes) and the trial folder."""
    out_dir = Path(out_dir)
    trial = out_dir / "trial"
    trial.mkdir(parents=True, exist_ok=True)
    Emulation = resolve("sim.emulation")
    robots: list[RobotProcess] = []
    with Emulation(config, out_dir / "devices", seed=seed, base=base, overrides=list(overrides)) as emu:
        try:
            _start_and_wait(emu, robots, trial, duration, grace, on_start, progress)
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


def _start_and_wait(emu, robots, trial, duration, grace, on_start, progress=None) -> None:
    for rid, path in sorted(emu.robot_files.items()):
        log = trial / f"robot{rid}.mcap"
        out = trial / f"robot{rid}.out"
        with open(out, "w") as fh:
            proc = subprocess.Popen([sys.executable, "-m", "qbot_runtime.tools.cli", "run", str(path), "--log", str(log),
                                     "--duration", f"{duration:g}"],
                                    stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        robots.append(RobotProcess(rid, proc, log, out))
    if on_start is not None:
        on_start(robots)
    t0 = time.monotonic()
    deadline = t0 + duration + grace
    while progress is not None and any(r.proc.poll() is None for r in robots) and time.monotonic() < deadline:
        progress(time.monotonic() - t0, {r.robot: robot_status(r) for r in robots})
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


def crash_report(r: RobotProcess, lines: int = 8) -> str:
    try:
        text = r.out.read_text(errors="replace").replace("\r", "\n")
    except OSError:
        text = ""
    tail = [x for x in text.splitlines() if x.strip() and " Hz " not in x][-lines:]  # not the status lines
    return f"robot {r.robot} exited with status {r.returncode}" + ("".join("\n    " + t for t in tail) if tail else "")
