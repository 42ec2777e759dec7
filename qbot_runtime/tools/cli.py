"""The ``qbot`` command line.

    qbot sim CONFIG [--runs N] [--seed S] [--jobs J] [--set key=value ...] [--json PATH] [--plot DIR] [--log DIR]
    qbot check-gains CONFIG [--set key=value ...] [--measure [--seed S]]
    qbot config-keys
    qbot emulate CONFIG --out DIR [--base kobuki|create] [--natnet-version 4.1] [--duration S]
    qbot preflight ROBOT_CONFIG [--json PATH]
    qbot devices [--name PORT=ROLE ...] [--udev FILE] [--json PATH]
    qbot service install|status|logs|uninstall ROBOT_FILE [--user] [--dir DIR] [--cpus LIST] [--out DIR]
    qbot run ROBOT_FILE [--robot ID] [--log PATH] [--duration S] [--realtime] [--cpus LIST]
    qbot log info FILE | qbot log export FILE --format csv|parquet|tlog [--channels ...]
    qbot log rotate DIR --keep N (--to DIR | --delete)
    qbot replay FILE
    qbot report DIR [--json PATH] [--plot DIR]
    qbot sil CONFIG [--duration S] [--out DIR]
    qbot bench [--json PATH] [--quick] [--plot DIR]
    qbot sweep CONFIG --grid key=v1,v2 [--grid ...] --runs N [--scheduler ADDRESS] [--out DIR]

Every error the project raises on purpose (:class:`~qbot_runtime.errors.QbotError`) ends
the program with one line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

from typing import TYPE_CHECKING

from qbot_runtime import __version__
from qbot_runtime.errors import ConfigError, QbotError

if TYPE_CHECKING:
    from qbot_runtime.config.scenario import Scenario

# ``qbot estop`` must start fast (issue 22): this module imports the standard library and the
# typed errors only; the scenario, its checks and everything else load in the command that uses them.


def load_scenario(path, overrides=()):
    from qbot_runtime.config.scenario import load_scenario as load

    return load(path, overrides)


def check_memory(*args, **kwargs):
    from qbot_runtime.config.limits import check_memory as check

    return check(*args, **kwargs)


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: the command, the flag and the reason, exit status 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


MAX_SECONDS = 1e7  #: about 116 days: longer than any trial, short of an overflow


def _seconds(text: str) -> float:
    """A finite, positive number of seconds (argparse type): nan, inf, 0 and -1 refused."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not (0.0 < v <= MAX_SECONDS):  # NaN fails this too
        raise argparse.ArgumentTypeError(f"must be a number of seconds in (0, {MAX_SECONDS:g}], got {text!r}")
    return v


def _seconds_or_zero(text: str) -> float:
    """Like :func:`_seconds`, and 0 for "off"."""
    try:
        if float(text) == 0.0:
            return 0.0
    except ValueError:
        pass
    return _seconds(text)


#: where every command writes by default (``.gitignore`` covers it)
OUT = Path("out")
SET_HELP = "override a config key, e.g. --set particle_filter.particles=2000 (repeatable; default: none)"


def _estop_arguments(es: argparse.ArgumentParser) -> argparse.ArgumentParser:
    es.add_argument("config", help="the station file")
    es.add_argument("--timeout", type=_seconds, default=None, metavar="S",
                    help="give up waiting for acks after S s (default: the station's command_timeout)")
    es.add_argument("--json", action="store_true",
                    help="print the outcome as one JSON line on stdout (the human lines go to stderr)")
    return es


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="qbot", description="Multi-robot signal source localisation runtime (Pan et al. 2018). "
                                         f"Outputs go under ./{OUT}/ unless a path is given.")
    p.add_argument("--version", action="version", version=f"qbot-runtime {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("sim", help="run a scenario in the in-process simulator and print the paper's table")
    s.add_argument("config", help="scenario YAML, e.g. config/paper_case1.yaml")
    s.add_argument("--runs", type=_positive_int, default=1, help="independent seeded runs (default 1)")
    s.add_argument("--seed", type=int, default=None, help="seed of the first run (default: sim.seed); run k uses seed + k")
    s.add_argument("--jobs", type=_positive_int, default=None, help="worker processes (default: min(runs, CPUs))")
    s.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=SET_HELP)
    s.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the table as JSON (default: none)")
    s.add_argument("--plot", type=Path, default=None, metavar="DIR",
                   help="write PNG figures (trajectories, LE_i(t)) into DIR (default: none)")
    s.add_argument("--log", type=Path, default=None, metavar="DIR",
                   help="write trial logs (one MCAP per robot) into DIR/seed<S>/, as qbot run does; the per-robot "
                        "simulator that logs runs about 2.3 times slower (default: no logs)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")

    g = sub.add_parser("check-gains", help="Theorem 1's conditions and the closed-loop eigenvalues")
    g.add_argument("config", help="scenario YAML whose consensus and trigger gains are checked")
    g.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=SET_HELP)
    g.add_argument("--measure", action="store_true",
                   help="also run the scenario once (its sim.seed, or --seed) and print each robot's measured "
                        "inter-event times (default: the stated bounds only)")
    g.add_argument("--seed", type=int, default=None, help="seed of the --measure run (default: sim.seed)")

    sub.add_parser("config-keys", help="every configuration key with its default and meaning")

    e = sub.add_parser("emulate", help="start the simulated world and every device emulator of a scenario")
    e.add_argument("config", help="scenario YAML")
    e.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder for robot<ID>.yaml, team.key, scenario.yaml")
    e.add_argument("--base", choices=["kobuki", "create"], default="kobuki", help="which base to emulate (default kobuki)")
    e.add_argument("--natnet-version", default="4.1", choices=["3.0", "3.1", "4.0", "4.1"],
                   help="NatNet protocol version the emulated Motive speaks (default 4.1)")
    e.add_argument("--seed", type=int, default=0, help="seed of the emulated world's draws (default 0)")
    e.add_argument("--duration", type=_seconds, default=None, metavar="S", help="stop after S seconds (default: until interrupted)")
    e.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=SET_HELP)
    e.add_argument("--station", action="store_true",
                   help="also a station's XBee module, station.key and station.yaml; the robot files wait for the station "
                        "(default: no station)")

    r = sub.add_parser("run", help="run one robot: its devices, the 1 kHz loop, failsafes, the trial log")
    r.add_argument("config", help="the robot file (robot<ID>.yaml)")
    r.add_argument("--robot", type=int, default=None, metavar="ID", help="check that the file is this robot's (default: no check)")
    r.add_argument("--log", type=Path, default=None, metavar="PATH",
                   help=f"MCAP log file (default: {OUT}/logs/robot<ID>-<date>-<time>.mcap)")
    r.add_argument("--no-log", action="store_true", help="run without a log")
    r.add_argument("--overwrite", action="store_true", help="replace an existing file at --log (refused otherwise)")
    r.add_argument("--duration", type=_seconds, default=None, metavar="S",
                   help="stop after S seconds; a station-run robot: S seconds after the station's start (default: until Ctrl-C)")
    r.add_argument("--realtime", action="store_true", help="ask for SCHED_FIFO (warns when not permitted)")
    r.add_argument("--cpus", default=None, metavar="LIST", help="pin the loop to these CPUs, e.g. 1 or 0,1 (default: not pinned)")
    r.add_argument("--quiet", action="store_true", help="no live status line")

    lg = sub.add_parser("log", help="inspect, export or merge trial logs")
    lsub = lg.add_subparsers(dest="log_command", required=True, metavar="ACTION")
    li = lsub.add_parser("info", help="channels, counts, time span, metadata; how much of a cut file was recovered")
    li.add_argument("file", help="an MCAP trial log")
    le = lsub.add_parser("export", help="export channels to csv, parquet or tlog")
    le.add_argument("file", help="an MCAP trial log")
    le.add_argument("--format", required=True, choices=["csv", "parquet", "tlog"],
                    help="csv or parquet: one table per channel; tlog: the radio traffic for MAVLink tools")
    le.add_argument("--channels", default=None, help="comma-separated channel names (default: all)")
    le.add_argument("--out", type=Path, default=None, metavar="PATH",
                    help="folder (csv, parquet) or file (tlog) (default: beside the log, named after it)")
    lm = lsub.add_parser("merge", help="the robot logs of one trial on one timeline, in one MCAP file for Foxglove, "
                                       "with a layout; checks the robots' clocks against their radio traffic")
    lm.add_argument("dir", help="the folder of one trial's robot logs")
    lm.add_argument("--out", type=Path, default=None, metavar="PATH",
                    help="the merged log (default: DIR/team.mcap; its layout beside it, team.layout.json)")
    lm.add_argument("--align", action="store_true",
                    help="shift each robot's times by its clock offset measured from the radio traffic "
                         "(default: the times as logged, which assumes NTP- or PTP-synchronised clocks)")
    lm.add_argument("--plot", type=Path, default=None, metavar="PNG",
                    help="also draw what the layout shows (arena, paths, estimates, LE_i(t)) into PNG (default: none)")
    lm.add_argument("--clock-tolerance", type=float, default=0.05, metavar="S",
                    help="warn when a robot's clock is off by more than S seconds beyond what the "
                         "measurement can tell (default: 0.05)")
    lr = lsub.add_parser("rotate", help="move the trial logs older than the newest N out of a log folder "
                                        "(or delete them, saying each); never done without this command")
    lr.add_argument("dir", help="the log folder, e.g. out/logs")
    lr.add_argument("--keep", type=int, required=True, metavar="N", help="how many of the newest logs stay")
    lr.add_argument("--to", type=Path, default=None, metavar="DIR", help="move the older logs into DIR (default: none)")
    lr.add_argument("--delete", action="store_true", help="delete the older logs instead, each named (default: off)")
    lsub.add_parser("dialect", help="install the qbot MAVLink dialect into pymavlink, for "
                                    "'mavlogdump.py --dialect qbot FILE.tlog' (tlog exports do it too)")

    rp = sub.add_parser("replay", help="feed a log's inputs through the estimator and controller again")
    rp.add_argument("file", help="an MCAP trial log of this version")
    rp.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the comparison as JSON (default: none)")

    rep = sub.add_parser("report", help="the paper's table and figures from a folder of trial logs")
    rep.add_argument("dir", help="folder searched for MCAP trial logs (one subfolder per trial, or flat)")
    rep.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the tables as JSON (default: none)")
    rep.add_argument("--plot", type=Path, default=None, metavar="DIR", help="write PNG figures into DIR (default: none)")

    sl = sub.add_parser("sil", help="rehearse a trial: the emulators and one qbot run process per robot, in real time")
    sl.add_argument("config", help="scenario YAML")
    sl.add_argument("--duration", type=_seconds, default=10.0, metavar="S", help="seconds of real time (default 10)")
    sl.add_argument("--out", type=Path, default=None, metavar="DIR", help=f"default: {OUT}/sil-<date>-<time>")
    sl.add_argument("--base", choices=["kobuki", "create"], default="kobuki", help="which base to emulate (default kobuki)")
    sl.add_argument("--seed", type=int, default=0, help="seed of the emulated world's draws (default 0)")
    sl.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=SET_HELP)
    sl.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the report as JSON (default: none)")
    sl.add_argument("--plot", type=Path, default=None, metavar="DIR", help="write the report's figures into DIR (default: none)")
    sl.add_argument("--no-station", action="store_true",
                    help="no station: every robot starts by itself (default: a station arms and starts the team)")
    sl.add_argument("--estop-at", type=_seconds, default=None, metavar="S",
                    help="the station sends an e-stop to all S seconds after the start (default: none)")
    sl.add_argument("--web", type=int, default=None, metavar="PORT",
                    help="the station serves its live view on 127.0.0.1:PORT (default: off)")

    st = sub.add_parser("station", help="the team's station: heartbeat, arm / start / hold / e-stop, live table and view")
    st.add_argument("config", help="the station file (station.yaml; `qbot emulate --station` writes one)")
    st.add_argument("--start", action="store_true", help="run a trial unattended: arm, start, --duration, stop (default: interactive)")
    st.add_argument("--duration", type=_seconds, default=None, metavar="S",
                    help="with --start: trial length (default: the scenario's sim.duration); without: quit after S s (default: until q)")
    st.add_argument("--estop-at", type=_seconds, default=None, metavar="S", help="with --start: e-stop all S s after the start (default: none)")
    st.add_argument("--web", type=int, default=None, metavar="PORT",
                    help="serve the live view (Foxglove WebSocket protocol) on 127.0.0.1:PORT; 0 = any free port (default: off)")
    st.add_argument("--web-origin", dest="web_origins", action="append", default=[], metavar="ORIGIN",
                    help="with --web: a browser origin that may connect besides none and same-origin, "
                         "e.g. https://app.foxglove.dev (repeatable; default: none)")
    st.add_argument("--log", type=Path, default=None, metavar="PATH",
                    help="the station's MCAP log (default: <log_dir>/station-<UTC time>.mcap)")

    lv = sub.add_parser("live-view", help="connect to a station's live view as a Foxglove client and draw what it sends")
    lv.add_argument("url", help="the live view, e.g. ws://127.0.0.1:8765")
    lv.add_argument("--png", type=Path, required=True, metavar="PATH", help="the picture to write")
    lv.add_argument("--seconds", type=_seconds, default=3.0, metavar="S", help="how long to listen (default 3)")

    _estop_arguments(sub.add_parser("estop", help="emergency stop of the whole team, from any shell"))

    b = sub.add_parser("bench", help="benchmarks: particle filter, robot step, SIL speed, memory")
    b.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the results as JSON (default: none)")
    b.add_argument("--quick", action="store_true", help="fewer calls, shorter horizons (about 20 s)")
    b.add_argument("--plot", type=Path, default=None, metavar="DIR", help="write sil_cost.png into DIR (default: none)")
    b.add_argument("--sizes", action="append", default=[], metavar="NAME=VALUE",
                   help="change one size, e.g. pf_particles=1000,10000 or sil=3x10000x1.0 (repeatable; default: the full plan)")

    w = sub.add_parser("sweep", help="run a grid of configurations, one table row per combination")
    w.add_argument("config", help="scenario YAML the grid overrides")
    w.add_argument("--grid", action="append", required=True, metavar="KEY=V1,V2,...",
                   help="a key and its values (repeatable: the cartesian product runs)")
    w.add_argument("--runs", type=_positive_int, default=1, help="seeded runs per combination (default 1)")
    w.add_argument("--seed", type=int, default=None, help="seed of the first run (default: sim.seed)")
    w.add_argument("--jobs", type=_positive_int, default=None, help="local worker processes (default: min(runs, CPUs))")
    w.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="a Dask scheduler, e.g. tcp://127.0.0.1:8786 (default: local processes)")
    w.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="results.jsonl is appended as runs finish; a rerun skips finished runs (default: none)")
    w.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=SET_HELP)
    w.add_argument("--bench", type=Path, default=None, metavar="JSON",
                   help="a `qbot bench --json` file: say what its sweep throughput predicted for these runs (default: none)")

    f = sub.add_parser("preflight", help="open every device of a robot config, report what answered")
    f.add_argument("robot_config", help="robot YAML, e.g. one written by `qbot emulate`")
    f.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the reports as JSON (default: none)")
    f.add_argument("--wait", type=_seconds, default=2.0, metavar="S",
                   help="how long to wait for live data per device (default 2)")
    f.add_argument("--listen", type=_seconds_or_zero, default=None, metavar="S",
                   help="listen on the radio at least S s for other robots: one id from two sources, this robot's "
                        "own id, a clock beyond security.max_age fail the check (default: as long as --wait; 0: off)")

    f.add_argument("--log-dir", type=Path, default=OUT / "logs", metavar="DIR",
                   help=f"where the trial's logs go: its disk must hold them (default: {OUT}/logs)")
    f.add_argument("--duration", type=_seconds, default=None, metavar="S",
                   help="the trial's length, for the disk check (default: the scenario's sim.duration)")

    sv = sub.add_parser("service", help="run a robot as a systemd service: starts at boot, waits for the station")
    sv.add_argument("action", choices=["install", "status", "logs", "uninstall"], help="what to do with the robot's unit")
    sv.add_argument("robot_config", help="the robot file (robot<ID>.yaml); it must have a station section")
    sv.add_argument("--user", action="store_true", help="a user unit (~/.config/systemd/user) instead of a system one "
                    "(default: system, which needs sudo; real-time priority by capability)")
    sv.add_argument("--dir", type=Path, default=None, metavar="DIR",
                    help="working folder: trial logs go to DIR/out/logs (default: the robot file's folder)")
    sv.add_argument("--cpus", default="1", metavar="LIST", help="qbot run --cpus: the CPUs of the loop (default: 1)")
    sv.add_argument("--out", type=Path, default=None, metavar="DIR",
                    help="install: write the unit into DIR and do not enable it, e.g. to review it (default: systemd's folder)")

    d = sub.add_parser("devices", help="list the serial ports, what each looks like; write udev rules for stable names")
    d.add_argument("--name", action="append", default=[], metavar="PORT=ROLE",
                   help="give a port (its device or USB serial number) a role: radio, base or sensor "
                        "(repeatable; default: the ports whose role is clear from their USB strings)")
    d.add_argument("--udev", type=Path, default=None, metavar="FILE",
                   help="write udev rules naming the ports /dev/qbot-radio, /dev/qbot-base, /dev/qbot-sensor (default: none)")
    d.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the list as JSON (default: none)")
    return p


def _run_one(args):
    """Worker entry point (top level so a process pool can pickle it)."""
    from qbot_runtime.registry import resolve

    scenario, seed, log_dir = args
    return resolve("sim.run_once")(scenario, seed, None, log_dir)


def _simulate(sc: Scenario, seeds: list[int], jobs: int, quiet: bool, log_root: Path | None = None):
    from tqdm import tqdm

    from qbot_runtime.registry import resolve

    run_once = resolve("sim.run_once")
    results = []
    started = threading.Event()
    if not quiet:  # the first run after an install compiles the kernels: say so instead of a frozen 0 %
        notice = threading.Timer(1.5, lambda: started.is_set() or tqdm.write(
            "compiling the simulator's kernels with numba (the first run after an install or an upgrade, "
            "about 7 s; they are cached for the next runs)", file=sys.stderr))
        notice.daemon = True
        notice.start()
    if jobs <= 1 or len(seeds) == 1:
        for seed in seeds:
            with tqdm(total=100, desc=f"{sc.name} seed {seed}", unit="%", disable=quiet, leave=False,
                      bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}") as bar:
                def progress(frac, bar=bar):
                    if frac > 0:
                        started.set()
                    bar.n = int(100 * frac)
                    bar.refresh()
                results.append(run_once(sc, seed, progress, _log_dir(log_root, seed)))
        started.set()
        return results
    from qbot_runtime.tools.jobs import pool_map

    by_seed = {}
    with tqdm(total=len(seeds), desc=f"{sc.name} ({jobs} jobs)", unit="run", disable=quiet) as bar:
        for seed, result in pool_map(_run_one, seeds, jobs, args=lambda s: ((sc, s, _log_dir(log_root, s)),)):
            started.set()
            by_seed[seed] = result
            bar.update(1)
    return [by_seed[s] for s in seeds]


def _log_dir(root: Path | None, seed: int) -> Path | None:
    return None if root is None else root / f"seed{seed}"


def cmd_sim(args) -> int:
    from qbot_runtime.algorithm.metrics import format_table, summarise
    from qbot_runtime.registry import resolve

    sc = load_scenario(args.config, args.overrides)
    seed0 = sc.sim.seed if args.seed is None else args.seed
    seeds = [seed0 + k for k in range(args.runs)]
    jobs = args.jobs or min(args.runs, os.cpu_count() or 1)
    check_memory(sc, len(sc.robots), min(jobs, args.runs), source=args.config, team_arrays=True)
    try:  # what the simulator would refuse, before any run starts
        resolve("sim.choose_simulator")(sc, args.log)
    except ConfigError as exc:
        raise ConfigError(exc.reason, source=args.config, key=exc.key) from None
    t0 = time.perf_counter()
    results = _simulate(sc, seeds, jobs, args.quiet, args.log)
    wall = time.perf_counter() - t0
    ids = [r.id for r in sc.robots]
    rows = summarise(ids, [r.fre for r in results], [r.le for r in results])
    rule = sc.trigger.rule + (f" (epsilon {sc.trigger.floor:g})" if sc.trigger.rule == "floor" else "")
    print(f"{sc.name}: {args.runs} run(s), seeds {seeds[0]}..{seeds[-1]}, {sc.sim.duration:g} s at "
          f"{sc.sim.dt * 1000:g} ms, N = {sc.particle_filter.particles}, trigger rule {rule}, {wall:.1f} s wall")
    print(format_table(rows, sc.paper_table, sc.paper_table_name))
    from qbot_runtime.algorithm.graph import start_components

    groups = start_components(sc)
    if len(groups) > 1:
        print(f"the team starts disconnected: {len(groups)} groups out of each other's radio range "
              f"({sc.radio.range:g} m): {', '.join(str(g) for g in groups)}")
    if args.overrides and not sc.paper_table and load_scenario(args.config).paper_table:
        print(f"(the --set values change the settings of {args.config}: its paper table is not shown beside them)")
    if args.log is not None:
        print(f"wrote trial logs to {args.log} (qbot report {args.log})")
    if args.json is not None:
        from qbot_runtime.algorithm.metrics import interval_stats

        doc = {"run_count": args.runs, "seed": seed0,
               "robots": [{"id": r.id, "fre_mean": r.fre_mean, "fre_std": r.fre_std, "fre_median": r.fre_median,
                           "fre_max": r.fre_max, "le_mean": r.le_mean, "le_std": r.le_std, "le_median": r.le_median,
                           "le_p90": r.le_p90, "le_max": r.le_max,
                           "inter_event_s": interval_stats([res.event_t[k] for res in results])}
                          for k, r in enumerate(rows)],
               "runs": [run_record(res) for res in results],
               "connected_at_start": len(groups) == 1, "start_groups": groups,
               "wall_s": wall, "scenario": sc.name, "trigger_rule": sc.trigger.rule,
               "overrides": list(args.overrides), "paper_table": sc.paper_table_name or None}
        _write(args.json, json.dumps(doc, indent=2) + "\n")
        print(f"wrote {args.json}")
    if args.plot is not None:
        from qbot_runtime.tools.plots import plot_distributions, plot_runs

        try:
            args.plot.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cannot create the plot folder ({exc.strerror})", source=str(args.plot)) from None
        for path in plot_runs(sc, results, args.plot) + plot_distributions(sc, results, args.plot):
            print(f"wrote {path}")
    return 0


def run_record(res) -> dict:
    """One run of ``qbot sim --json``'s ``runs``: its seed, and per robot fre_i, LE_i, events,
    ticks and filter resets (re-initialisations of its particle cloud)."""
    resets = res.counters.get("pf_reinitialisations") or [0] * len(res.ids)
    reseeds = res.counters.get("pf_reseeds") or [0] * len(res.ids)
    return {"seed": res.seed, "wall_s": res.wall_s,
            "robots": [{"id": rid, "fre": res.fre[k], "le": res.le[k], "events": res.events[k],
                        "samples": res.samples[k], "filter_resets": int(resets[k]),
                        "filter_reseeds": int(reseeds[k])} for k, rid in enumerate(res.ids)]}


def _write(path: Path, text: str) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    except OSError as exc:
        raise ConfigError(f"cannot write ({exc.strerror})", source=str(path)) from None


def cmd_check_gains(args) -> int:
    from qbot_runtime.algorithm.gains import check_gains, format_report

    sc = load_scenario(args.config, args.overrides)
    print(format_report(sc, check_gains(sc)))
    if args.measure:
        print("\n".join(measured_intervals(sc, args.seed)))
    return 0


def measured_intervals(sc: Scenario, seed: int | None = None) -> list[str]:
    """One seeded run of the scenario: each robot's inter-event times and fre_i (36)."""
    from qbot_runtime.algorithm.metrics import interval_stats
    from qbot_runtime.registry import resolve

    seed = sc.sim.seed if seed is None else seed
    res = resolve("sim.run_once")(sc, seed)
    lines = ["", f"measured in one run (seed {seed}, {sc.sim.duration:g} s): inter-event times, ms"]
    for rid, t, fre in zip(res.ids, res.event_t, res.fre):
        st = interval_stats([t])
        if not st["count"]:
            lines.append(f"  robot {rid}: fewer than two events")
            continue
        lines.append(f"  robot {rid}: min {st['min'] * 1e3:.3g}  p10 {st['p10'] * 1e3:.3g}  median {st['median'] * 1e3:.3g}"
                     f"  p90 {st['p90'] * 1e3:.3g}  max {st['max'] * 1e3:.4g}  (cv {st['cv']:.2f}, fre_i {fre:.2f} %)")
    return lines


def cmd_config_keys(_args) -> int:
    from qbot_runtime.config.robot_file import RobotFile
    from qbot_runtime.config.scenario import Scenario
    from qbot_runtime.config.schema import describe
    from qbot_runtime.config.station_file import StationFile

    for title, cls in (("the scenario", Scenario), ("a robot file (qbot run)", RobotFile),
                       ("the station file (qbot station)", StationFile)):
        print(f"# keys of {title}")
        for name, tp, default, doc in describe(cls):
            if tp == "section":
                print(f"\n[{name}] {doc}")
            else:
                print(f"  {name} = {default}  ({tp})  {doc}")
        print()
    return 0


def cmd_emulate(args) -> int:
    import signal
    import threading

    from qbot_runtime.registry import resolve

    major, minor = (int(v) for v in args.natnet_version.split("."))
    load_scenario(args.config, args.overrides)  # one clean ConfigError before anything starts
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    emu = resolve("sim.emulation")(args.config, args.out, seed=args.seed, base=args.base,
                                   natnet_version=(major, minor), overrides=args.overrides, station=args.station)
    try:
        emu.start()
    except OSError as exc:
        raise ConfigError(f"cannot start the emulators ({exc})") from None
    try:
        for rid, path in emu.robot_files.items():
            print(f"robot {rid}: {path}")
        print(f"natnet server on 127.0.0.1:{emu.natnet.command_port} (NatNet {args.natnet_version})")
        if emu.station_file is not None:
            print(f"station: {emu.station_file}")
        print("ready", flush=True)
        stop.wait(args.duration)
    finally:
        emu.close()
    print("stopped", flush=True)
    return 0


def cmd_run(args) -> int:
    from qbot_runtime.config.robot_file import load_robot_config
    from qbot_runtime.runtime.robot_runtime import run_robot

    rc = load_robot_config(args.config)
    if args.robot is not None and args.robot != rc.robot_id:
        raise ConfigError(f"this is robot {rc.robot_id}'s file, not robot {args.robot}'s", source=args.config,
                          key="robot_id")
    log = None
    if not args.no_log:
        log = args.log or OUT / "logs" / f"robot{rc.robot_id}-{time.strftime('%Y%m%d-%H%M%S')}.mcap"
        if log.is_file() and log.stat().st_size > 0 and not args.overwrite:
            raise ConfigError("exists (the log of an earlier trial, or another file): give another path, "
                              "or --overwrite to replace it", source=f"--log {log}")
    cpus = None
    if args.cpus:
        try:
            cpus = [int(c) for c in args.cpus.split(",")]
        except ValueError:
            raise ConfigError(f"--cpus expects a comma-separated list of integers, got {args.cpus!r}") from None
    result = run_robot(rc, log_path=log, duration=args.duration, realtime=args.realtime, cpus=cpus,
                       status=not args.quiet)
    s = result["summary"] or {}
    print(f"robot {result['robot']}: {result['ticks']} ticks at {result['achieved_rate']:.1f} Hz, "
          f"{result['overruns']} overruns; fre {s.get('fre', 0.0):.2f} %"
          + (f", LE {s['le']:.3f} m" if s.get("le") is not None else "")
          + (f"; log {result['log']}" if result["log"] else ""))
    faults = result["faults"]
    for line in format_faults(faults):
        print(f"robot {result['robot']}: {line}")
    if faults["log_error"] is not None:
        print(f"qbot run: error: the trial log failed: {faults['log_error']}", file=sys.stderr)
        return 3
    return 0


def format_faults(faults: dict) -> list[str]:
    """What went wrong in a run, for people: failsafe transitions, devices, the log."""
    lines = []
    stops = [tr for tr in faults["transitions"] if tr["to"] != "RUN"]
    if stops:
        causes = sorted({tr["cause"] for tr in stops})
        lines.append(f"failsafe: {len(faults['transitions'])} transition(s), causes {', '.join(causes)}; "
                     f"ended in {faults['final_mode']}" + (f" ({faults['final_cause']})" if faults["final_cause"] else ""))
    events = faults["device_events"]
    for kind in sorted({e["device"] for e in events}):
        mine = [e for e in events if e["device"] == kind]
        counts = {name: sum(1 for e in mine if e["event"] == name) for name in ("lost", "reopened", "guard_stop")}
        parts = [f"{n} {name.replace('_', ' ')}" for name, n in counts.items() if n]
        last = mine[-1]
        lines.append(f"{kind}: {', '.join(parts) or mine[-1]['event']}; last: {last['event']}: {last['detail']}")
    for rid, c in sorted(faults.get("id_conflicts", {}).items()):
        lines.append(f"radio: identity conflict: robot id {rid} heard from {', '.join(c['sources'])}; "
                     f"{c['dropped']} frame(s) refused, accepted only from {c['bound'] or 'nobody'}")
    if faults["invalid_readings"]:
        lines.append(f"sensor: {faults['invalid_readings']} reading(s) outside the plausible range dropped")
    if faults.get("implausible_poses"):
        lines.append(f"mocap: {faults['implausible_poses']} implausible pose(s) dropped before the estimator "
                     "(a jump faster than robot_model.v_max or omega_max allows)")
    if faults["log_error"] is not None:
        after = faults.get("log_error_detected_after")
        lines.append("log: writing failed" + (f" (seen {after:.2f} s after the failed write)" if after is not None else "")
                     + f": {faults['log_error']}; the rest of the run is not logged")
    return lines


def cmd_log(args) -> int:
    from qbot_runtime.logs.export import export, format_export
    from qbot_runtime.logs.log_reader import format_info, log_info

    if args.log_command == "info":
        print(format_info(log_info(args.file)))
    elif args.log_command == "merge":
        from qbot_runtime.logs.team import merge

        out = args.out if args.out is not None else Path(args.dir) / "team.mcap"
        res = merge(args.dir, out, align=args.align, tolerance=args.clock_tolerance,
                    progress=_merge_progress())
        print(res.describe())
        if args.plot is not None:
            from qbot_runtime.tools.plots import plot_team

            print(f"wrote {plot_team(res.out, args.plot)}")
        return 0
    elif args.log_command == "rotate":
        from qbot_runtime.logs.rotate import rotate

        print(rotate(args.dir, args.keep, args.to, args.delete).describe())
        return 0
    elif args.log_command == "dialect":
        from qbot_runtime.comm import tool_dialect

        folder, changed = tool_dialect.install()
        print(f"{'installed' if changed else 'up to date:'} the '{tool_dialect.NAME}' MAVLink dialect in {folder}")
        print(f"decode a tlog by message name: {tool_dialect.dump_command('FILE.tlog')}")
    else:
        res = export(args.file, args.format, args.out, args.channels)
        print(format_export(res))
        if res.fmt == "tlog":
            from qbot_runtime.comm import tool_dialect

            try:
                folder, changed = tool_dialect.install()
            except QbotError as exc:
                print(f"(the MAVLink tools' dialect is not installed: {exc})", file=sys.stderr)
            else:
                if changed:
                    print(f"installed the '{tool_dialect.NAME}' MAVLink dialect in {folder}")
                print(f"decode by message name: {tool_dialect.dump_command(res.out)}")
    return 0


def _merge_progress():
    """A tqdm bar on stderr for a long merge (none for short ones or when not a terminal)."""
    from tqdm import tqdm

    state = {}

    def update(done: int, total: int) -> None:
        bar = state.get("bar")
        if bar is None:
            if done >= total:
                return
            bar = state["bar"] = tqdm(total=total, unit="msg", unit_scale=True, desc="merging", leave=False,
                                      disable=not sys.stderr.isatty())
        bar.update(done - bar.n)
        if done >= total:
            bar.close()

    return update


def cmd_replay(args) -> int:
    from qbot_runtime.tools.replay import format_replay, replay

    res = replay(args.file)
    print(format_replay(res))
    if args.json is not None:
        _write(args.json, json.dumps(res.as_dict(), indent=2) + "\n")
    return 0 if res.identical else 1


def cmd_report(args) -> int:
    from qbot_runtime.tools.report import report

    return report(Path(args.dir), json_path=args.json, plot_dir=args.plot)


def cmd_sil(args) -> int:
    from qbot_runtime.tools.report import report
    from qbot_runtime.tools.sil import crash_report, run_sil, station_metrics

    sc = load_scenario(args.config, args.overrides)  # one clean error before anything starts
    check_memory(sc, 1, len(sc.robots), source=args.config)  # one qbot run process per robot
    if args.no_station and (args.estop_at is not None or args.web is not None):
        raise ConfigError("--estop-at and --web need the station (drop --no-station)")
    out = args.out or OUT / f"sil-{time.strftime('%Y%m%d-%H%M%S')}"
    if any((out / "trial").glob("robot*.mcap")):
        raise ConfigError("holds the logs of an earlier rehearsal: give another --out", source=str(out / "trial"))
    print(f"sil: {args.duration:g} s in real time, logs in {out / 'trial'}", flush=True)
    tty = sys.stderr.isatty()
    shown = {"t": -10.0}

    def progress(elapsed, status):
        if not tty and elapsed - shown["t"] < 5.0:  # a log file: a line every 5 s, not a flood
            return
        shown["t"] = elapsed
        line = f"sil {min(elapsed, args.duration):5.1f}/{args.duration:g} s | " + " | ".join(
            f"robot {rid}: {st}" for rid, st in sorted(status.items()))
        print(("\r" + line.ljust(100)) if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)

    robots, trial = run_sil(args.config, out, args.duration, base=args.base, overrides=args.overrides,
                            seed=args.seed, progress=progress, station=not args.no_station, estop_at=args.estop_at,
                            web=args.web)
    if tty:
        print(file=sys.stderr)
    crashed = [r for r in robots if r.returncode != 0]
    for r in crashed:
        print("sil: " + crash_report(r), file=sys.stderr)
    if all(not r.log.exists() for r in robots if r.robot):
        raise ConfigError("no robot wrote a log", source=str(trial))
    report(trial, json_path=args.json, plot_dir=args.plot)
    metrics = station_metrics(trial)
    if metrics is not None:
        print(format_station_metrics(metrics))
        if args.json is not None:
            doc = json.loads(args.json.read_text())
            doc["station"] = metrics
            for k in ("start_skew_ms", "estop_latency_ms", "estop_latency_max_ms"):
                if k in metrics:
                    doc[k] = metrics[k]
            args.json.write_text(json.dumps(doc, indent=2))
    return 1 if crashed else 0


def format_station_metrics(m: dict) -> str:
    lines = []
    if "start_skew_ms" in m:
        late = ", ".join(f"robot {r} {v:+.1f} ms" for r, v in m.get("start_late_ms", {}).items())
        lines.append(f"station: start skew {m['start_skew_ms']:.1f} ms over robots {m['robots_started']} "
                     f"(first moving tick after the start time: {late})")
    else:
        lines.append("station: no robot started")
    if "estop_latency_ms" in m:
        per = ", ".join(f"robot {r} {v:.1f} ms" for r, v in m["estop_latency_ms"].items()) or "none"
        mx = m.get("estop_latency_max_ms")
        lines.append(f"station: e-stop latency {per}" + (f"; max {mx:.1f} ms" if mx is not None else "")
                     + ("" if m.get("estop_reached") else " -- NOT every robot stopped for it"))
    return "\n".join(lines)


def cmd_station(args) -> int:
    from qbot_runtime.config.station_file import load_station_config
    from qbot_runtime.tools.station_app import cmd_station as run

    cfg = load_station_config(args.config)
    if (args.estop_at is not None) and not args.start:
        raise ConfigError("--estop-at needs --start (an unattended trial)")
    if args.web_origins and args.web is None:
        raise ConfigError("--web-origin needs --web")
    return run(cfg, start=args.start, duration=args.duration, estop_at=args.estop_at, web=args.web,
               web_origins=args.web_origins, log_path=args.log)


def cmd_live_view(args) -> int:
    from qbot_runtime.tools.live_view import collect, draw

    try:
        got = collect(args.url, args.seconds)
    except (OSError, TimeoutError) as exc:
        raise ConfigError(f"cannot connect: {exc}", source=args.url) from None
    if not any(t.endswith("/scene") for t in got):
        raise ConfigError(f"heard no robot in {args.seconds:g} s (channels: {', '.join(sorted(got)) or 'none'})",
                          source=args.url)
    draw(got, args.png)
    print(f"wrote {args.png}: {sum(map(len, got.values()))} messages on {len(got)} channels")
    return 0


def cmd_estop(args) -> int:
    from qbot_runtime.tools.station_app import cmd_estop as run  # lean: the station file is read when needed

    return run(args.config, timeout=args.timeout, as_json=args.json)


def cmd_bench(args) -> int:
    from qbot_runtime.tools.bench import main as bench_main

    argv = (["--quick"] if args.quick else []) + (["--json", str(args.json)] if args.json else [])
    argv += (["--plot", str(args.plot)] if args.plot else []) + [a for s in args.sizes for a in ("--sizes", s)]
    return bench_main(argv)


def cmd_sweep(args) -> int:
    from qbot_runtime.tools.sweep import format_cost, format_sweep, parse_grid, predict_from_bench, run_sweep

    bench_doc = None
    if args.bench is not None:
        try:
            bench_doc = json.loads(args.bench.read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"cannot read a bench JSON file ({exc})", source=str(args.bench)) from None
    stats: dict = {}
    rows = run_sweep(args.config, parse_grid(args.grid), args.runs, seed=args.seed, jobs=args.jobs,
                     scheduler=args.scheduler, out_dir=args.out, progress=True, overrides=args.overrides,
                     stats=stats)
    print(format_sweep(rows))
    where = f"Dask at {args.scheduler}" if args.scheduler else (f"{args.jobs} job{'s' if args.jobs != 1 else ''}" if args.jobs else "")
    print(format_cost(stats, where))
    if bench_doc is not None:
        print(predict_from_bench(stats, bench_doc))
    return 0


def cmd_preflight(args) -> int:
    from qbot_runtime.tools.host_checks import host_reports
    from qbot_runtime.tools.preflight import KINDS, format_host, format_reports, run_preflight
    from qbot_runtime.config.robot_file import load_robot_config

    rc = load_robot_config(args.robot_config)
    reports = run_preflight(rc, wait_s=args.wait, listen_s=args.listen)
    sim = rc.scenario.sim
    duration = args.duration if args.duration is not None else sim.duration
    host = host_reports({k: getattr(rc.devices, k) for k in KINDS}, args.log_dir, duration, 1.0 / sim.dt)
    print(format_reports(rc, reports))
    print(format_host(host))
    ok = all(r.ok for r in reports) and all(r.ok for r in host)
    if args.json is not None:
        def rows(rs):
            return [{"kind": r.kind, "url": r.url, "ok": r.ok, "info": r.info, "error": r.error} for r in rs]

        doc = {"robot": rc.robot_id, "ok": ok, "devices_ok": all(r.ok for r in reports),
               "devices": rows(reports), "host": rows(host)}
        _write(args.json, json.dumps(doc, indent=2, default=str) + "\n")
    return 0 if ok else 1


def cmd_service(args) -> int:
    from qbot_runtime.tools import service

    if args.action == "install":
        path = service.install(args.robot_config, args.user, args.dir, args.cpus, dest=args.out)
        scope = "--user " if args.user else ""
        print(f"wrote {path}")
        if args.out is None:
            print(f"enabled: it starts at {'login' if args.user else 'boot'}; now: systemctl {scope}start {path.name}")
        return 0
    if args.action == "status":
        print(service.status(args.robot_config, args.user), end="")
    elif args.action == "logs":
        print(service.logs(args.robot_config, args.user), end="")
    else:
        print(f"removed {service.uninstall(args.robot_config, args.user)}")
    return 0


def cmd_devices(args) -> int:
    from qbot_runtime.tools.devices import assign, format_devices, list_devices, robot_file_lines, to_data, udev_rules

    ports = list_devices()
    print(format_devices(ports))
    names = {}
    for item in args.name:
        key, sep, role = item.rpartition("=")
        if not sep or not key:
            raise ConfigError(f"expects PORT=ROLE, got {item!r}", source="--name")
        names[key] = role.strip()
    try:
        chosen = assign(ports, names)
    except ValueError as exc:
        raise ConfigError(str(exc), source="--name") from None
    if chosen:
        print("\nwith the udev rules, a robot file names them:\ndevices:")
        print("\n".join(robot_file_lines(chosen)))
    missing = [r for r in ("radio", "base", "sensor") if r not in chosen]
    if missing:
        print(f"\nno port taken as {', '.join(missing)} (none looks like one, or several do: --name PORT=ROLE)")
    if args.udev is not None:
        if not chosen:
            raise ConfigError("no port has a role: nothing to write (--name PORT=ROLE)", source="--udev")
        try:
            text = udev_rules(chosen)
        except ValueError as exc:
            raise ConfigError(str(exc), source="--udev") from None
        _write(args.udev, text)
        print(f"wrote {args.udev} (install it as docs/udev.md says)")
    if args.json is not None:
        _write(args.json, json.dumps({"ports": to_data(ports), "roles": {r: p.device for r, p in chosen.items()}},
                                     indent=2) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["estop"]:  # the e-stop: its own small parser, not the twenty commands'
        args = _estop_arguments(_Parser(prog="qbot estop", description="emergency stop of the whole team, "
                                                                       "from any shell")).parse_args(argv[1:])
        args.command = "estop"
    else:
        args = _parser().parse_args(argv)
    handler = {"sim": cmd_sim, "check-gains": cmd_check_gains, "config-keys": cmd_config_keys,
               "emulate": cmd_emulate, "preflight": cmd_preflight, "bench": cmd_bench,
               "sweep": cmd_sweep, "run": cmd_run, "log": cmd_log, "replay": cmd_replay,
               "report": cmd_report, "sil": cmd_sil, "station": cmd_station, "estop": cmd_estop,
               "live-view": cmd_live_view, "devices": cmd_devices, "service": cmd_service}[args.command]
    try:
        return handler(args)
    except BrokenPipeError:  # `qbot config-keys | head`: the reader left; say nothing more
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except OSError:
            pass
        return 0
    except QbotError as exc:
        print(f"qbot: error: {exc}", file=sys.stderr)
        return getattr(exc, "exit_code", 2)
    except KeyboardInterrupt:
        print("qbot: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
