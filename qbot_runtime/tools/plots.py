"""Figures like the paper's Figures 3-6: trajectories over the field, and LE_i(t).

``trajectories.png``  six panels at t = 0 .. T: the noise-free field as the background,
                      initial positions (red dots), trajectories (black), current
                      positions (yellow stars), the source (red star), the estimates (x)
``localisation_error.png``  LE_i(t) of the first run, and the mean and spread over all runs
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from qbot_runtime.config.scenario import Scenario
from qbot_runtime.algorithm.signal_model import SignalModel


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


#: teams larger than this get no per-robot legend (and one pooled inter-event histogram):
#: a legend of hundreds of entries is slow to place and says nothing
LEGEND_MAX = 12


def _paths_with_gaps(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every robot's path of ``xy`` (robots, K, 2) as one x and one y array, NaN between
    robots: one line artist for the whole team."""
    gap = np.full((xy.shape[0], 1, 2), np.nan)
    flat = np.concatenate([xy, gap], axis=1).reshape(-1, 2)
    return flat[:, 0], flat[:, 1]


def plot_runs(sc: Scenario, results, out_dir: Path) -> list[Path]:
    plt = _pyplot()
    out_dir = Path(out_dir)
    paths = [out_dir / "trajectories.png", out_dir / "localisation_error.png"]
    run = results[0]
    model = SignalModel.from_config(sc.field)
    a = sc.arena
    gx, gy = np.meshgrid(np.linspace(a.x_min, a.x_max, 200), np.linspace(a.y_min, a.y_max, 200))
    field = model.mean(np.stack([gx, gy], axis=-1), sc.source)
    T = run.t[-1]
    times = np.linspace(0.0, T, 6)
    fig, axes = plt.subplots(2, 3, figsize=(13, 8.5), constrained_layout=True)
    for panel, (ax, tt) in enumerate(zip(axes.flat, times)):
        k = int(np.searchsorted(run.t, tt - 1e-9))
        k = min(k, len(run.t) - 1)
        cs = ax.contourf(gx, gy, field, levels=20, cmap="viridis")
        ax.plot(*_paths_with_gaps(run.hand[:, : k + 1]), "k-", lw=1)  # one artist for the team
        ax.plot(run.hand[:, 0, 0], run.hand[:, 0, 1], "o", color="red", ms=5, ls="none")
        ax.plot(run.hand[:, k, 0], run.hand[:, k, 1], "*", color="yellow", mec="k", mew=0.4, ms=11, ls="none")
        ax.plot(run.fused[:, k, 0], run.fused[:, k, 1], "x", color="white", ms=6, ls="none")
        ax.plot(*sc.source, "*", color="red", mec="k", ms=18)
        ax.set_xlim(a.x_min, a.x_max)
        ax.set_ylim(a.y_min, a.y_max)
        ax.set_aspect("equal")
        ax.set_title(f"({'abcdef'[panel]}) t = {run.t[k]:.1f} s")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    fig.colorbar(cs, ax=axes, shrink=0.6, label="signal strength f(x, r)")
    kind = getattr(run, "kind", "seed")  # a simulated run's seed, or a trial's folder
    fig.suptitle(f"{sc.name}: movement of {len(run.ids)} robots ({kind} {run.seed}); x = fused estimates p'_s")
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), constrained_layout=True)
    for i, rid in enumerate(run.ids):
        axes[0].plot(run.t, run.le_t[i], label=f"robot {rid}")
    kind = getattr(run, "kind", "seed")
    axes[0].set_title(f"LE_i(t), {kind} {run.seed}")
    n = min(len(r.t) for r in results)
    stack = np.stack([r.le_t[:, :n] for r in results])  # (runs, robots, K)
    t = run.t[:n]
    for i, rid in enumerate(run.ids):
        m = stack[:, i].mean(axis=0)
        lo, hi = np.percentile(stack[:, i], [10, 90], axis=0)
        axes[1].plot(t, m, label=f"robot {rid} mean")
        axes[1].fill_between(t, lo, hi, alpha=0.2)
    axes[1].set_title(f"LE_i(t) over {len(results)} {'trial' if kind == 'trial' else 'run'}(s): mean, 10-90 % band")
    for ax in axes:
        ax.set_xlabel("t (s)")
        ax.set_ylabel("localisation error (m)")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
        if len(run.ids) <= LEGEND_MAX:
            ax.legend()
    fig.savefig(paths[1], dpi=110)
    plt.close(fig)
    return paths


def plot_distributions(sc: Scenario, results, out_dir: Path) -> list[Path]:
    """Two figures over the runs: each robot's final LE_i (one dot a run, the median and the 90th
    percentile marked), and the distribution of the times between its events (log scale): a
    trigger that has become periodic shows as one spike."""
    plt = _pyplot()
    out_dir = Path(out_dir)
    paths = [out_dir / "le_distribution.png", out_dir / "inter_event_times.png"]
    ids = results[0].ids
    le = np.array([r.le for r in results])  # (runs, robots)
    fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
    rng = np.random.default_rng(0)  # jitter of the dots only: a drawing, not a simulation draw
    for k, rid in enumerate(ids):
        x = k + rng.uniform(-0.15, 0.15, len(results))
        ax.plot(x, le[:, k], "o", alpha=0.6, ms=5)
        ax.hlines([np.median(le[:, k]), np.percentile(le[:, k], 90)], k - 0.3, k + 0.3, colors=["k", "tab:red"],
                  linestyles=["-", "--"])
    step = -(-len(ids) // LEGEND_MAX)  # at most LEGEND_MAX labels
    ax.set_xticks(range(0, len(ids), step), [f"robot {rid}" for rid in ids[::step]])
    ax.set_yscale("log")
    ax.set_ylabel("final LE_i (m)")
    ax.set_title(f"{sc.name}: LE_i over {len(results)} run(s); median (black), 90th percentile (red dashed)")
    ax.grid(True, which="both", alpha=0.3)
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
    dt = sc.sim.dt
    groups = [([k], f"robot {rid}") for k, rid in enumerate(ids)] if len(ids) <= LEGEND_MAX else \
        [(list(range(len(ids))), f"all {len(ids)} robots")]
    for members, name in groups:
        gaps = np.concatenate([np.diff(np.asarray(r.event_t[k])) for r in results for k in members
                               if len(r.event_t) > k] or [np.zeros(0)])
        if len(gaps):
            bins = np.geomspace(max(dt, gaps.min()), max(gaps.max(), 2 * dt), 40)
            ax.hist(gaps, bins=bins, histtype="step", lw=1.5, label=f"{name} ({len(gaps)} intervals)")
    ax.set_xscale("log")
    ax.set_xlabel("time between two events of a robot (s)")
    ax.set_ylabel("count")
    ax.set_title(f"{sc.name}: inter-event times, trigger rule {sc.trigger.rule}")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.savefig(paths[1], dpi=110)
    plt.close(fig)
    return paths


def plot_team(merged, png: Path) -> Path:
    """What the Foxglove layout of a merged trial shows, drawn from the merged file itself:
    the arena top-down with each robot's path, its last hand point, fused estimate and links,
    and the source; LE_i(t) and the broadcasts so far against the trial's UTC time."""
    import re

    from qbot_runtime.logs.log_reader import open_log
    from qbot_runtime.logs.schemas import ROBOT_COLOURS

    plt = _pyplot()
    lf = open_log(merged)
    t0 = lf.start_time or 0.0
    paths, est, scene, arena = {}, {}, {}, None
    for channel, ts, msg in lf.messages():
        m = re.fullmatch(r"/robot(\d+)/(state|estimate|scene)", channel)
        if channel == "/arena":
            arena = msg
        elif m:
            rid, kind = int(m.group(1)), m.group(2)
            if kind == "state":
                paths.setdefault(rid, []).append(msg["hand"])
            elif kind == "estimate":
                est.setdefault(rid, []).append((ts - t0, msg.get("le"), msg.get("events")))
            else:
                scene[rid] = msg
    fig = plt.figure(figsize=(12, 5.6), constrained_layout=True)
    grid = fig.add_gridspec(2, 2, width_ratios=[1.1, 1])
    ax = fig.add_subplot(grid[:, 0])
    le_ax, ev_ax = fig.add_subplot(grid[0, 1]), fig.add_subplot(grid[1, 1], sharex=None)
    if arena is not None:
        for ent in arena["entities"]:
            for line in ent["lines"]:
                ax.plot([p["x"] for p in line["points"]], [p["y"] for p in line["points"]], color="0.6")
            for s in ent["spheres"]:
                ax.plot(s["pose"]["position"]["x"], s["pose"]["position"]["y"], "*", color="red", mec="k", ms=16,
                        label="source", zorder=5)
    for rid in sorted(paths):
        colour = ROBOT_COLOURS[(rid - 1) % len(ROBOT_COLOURS)]
        p = np.asarray(paths[rid], float)
        ax.plot(p[:, 0], p[:, 1], "-", color=colour, lw=1.5, label=f"robot {rid}")
        ent = next((e for e in scene.get(rid, {}).get("entities", []) if e["id"] == f"robot{rid}"), None)
        if ent is not None:
            for line in ent["lines"]:
                pts = line["points"]
                for a, b in zip(pts[::2], pts[1::2]):
                    ax.plot([a["x"], b["x"]], [a["y"], b["y"]], ":", color=colour, lw=1)
            spheres = ent["spheres"]
            ax.plot(spheres[0]["pose"]["position"]["x"], spheres[0]["pose"]["position"]["y"], "o", color=colour, ms=9)
            if len(spheres) > 1:
                ax.plot(spheres[1]["pose"]["position"]["x"], spheres[1]["pose"]["position"]["y"], "x", color=colour,
                        ms=8, mew=2)
        e = np.asarray([(t, le if le is not None else np.nan, ev) for t, le, ev in est.get(rid, [])], float)
        if len(e):
            le_ax.plot(e[:, 0], e[:, 1], color=colour, label=f"LE_{rid}")
            ev_ax.plot(e[:, 0], e[:, 2], color=colour, label=f"robot {rid}")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("the arena: paths, hand points (o), fused estimates (x), links (:)", fontsize=10)
    ax.legend(loc="best", fontsize=8)
    start = __import__("datetime").datetime.fromtimestamp(t0, __import__("datetime").timezone.utc)
    le_ax.set_yscale("log")
    le_ax.set_ylabel("LE_i(t) (m)")
    le_ax.set_title("/robot<i>/estimate.le")
    ev_ax.set_ylabel("broadcasts so far")
    ev_ax.set_title("/robot<i>/estimate.events")
    ev_ax.set_xlabel(f"s since {start:%Y-%m-%d %H:%M:%S} UTC")
    for a in (le_ax, ev_ax):
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle(f"{Path(merged).name}: one trial on one timeline")
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=100)
    plt.close(fig)
    return png
