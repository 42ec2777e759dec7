"""The paper's performance table: fre_i (36) and LE_i (37), mean (standard deviation).

The standard deviation is the sample one (ddof = 1) over the runs, 0 for a single run.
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


def summarise(ids, fre_runs, le_runs) -> list[RobotSummary]:
    """``fre_runs`` and ``le_runs`` are (runs, robots) arrays; one summary per robot."""
    fre = np.atleast_2d(np.asarray(fre_runs, float))
    le = np.atleast_2d(np.asarray(le_runs, float))
    ddof = 1 if fre.shape[0] > 1 else 0
    return [RobotSummary(int(i), float(fre[:, k].mean()), float(fre[:, k].std(ddof=ddof)),
                         float(le[:, k].mean()), float(le[:, k].std(ddof=ddof)))
            for k, i in enumerate(ids)]


def format_table(rows: list[RobotSummary], paper=None, paper_name: str = "") -> str:
    """The table as the paper prints it, with the paper's values beside ours if given."""
    paper = {p.id: p for p in (paper or [])}
    head = f"{'Robot':<8}{'fre_i (%)':<16}{'LE_i (m)':<16}"
    if paper:
        head += f"{'paper fre_i':<16}{'paper LE_i':<16}{('(' + paper_name + ')') if paper_name else ''}"
    lines = [head.rstrip()]
    for r in rows:
        line = f"Robot {r.id:<2}{r.fre_mean:6.2f} ({r.fre_std:.2f})    {r.le_mean:6.2f} ({r.le_std:.2f})    "
        p = paper.get(r.id)
        if p is not None:
            line += f"{p.fre_mean:6.2f} ({p.fre_std:.2f})    {p.le_mean:6.2f} ({p.le_std:.2f})"
        lines.append(line.rstrip())
    return "\n".join(lines)
