"""``qbot report DIR``: the paper's table and figures from trial logs, real or simulated.

DIR holds one folder per trial (or the logs of a single trial directly), each with one MCAP
log per robot (``robot<ID>*.mcap``). For each log the communication frequency fre_i (36)
and the final localisation error LE_i (37) come from its ``/summary`` record (written when
the robot stopped) or, for a log cut short, from its last ``/estimate`` record; the true
source position is the scenario's (in the log's metadata). The table gives, per robot, the
mean (standard deviation) over the trials, with the same JSON schema as ``qbot sim
--json``; ``--plot`` draws the trajectories over the field and LE_i(t) like Figures 3-6.
"""

from __future__ import annotations

import json
import math
import re
from collections import defaultdict
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from qbot_runtime.errors import ConfigError
from qbot_runtime.logs.log_reader import open_log
from qbot_runtime.logs.team import TOLERANCE, clock_check, is_merged
from qbot_runtime.algorithm.metrics import format_table, summarise


def read_robot_log(path: Path) -> dict:
    from qbot_runtime.tools.replay import load_from_log

    lf = open_log(path)
    if is_merged(lf):
        return None  # a team log of qbot log merge: its robots' own logs are beside it
    if "station" in lf.metadata:
        return None  # the station's log (qbot station): what it sent and heard, no robot's run
    sc, rid, _seq = load_from_log(lf)
    src = np.asarray(sc.source, float)
    summary = None
    t_est, fused, t_state, hand = [], [], [], []
    last_est = None
    wanted = [c for c in ("/summary", "/estimate", "/state") if c in lf.channels]
    for channel, t, msg in (lf.messages(wanted) if wanted else ()):
        if channel == "/summary":
            summary = msg
        elif channel == "/estimate":
            last_est = msg
            if msg.get("fused") is not None and None not in msg["fused"]:
                t_est.append(t)
                fused.append(msg["fused"])
        else:
            t_state.append(t)
            hand.append(msg["hand"])
    if summary is not None and summary.get("samples"):
        fre = float(summary["fre"])
        le = summary.get("le")
    elif last_est is not None and last_est.get("samples"):
        fre = 100.0 * last_est["events"] / last_est["samples"]
        le = None
    else:
        raise ConfigError("no /summary or /estimate records: nothing to report", source=str(path))
    if le is None and fused:
        le = float(np.hypot(*(np.asarray(fused[-1]) - src)))
    return {"robot": rid, "scenario": sc, "fre": fre, "le": float(le) if le is not None else math.nan,
            "t_est": np.asarray(t_est), "fused": np.asarray(fused).reshape(-1, 2),
            "t_state": np.asarray(t_state), "hand": np.asarray(hand).reshape(-1, 2), "complete": lf.complete,
            "log": lf}


def find_trials(root: Path) -> dict[str, list[Path]]:
    if not root.is_dir():
        raise ConfigError("not a folder", source=str(root))
    trials: dict[str, list[Path]] = defaultdict(list)
    for p in sorted(root.rglob("*.mcap")):
        trials[str(p.parent.relative_to(root)) or "."].append(p)
    if not trials:
        raise ConfigError("no .mcap logs in this folder", source=str(root))
    return dict(trials)


def _trial_result(name: str, logs: list[dict]):
    """A RunResult-like view of one trial for the plots (robots resampled on one time grid)."""
    logs = sorted(logs, key=lambda r: r["robot"])
    starts = [r["t_state"][0] for r in logs if len(r["t_state"])]
    ends = [r["t_state"][-1] for r in logs if len(r["t_state"])]
    if len(starts) != len(logs):
        return None
    t0, t1 = max(starts), min(ends)
    if t1 <= t0:
        return None
    grid = np.linspace(t0, t1, 200)
    src = np.asarray(logs[0]["scenario"].source, float)

    def interp(t, v):
        return np.stack([np.interp(grid, t, v[:, 0]), np.interp(grid, t, v[:, 1])], axis=1)

    hand = np.stack([interp(r["t_state"], r["hand"]) for r in logs])
    fused = np.stack([interp(r["t_est"], r["fused"]) if len(r["t_est"]) else np.full((len(grid), 2), np.nan)
                      for r in logs])
    return SimpleNamespace(ids=[r["robot"] for r in logs], seed=name, kind="trial", t=grid - t0, hand=hand, fused=fused,
                           le_t=np.linalg.norm(fused - src, axis=2))


def _table(per_trial: dict[str, list[dict]]):
    """(ids, rows) of the per-robot mean (std) over the trials of one scenario."""
    ids = sorted({r["robot"] for logs in per_trial.values() for r in logs})
    fre = np.full((len(per_trial), len(ids)), np.nan)
    le = np.full_like(fre, np.nan)
    for i, logs in enumerate(per_trial.values()):
        for r in logs:
            fre[i, ids.index(r["robot"])] = r["fre"]
            le[i, ids.index(r["robot"])] = r["le"]
    return ids, summarise(ids, fre, le)


def _flat(sc) -> dict:
    """The scenario as {dotted key: value}, without sim.seed (trials of one experiment differ in it)."""
    import dataclasses

    out = {}

    def walk(prefix, v):
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            for f in dataclasses.fields(v):
                walk(f"{prefix}{f.name}.", getattr(v, f.name))
        else:
            out[prefix[:-1]] = json.dumps(v, default=str, sort_keys=True)

    walk("", sc)
    out.pop("sim.seed", None)
    return out


def _by_scenario(per_trial: dict[str, list[dict]]) -> dict[str, dict[str, list[dict]]]:
    """The trials grouped by the scenario their logs hold (first seen first), seeds aside.

    Scenarios of one name that differ in a setting are separate groups, labelled with the
    settings that tell them apart; a trial whose robots ran different scenarios is split.
    """
    groups: dict[tuple, dict[str, list[dict]]] = {}
    flats: dict[tuple, dict] = {}
    for name, logs in per_trial.items():
        for r in logs:
            flat = _flat(r["scenario"])
            key = (r["scenario"].name, tuple(sorted(flat.items())))
            flats.setdefault(key, flat)
            groups.setdefault(key, {}).setdefault(name, []).append(r)
    labelled: dict[str, dict[str, list[dict]]] = {}
    for key, group in groups.items():
        same_name = [k for k in groups if k[0] == key[0]]
        label = key[0]
        if len(same_name) > 1:
            differ = sorted(k for k in flats[key] if any(flats[o].get(k) != flats[key][k] for o in same_name))
            shown = [f"{k}={json.loads(flats[key][k])}" for k in differ if k != "robots"][:4]
            if "robots" in differ:
                shown.append("robots differ")
            label = f"{key[0]} [{', '.join(shown)}]"
        labelled[label] = group
    return labelled


def _folder(index: int, label: str) -> str:
    """A plot folder per scenario: its number first (labels may clean to the same text)."""
    return f"{index}_" + (re.sub(r"[^A-Za-z0-9_.=-]+", "_", label).strip("._") or "scenario")


def _clock_summary(clocks: dict) -> str:
    """One line for the trials' clocks, and a warning per trial whose robots disagree."""
    measured = {n: c for n, c in clocks.items() if len(c.offsets) > 1}
    if not measured:
        return "clocks: not checked (no radio traffic matched between robots' logs)"
    worst = max((abs(o), n, k, c.bounds[k]) for n, c in measured.items() for k, o in c.offsets.items())
    lines = [f"clocks (from the radio traffic, {len(measured)} of {len(clocks)} trial(s) measured): largest offset "
             f"{1e3 * worst[0]:.1f} ms (+-{1e3 * worst[3]:.1f}), robot {worst[2]}"
             + ("" if worst[1] == "." else f" in {worst[1]}") + f"; tolerance {1e3 * TOLERANCE:.0f} ms"]
    bad = [n for n, c in measured.items() if c.beyond_tolerance()]
    lines[0] += (f": {len(bad)} trial(s) beyond it, whose robots the plots do not lay on one timeline" if bad
                 else ": the plots lay each trial's robots on one timeline")
    for n in bad:
        lines.append(f"  WARNING: trial {n}: {measured[n].describe()}")
    return "\n".join(lines)


def report(root: Path, json_path: Path | None = None, plot_dir: Path | None = None) -> int:
    """Print the table of every scenario found under ``root``; JSON and plots on request.

    Trials of different scenarios (any setting but the seed) are never averaged together:
    each gets its own table (and, with several, its own plot folder ``plot_dir/<n>_<label>``
    and entry in the JSON's ``scenarios`` list; with one, the JSON has ``qbot sim --json``'s
    schema).
    """
    trials = find_trials(root)
    per_trial = {name: [r for r in (read_robot_log(p) for p in paths) if r is not None]
                 for name, paths in trials.items()}
    per_trial = {name: logs for name, logs in per_trial.items() if logs}
    if not per_trial:
        raise ConfigError("only merged team logs here, no robot logs", source=str(root))
    groups = _by_scenario(per_trial)
    cut = sum(not r["complete"] for logs in per_trial.values() for r in logs)
    print(f"{root}: {len(per_trial)} trial(s), {len(groups)} scenario(s)"
          + (f"; {cut} log(s) were cut short (read up to their last complete chunk)" if cut else ""))
    docs = []
    for scenario_name, group in groups.items():
        sc = next(iter(group.values()))[0]["scenario"]
        ids, rows = _table(group)
        print(f"\nscenario {scenario_name}: {len(group)} trial(s), robots {ids}")
        print(format_table(rows, sc.paper_table, sc.paper_table_name))
        clocks = {name: clock_check({r["robot"]: r["log"] for r in logs}) for name, logs in group.items()}
        print(_clock_summary(clocks))
        docs.append({"run_count": len(group), "seed": None,
                     "robots": [{"id": r.id, "fre_mean": r.fre_mean, "fre_std": r.fre_std,
                                 "le_mean": r.le_mean, "le_std": r.le_std} for r in rows],
                     "wall_s": None, "scenario": scenario_name, "trials": list(group),
                     "clocks": {name: c.as_dict() for name, c in clocks.items()}})
        if plot_dir is not None:
            from qbot_runtime.tools.plots import plot_runs

            results = [r for r in (_trial_result(n, logs) for n, logs in group.items()) if r is not None]
            if results:
                out = plot_dir if len(groups) == 1 else plot_dir / _folder(len(docs), scenario_name)
                out.mkdir(parents=True, exist_ok=True)
                for p in plot_runs(sc, results, out):
                    print(f"wrote {p}")
    if json_path is not None:
        doc = docs[0] if len(docs) == 1 else {"scenarios": docs}
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {json_path}")
    return 0
