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
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from qbot_runtime.tools.sil import run_sil, station_metrics

CONFIG = Path(__file__).resolve().parents[2] / "config" / "paper_experiment.yaml"
TARGETS = {"start_skew_ms": 20.0, "estop_latency_max_ms": 100.0}
OVERRIDES = ["sim.dt=0.002", "particle_filter.particles=1000"]


def measure(runs: int = 3, losses=(0.0, 0.2), duration: float = 3.0, config: Path = CONFIG,
            progress=None) -> dict:
    cases = []
    for loss in losses:
        results = []
        for k in range(runs):
            if progress is not None:
                progress(f"loss {loss:g}: rehearsal {k + 1}/{runs}")
            with tempfile.TemporaryDirectory(prefix="qbot-bench-station-") as tmp:
                t0 = time.monotonic()
                procs, trial = run_sil(config, Path(tmp), duration, overrides=OVERRIDES + [f"radio.loss={loss:g}"],
                                       estop_at=duration / 2, seed=k)
                m = station_metrics(trial) or {}
                m["returncodes"] = [p.returncode for p in procs]
                m["wall_s"] = round(time.monotonic() - t0, 1)
            results.append(m)
        cases.append({"loss": loss, "runs": results, **_summary(results)})
    return {"config": str(config.name), "overrides": OVERRIDES, "duration": duration, "targets": TARGETS,
            "cases": cases}


def _summary(results: list[dict]) -> dict:
    out = {}
    for key in ("start_skew_ms", "estop_latency_max_ms"):
        vals = [r[key] for r in results if r.get(key) is not None]
        out[key] = {"median": statistics.median(vals) if vals else None, "max": max(vals) if vals else None}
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


def _pair(d: dict) -> str:
    if d["median"] is None:
        return "-"
    return f"{d['median']:.1f} / {d['max']:.1f}"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m qbot_runtime.tools.bench_station", description=__doc__.split("\n")[0])
    p.add_argument("--runs", type=int, default=3, help="rehearsals per air loss (default 3)")
    p.add_argument("--loss", type=float, action="append", default=None, metavar="P",
                   help="an air loss to measure at, 0..1; repeat for several (default 0 and 0.2)")
    p.add_argument("--duration", type=float, default=3.0, metavar="S", help="trial length, s; the e-stop at half (default 3)")
    p.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the figures as JSON (default: none)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.runs < 1 or not args.duration > 0 or any(not 0 <= x < 1 for x in (args.loss or ())):
        print("bench_station: --runs >= 1, --duration > 0, --loss in [0, 1)", file=sys.stderr)
        return 2
    doc = measure(args.runs, tuple(args.loss) if args.loss else (0.0, 0.2), args.duration,
                  progress=lambda s: print(f"measuring {s} ...", file=sys.stderr, flush=True))
    print(format_table(doc))
    if args.json is not None:
        args.json.write_text(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
