"""Benchmark of the team layer: how closely a station starts the team, how fast its e-stop stops it.

``python -m qbot_runtime.tools.bench_station [--runs N] [--loss P ...] [--json PATH]`` runs N
``qbot sil`` rehearsals per air loss P (0 and 0.2 by default) of the paper's experiment, each
a station-run trial over the XBee emulators at 115200 baud with an e-stop half-way, and
reports from their logs (:func:`~qbot_runtime.tools.sil.station_metrics`):

- ``start_skew_ms``: the spread of the robots' first moving tick after the START (target < 20);
- ``estop_latency_max_ms``: the slowest robot's time from the station's first copy of the STOP
  to its tick that commanded the base to zero (target < 100 at no loss);
- ``estop_reached``: every robot stopped for it (target: every run, 20 % loss included).

Each figure is given as the median and the worst over the runs, beside the target.

``--estop-runs N`` (default 3, 0 to skip) then measures ``qbot estop`` from a shell, as an
operator would use it, in N rehearsals each way (4 s trials, the tool started 1.5 s after the
start, while the team moves):

- ``station``: the station runs; the tool goes through its control socket;
- ``radio``: the station was just killed (SIGKILL: its socket file is left behind); the tool
  opens the station's radio itself. The robots' ``failsafe.station_timeout`` is set to 5 s
  here, so that only the tool's STOP can stop them in the window measured.

Per run: ``to_zero_ms``, from the start of the ``qbot estop`` process to the moment every base
emulator was commanded to zero for good (the last robot's first zero set-point after its last
moving one, on the emulated bodies), and ``first_copy_ms``, from the process start to the first
copy of its STOP on the air (the station's or the tool's own log time); and, to tell a slow tool
from a busy machine, ``tool_cpu_ms``, the CPU time the tool's process used (its own rusage), and
``load_1min``, the machine's load average as it started (the tool is a fresh Python process whose
start-up is most of its time: under CPU contention that stretches, its CPU time does not).
Targets: 300 ms through the station, 500 ms on the radio.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from qbot_runtime.tools.sil import run_sil, station_metrics

CONFIG = Path(__file__).resolve().parents[2] / "config" / "paper_experiment.yaml"
TARGETS = {"start_skew_ms": 20.0, "estop_latency_max_ms": 100.0}
ESTOP_TARGETS = {"station": 300.0, "radio": 500.0}  #: ms from the start of qbot estop to every base at zero
OVERRIDES = ["sim.dt=0.002", "particle_filter.particles=1000"]


def measure(runs: int = 3, losses=(0.0, 0.2), duration: float = 3.0, config: Path = CONFIG,
            progress=None) -> dict:
    def one(tmp: Path, k: int, loss: float) -> dict:
        t0 = time.monotonic()
        procs, trial = run_sil(config, tmp, duration, overrides=OVERRIDES + [f"radio.loss={loss:g}"],
                               estop_at=duration / 2, seed=k)
        m = station_metrics(trial) or {}
        m["returncodes"] = [p.returncode for p in procs]
        m["wall_s"] = round(time.monotonic() - t0, 1)
        return m

    cases = []
    for loss in losses:
        results = _rehearse(runs, f"loss {loss:g}", progress, lambda tmp, k: one(tmp, k, loss))
        cases.append({"loss": loss, "runs": results, **_summary(results)})
    return {"config": str(config.name), "overrides": OVERRIDES, "duration": duration, "targets": TARGETS,
            "cases": cases}


def _rehearse(runs: int, label: str, progress, one) -> list[dict]:
    """``one(folder, k)`` for k in 0..runs-1, each in a fresh temporary folder."""
    results = []
    for k in range(runs):
        if progress is not None:
            progress(f"{label}: rehearsal {k + 1}/{runs}")
        with tempfile.TemporaryDirectory(prefix="qbot-bench-station-") as tmp:
            results.append(one(Path(tmp), k))
    return results


def _median_worst(results: list[dict], key: str) -> dict:
    vals = [r[key] for r in results if r.get(key) is not None]
    return {"median": statistics.median(vals) if vals else None, "max": max(vals) if vals else None}


def estop_tool_run(tmp: Path, via: str, seed: int = 0, config: Path = CONFIG, duration: float = 4.0,
                   at: float = 1.5) -> dict:
    """One rehearsal in which a ``qbot estop`` process stops the moving team ``at`` s after the
    start: through the running station (``via="station"``) or, the station just killed, on the
    radio itself (``via="radio"``). See the module docstring for the figures."""
    if via not in ESTOP_TARGETS:
        raise ValueError(f"via must be one of {sorted(ESTOP_TARGETS)}")
    seen: dict = {}
    got: dict = {}

    def act(procs):
        station = procs[-1]
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and "trial starts" not in station.out.read_text(errors="replace"):
            time.sleep(0.02)
        time.sleep(1.0 + at)  # the station file's start_delay (1 s), then the trial
        if via == "radio":
            station.proc.kill()
            station.proc.wait()
        got["load"] = os.getloadavg()[0]
        got["t0"], got["t0_utc"] = time.monotonic(), time.time()
        got["run"], got["cpu_s"] = _run_measured([sys.executable, "-m", "qbot_runtime", "estop",
                                                  str(seen["emu"].station_file), "--json"], timeout=60)
        got["t_end"] = time.monotonic()

    threads = []

    def on_start(procs):
        threads.append(threading.Thread(target=act, args=(procs,), daemon=True))
        threads[-1].start()

    overrides = OVERRIDES + (["failsafe.station_timeout=5"] if via == "radio" else [])
    procs, trial = run_sil(config, tmp, duration, overrides=overrides, seed=seed, on_start=on_start,
                           emulation_hook=lambda emu: seen.setdefault("emu", emu))
    for t in threads:
        t.join(90)
    out = {"via": via, "returncodes": [p.returncode for p in procs]}
    if "run" not in got:
        return {**out, "error": "the tool did not run (the trial did not start?)"}
    run, t0 = got["run"], got["t0"]
    try:
        doc = json.loads(run.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {**out, "error": f"no answer from the tool: {run.stderr[-300:]}"}
    world = seen["emu"].world
    zero = {}
    for rid in sorted(world.bodies):
        cmds = world.commands(rid)
        moving = [t for t, left, right in cmds if left != 0.0 or right != 0.0]
        last = moving[-1] if moving else None
        z = None if last is None else next((t for t, left, right in cmds if t > last), None)
        zero[rid] = None if z is None or last < t0 else round((z - t0) * 1000.0, 1)  # None: stopped before
    steps = doc.get("steps", [])
    carrier = next((s for s in steps if s.get("path") == via and s.get("sent_utc")), None)
    causes = {}
    from qbot_runtime.logs.log_reader import open_log

    for rid in sorted(world.bodies):
        try:
            stops = [m.get("cause") for _, t, m in open_log(trial / f"robot{rid}.mcap").messages("/failsafe")
                     if m.get("to") == "STOP" and t >= got["t0_utc"] - 0.1]
        except Exception:  # noqa: BLE001 - a log a crash cut short: the figure says nothing then
            stops = []
        causes[rid] = stops[0] if stops else None
    vals = list(zero.values())
    return {**out, "ok": doc.get("ok"), "paths": [s.get("path") for s in steps], "tool_exit": run.returncode,
            "tool_s": round(got["t_end"] - t0, 3), "to_zero_ms_per_robot": {str(k): v for k, v in zero.items()},
            "to_zero_ms": None if None in vals else max(vals), "causes": {str(k): v for k, v in causes.items()},
            "first_copy_ms": None if carrier is None else round((carrier["sent_utc"] - got["t0_utc"]) * 1000.0, 1),
            "load_1min": round(got["load"], 2), "tool_cpu_ms": round(got["cpu_s"] * 1000.0, 1)}


def _run_measured(cmd: list[str], timeout: float) -> tuple[subprocess.CompletedProcess, float]:
    """Run ``cmd`` to its end (killed after ``timeout`` s); its output and the CPU seconds it used
    (user + system, from its own rusage: what the tool costs, whatever else the machine runs)."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, stdin=subprocess.DEVNULL)
        watchdog = threading.Timer(timeout, proc.kill)
        watchdog.start()
        try:
            _, status, usage = os.wait4(proc.pid, 0)
        finally:
            watchdog.cancel()
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        done = subprocess.CompletedProcess(cmd, proc.returncode, out.read().decode("utf-8", "replace"),
                                           err.read().decode("utf-8", "replace"))
    return done, usage.ru_utime + usage.ru_stime


def measure_estop(runs: int = 3, vias=("station", "radio"), config: Path = CONFIG, progress=None) -> dict:
    cases = []
    for via in vias:
        results = _rehearse(runs, f"qbot estop via the {via}", progress,
                            lambda tmp, k: estop_tool_run(tmp, via, seed=k, config=config))
        ok = [r for r in results if r.get("to_zero_ms") is not None and r.get("tool_exit") == 0
              and all(c == "station_stop" for c in r["causes"].values())]
        cases.append({"via": via, "runs": results, "valid": len(ok), "to_zero_ms": _median_worst(ok, "to_zero_ms"),
                      "first_copy_ms": _median_worst(ok, "first_copy_ms"), "load_1min": _median_worst(results, "load_1min"),
                      "tool_cpu_ms": _median_worst(results, "tool_cpu_ms")})
    return {"targets_ms": ESTOP_TARGETS, "cases": cases}


def format_estop_table(doc: dict) -> str:
    lines = [f"{'qbot estop via':>14} {'runs':>4} {'valid':>5} {'to every base at zero, ms (median / worst)':>43} "
             f"{'first STOP on the air, ms':>26} {'target ms':>9} {'tool CPU ms':>13} {'load (1 min)':>12}"]
    for c in doc["cases"]:
        none = {"median": None}
        lines.append(f"{c['via']:>14} {len(c['runs']):>4} {c['valid']:>5} {_pair(c['to_zero_ms']):>43} "
                     f"{_pair(c['first_copy_ms']):>26} {doc['targets_ms'][c['via']]:>9g} "
                     f"{_pair(c.get('tool_cpu_ms') or none):>13} {_pair(c.get('load_1min') or none, '.2f'):>12}")
    lines.append("times from the start of the qbot estop process; valid: every robot stopped for its STOP "
                 "(cause station_stop) and it exited 0; tool CPU: the process's user + system time, all runs; "
                 f"load: the machine's 1-minute load average as the tool started ({os.cpu_count()} CPUs); "
                 "medians / worst")
    return "\n".join(lines)


def _summary(results: list[dict]) -> dict:
    out = {key: _median_worst(results, key) for key in ("start_skew_ms", "estop_latency_max_ms")}
    out["estop_reached"] = sum(bool(r.get("estop_reached")) for r in results)
    out["runs_ok"] = sum(all(c == 0 for c in r["returncodes"]) for r in results)
    return out


def format_table(doc: dict) -> str:
    lines = [f"{'air loss':>8} {'runs':>4} {'start skew ms (median / worst)':>31} {'e-stop latency ms (median / worst)':>35} "
             f"{'e-stop reached':>14}"]
    for c in doc["cases"]:
        sk, la = c["start_skew_ms"], c["estop_latency_max_ms"]
        lines.append(f"{c['loss']:>8.0%} {len(c['runs']):>4} {_pair(sk):>31} {_pair(la):>35} "
                     f"{c['estop_reached']:>7}/{len(c['runs'])}")
    lines.append(f"targets: start skew < {TARGETS['start_skew_ms']:g} ms, e-stop latency < "
                 f"{TARGETS['estop_latency_max_ms']:g} ms, every e-stop reaching every robot")
    return "\n".join(lines)


def _pair(d: dict, spec: str = ".1f") -> str:
    if d["median"] is None:
        return "-"
    return f"{d['median']:{spec}} / {d['max']:{spec}}"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m qbot_runtime.tools.bench_station", description=__doc__.split("\n")[0])
    p.add_argument("--runs", type=int, default=3, help="rehearsals per air loss (default 3)")
    p.add_argument("--loss", type=float, action="append", default=None, metavar="P",
                   help="an air loss to measure at, 0..1; repeat for several (default 0 and 0.2)")
    p.add_argument("--duration", type=float, default=3.0, metavar="S", help="trial length, s; the e-stop at half (default 3)")
    p.add_argument("--estop-runs", type=int, default=3, metavar="N",
                   help="rehearsals of qbot estop from a shell, through the station and on the radio (default 3; 0: none)")
    p.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the figures as JSON (default: none)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.runs < 0 or args.estop_runs < 0 or not args.duration > 0 or any(not 0 <= x < 1 for x in (args.loss or ())):
        print("bench_station: --runs >= 0, --estop-runs >= 0, --duration > 0, --loss in [0, 1)", file=sys.stderr)
        return 2
    say = lambda s: print(f"measuring {s} ...", file=sys.stderr, flush=True)  # noqa: E731
    doc = {}
    if args.runs:
        doc = measure(args.runs, tuple(args.loss) if args.loss else (0.0, 0.2), args.duration, progress=say)
        print(format_table(doc))
    if args.estop_runs:
        doc["estop_tool"] = measure_estop(args.estop_runs, progress=say)
        print(format_estop_table(doc["estop_tool"]))
    if args.json is not None:
        args.json.write_text(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
