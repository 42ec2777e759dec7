"""Figures of the README that no single ``qbot sim --plot`` draws.

``python -m qbot_runtime.tools.figures collapse OUT.png [--seed S] [--config CONFIG]`` runs one seed of
case 1 twice in the in-process simulator, with the first round's settings (the filter's old
roughening, the floor rule on held states, (35) on the own broadcast state, (15) with equal weights)
and with today's defaults, and draws, side by side, each robot's own estimate error |p_s - source|,
its fused error (LE_i(t) of (37)) and the spread of its particle cloud. Seed 30 of case 1 is the
run in which, with the first round's settings, a cloud collapsed 1.6 m from the source.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from qbot_runtime.config.scenario import Scenario, load_scenario
from qbot_runtime.errors import ConfigError

#: the settings of the first round (before issue 13), as --set overrides
FIRST_ROUND = ("particle_filter.roughening=0.05", "particle_filter.min_jitter=0.002", "trigger.rule=floor",
               "trigger.hold=zero", "consensus.own_state=broadcast", "fusion.weights=equal",
               "particle_filter.reseed_after=0")

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "config" / "paper_case1.yaml"


def trace(sc: Scenario, seed: int, every: float = 0.02) -> dict:
    """One run of ``sc`` in World: every ``every`` s, each robot's own error, fused error and spread."""
    from qbot_runtime.registry import resolve

    world = resolve("sim.world")(sc, seed)
    src = np.asarray(sc.source, float)
    steps = int(round(sc.sim.duration / sc.sim.dt))
    stride = max(1, int(round(every / sc.sim.dt)))
    t, own, fused, spread = [], [], [], []
    for k in range(steps):
        outs = world.step()
        if k % stride == stride - 1:
            t.append(outs[0].t)
            own.append([np.hypot(*(np.asarray(o.estimate) - src)) for o in outs])
            fused.append([np.hypot(*(np.asarray(o.fused) - src)) for o in outs])
            spread.append([nd.core.pf.spread for nd in world.nodes])
    return {"t": np.array(t), "own": np.array(own), "fused": np.array(fused), "spread": np.array(spread),
            "ids": [r.id for r in sc.robots], "reseeds": [nd.core.pf.reseeds for nd in world.nodes]}


def collapse_figure(out: str | Path, config: str | Path = DEFAULT_CONFIG, seed: int = 30,
                    overrides: tuple[str, ...] = ()) -> Path:
    """The before / after figure of the README (module docstring); returns the PNG's path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [("first round: roughening 0.05, floor rule, (15) equal weights",
             trace(load_scenario(config, [*FIRST_ROUND, *overrides]), seed)),
            ("now: roughening 0.2, dynamic rule, (15) by spread, detector",
             trace(load_scenario(config, list(overrides)), seed))]
    fig, axes = plt.subplots(2, 2, figsize=(12, 7), sharex=True, sharey="row")
    for col, (title, tr) in enumerate(runs):
        ax = axes[0, col]
        for k, rid in enumerate(tr["ids"]):
            line, = ax.plot(tr["t"], tr["own"][:, k], lw=1.0, label=f"robot {rid}: own |p_s - source|")
            ax.plot(tr["t"], tr["fused"][:, k], lw=1.6, ls="--", color=line.get_color(),
                    label=f"robot {rid}: fused, LE_i(t)")
        ax.set_yscale("log")
        ax.set_title(f"{title}\nseed {seed}: final LE_i " + ", ".join(f"{v:.2f}" for v in tr["fused"][-1]) + " m",
                     fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax = axes[1, col]
        for k, rid in enumerate(tr["ids"]):
            ax.plot(tr["t"], tr["spread"][:, k], lw=1.0, label=f"robot {rid} (re-seeds: {tr['reseeds'][k]})")
        ax.set_yscale("log")
        ax.set_xlabel("t (s)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    axes[0, 0].set_ylabel("error (m)")
    axes[1, 0].set_ylabel("cloud spread (m)")
    axes[0, 1].legend(fontsize=7, ncol=2)
    fig.suptitle("One collapsed run of case 1, before and after (simulated, qbot_runtime.tools.figures)", fontsize=11)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m qbot_runtime.tools.figures", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="figure", required=True)
    c = sub.add_parser("collapse", help="one run before and after the filter and fusion changes of issue 13")
    c.add_argument("out", help="PNG to write")
    c.add_argument("--seed", type=int, default=30, help="the run's seed (default 30: a collapse before)")
    c.add_argument("--config", default=str(DEFAULT_CONFIG), help="scenario (default: config/paper_case1.yaml)")
    c.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a key in both runs (e.g. particle_filter.particles=2000)")
    args = ap.parse_args(argv)
    try:
        print(collapse_figure(args.out, args.config, args.seed, tuple(args.overrides)))
    except ConfigError as exc:  # one line, as the qbot commands give it
        print(f"figures: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
