"""The paper's performance table: fre_i (36) and LE_i (37), mean (standard deviation), and
the tail the paper does not print: the median, the 90th percentile and the worst run of LE_i.

The standard deviation is the sample one (ddof = 1) over the runs, 0 for a single run.
Percentiles are numpy's default (linear between the order statistics).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RobotSummary:
    id: int
    fre_mean: float
    fre_std: float
    le_mean: float
    le_std: float
    le_median: float = float("nan")
    le_p90: float = float("nan")
    le_max: float = float("nan")
    fre_median: float = float("nan")
    fre_max: float = float("nan")


def summarise(ids, fre_runs, le_runs) -> list[RobotSummary]:
    """``fre_runs`` and ``le_runs`` are (runs, robots) arrays; one summary per robot."""
    fre = np.atleast_2d(np.asarray(fre_runs, float))
    le = np.atleast_2d(np.asarray(le_runs, float))
    ddof = 1 if fre.shape[0] > 1 else 0
    return [RobotSummary(int(i), float(fre[:, k].mean()), float(fre[:, k].std(ddof=ddof)),
                         float(le[:, k].mean()), float(le[:, k].std(ddof=ddof)),
                         float(np.median(le[:, k])), float(np.percentile(le[:, k], 90)), float(le[:, k].max()),
                         float(np.median(fre[:, k])), float(fre[:, k].max()))
            for k, i in enumerate(ids)]


def interval_stats(times_per_run) -> dict:
    """The distribution of the times between a robot's events, pooled over runs: ``times_per_run``
    holds one array of event times (s) per run. min, 10th percentile, median, 90th percentile,
    max (s), the coefficient of variation (std / mean: 0 for periodic broadcasting), and the
    number of intervals. Empty (``count`` 0) when no run had two events."""
    gaps = [np.diff(np.asarray(t, float)) for t in times_per_run if len(t) > 1]
    gaps = np.concatenate(gaps) if gaps else np.zeros(0)
    if not len(gaps):
        return {"count": 0}
    mean = float(gaps.mean())
    return {"count": int(len(gaps)), "min": float(gaps.min()), "p10": float(np.percentile(gaps, 10)),
            "median": float(np.median(gaps)), "p90": float(np.percentile(gaps, 90)), "max": float(gaps.max()),
            "cv": float(gaps.std() / mean) if mean > 0 else 0.0}


def format_table(rows: list[RobotSummary], paper=None, paper_name: str = "") -> str:
    """The table as the paper prints it, the median and worst run of LE_i beside it (several
    runs), and the paper's values if given."""
    paper = {p.id: p for p in (paper or [])}
    tail = any(r.le_max == r.le_max and r.le_max != r.le_median for r in rows)  # several runs: show the tail
    head = f"{'Robot':<8}{'fre_i (%)':<16}{'LE_i (m)':<16}" + (f"{'LE median':<11}{'LE worst':<10}" if tail else "")
    if paper:
        head += f"{'paper fre_i':<16}{'paper LE_i':<16}{('(' + paper_name + ')') if paper_name else ''}"
    lines = [head.rstrip()]
    for r in rows:
        line = f"Robot {r.id:<2}{r.fre_mean:6.2f} ({r.fre_std:.2f})    {r.le_mean:6.2f} ({r.le_std:.2f})    "
        if tail:
            line += f"{r.le_median:6.2f}     {r.le_max:6.2f}    "
        p = paper.get(r.id)
        if p is not None:
            line += f"{p.fre_mean:6.2f} ({p.fre_std:.2f})    {p.le_mean:6.2f} ({p.le_std:.2f})"
        lines.append(line.rstrip())
    return "\n".join(lines)
