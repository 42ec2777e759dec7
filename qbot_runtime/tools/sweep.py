"""Parameter sweeps: a grid of scenario overrides, each run ``runs`` times, on many cores.

``qbot sweep CONFIG --grid key=v1,v2,... [--grid ...] --runs N [--seed S] [--jobs J]
[--scheduler ADDRESS] [--out DIR]`` runs every combination of the cartesian product of the
``--grid`` values (each applied as a ``--set key=value`` override, so unknown keys and bad
values are a :class:`~qbot_runtime.errors.ConfigError` before anything runs) with seeds
``S .. S+N-1`` (default ``sim.seed`` of each combination), and prints one row per
combination: fre_i (36) and LE_i (37), mean (std) over the runs, per robot.

Executors
---------
- ``jobs == 1``: in this process, one run after the other.
- local (default): a :class:`concurrent.futures.ProcessPoolExecutor` of ``jobs`` processes
  (default ``min(pending runs, CPUs)``), started with ``spawn`` so no thread or lock of this
  process is inherited.
- Dask: when ``scheduler`` names a ``dask.distributed`` scheduler (``tcp://host:8786``, or
  a ``distributed.Client``), every run is a task submitted to it; the workers need
  qbot-runtime installed (``pip install qbot-runtime[cluster]``). The client connects with
  a 30 s timeout.

Each run is ``run_once(scenario, seed)`` of the in-process simulator, deterministic for a
scenario and a seed, so the numbers are identical whichever executor ran them.

Results file
------------
With ``out_dir`` given, every finished run is appended at once (written, flushed and
fsynced) to ``out_dir/results.jsonl``, one JSON object per line::

    {"label": "particle_filter.particles=500 trigger.floor=1", "combo": {key: value text},
     "seed": 3, "scenario": "<sha256 of the resolved scenario, 16 hex>",
     "ids": [1, 2, 3], "fre": [...], "le": [...], "events": [...], "samples": [...],
     "wall_s": 1.9}

A run is keyed by ``(label, seed)``. A sweep started again with the same ``out_dir`` skips
every run already there, so an interrupted sweep (Ctrl-C, a killed job) loses only the runs
that were in flight. A line cut short by a kill is ignored when read back. A record whose
key matches but whose scenario digest differs (the config file changed) is a ConfigError:
use another folder. Records of combinations not in the current grid are left alone.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

from qbot_runtime.config.scenario import Scenario, load_scenario
from qbot_runtime.config.limits import check_memory
from qbot_runtime.tools.jobs import one_thread_per_job, pool_map
from qbot_runtime.errors import ConfigError
from qbot_runtime.algorithm.metrics import RobotSummary, summarise
from qbot_runtime.config.schema import to_data

RESULTS_FILE = "results.jsonl"

#: the connection timeout to a Dask scheduler, s
SCHEDULER_TIMEOUT = 30.0

Progress = Callable[[int, int, dict], None]


@dataclass
class SweepRow:
    """The summary of one combination of the grid over its runs."""

    label: str
    combo: dict[str, str]
    seeds: list[int]
    robots: list[RobotSummary]
    run_wall_s: float = math.nan  #: the mean wall time of one of its runs in its worker, s

    @property
    def runs(self) -> int:
        return len(self.seeds)


# -- the grid --------------------------------------------------------------------------
def split_values(text: str) -> list[str]:
    """Split ``v1,v2,...`` on the commas outside brackets, so ``[1,2],[3,4]`` is two values."""
    out, depth, cur = [], 0, []
    for ch in text:
        if ch in "[{(":
            depth += 1
        elif ch in "]})":
            depth = max(0, depth - 1)
        if ch == "," and depth == 0:
            out.append("".join(cur).strip())
            cur = []
        else:
            cur.append(ch)
    out.append("".join(cur).strip())
    return out


def parse_grid(specs: Iterable[str]) -> dict[str, list[str]]:
    """``["key=v1,v2", ...]`` (the ``--grid`` arguments) -> ``{key: [v1, v2]}``, in order."""
    grid: dict[str, list[str]] = {}
    for spec in specs:
        if "=" not in spec:
            raise ConfigError(f"expects dotted.key=v1,v2,..., got {spec!r}", source="--grid")
        name, _, values = spec.partition("=")
        name = name.strip()
        vals = split_values(values)
        if not name or any(v == "" for v in vals):
            raise ConfigError(f"expects dotted.key=v1,v2,... with no empty value, got {spec!r}",
                              source="--grid", key=name or None)
        if name in grid:
            raise ConfigError("given twice", source="--grid", key=name)
        grid[name] = vals
    return grid


def _value_text(v: Any) -> str:
    """A grid value as the YAML text of an override (strings are taken as they are)."""
    if isinstance(v, str):
        return v
    if isinstance(v, bool) or v is None or isinstance(v, (int, float, list, tuple, dict)):
        return json.dumps(v)
    raise ConfigError(f"grid values must be YAML scalars or lists, got {v!r}", source="--grid")


def combinations(grid: dict[str, list]) -> list[dict[str, str]]:
    """The cartesian product of the grid, first key slowest, as ``{key: value text}``."""
    if not isinstance(grid, dict):
        raise ConfigError(f"must map keys to lists of values, got {grid!r}", source="--grid")
    keys = list(grid)
    values = []
    for k in keys:
        vs = grid[k]
        if isinstance(vs, (str, bytes)) or not isinstance(vs, (list, tuple)) or not vs:
            raise ConfigError(f"needs a non-empty list of values, got {vs!r}", source="--grid", key=k)
        values.append([_value_text(v) for v in vs])
    return [dict(zip(keys, combo)) for combo in itertools.product(*values)]


def combo_label(combo: dict[str, str]) -> str:
    return " ".join(f"{k}={v}" for k, v in combo.items()) or "(base)"


def scenario_digest(sc: Scenario) -> str:
    """16 hex digits of the sha256 of the fully resolved scenario."""
    text = json.dumps(to_data(sc), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class _Task:
    label: str
    combo: dict
    seed: int
    scenario: Scenario
    digest: str


def plan_sweep(config_path, grid: dict[str, list], runs: int, seed: int | None = None,
               overrides: Iterable[str] = ()) -> tuple[list[tuple[str, dict, list[int]]], list[_Task]]:
    """Validate every combination and list its runs: ``([(label, combo, seeds)], tasks)``.

    Raises ConfigError (naming the file, the key and the reason) for a bad key or value in
    any combination, before anything runs.
    """
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise ConfigError(f"must be an integer >= 1, got {runs!r}", source="--runs")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise ConfigError(f"must be an integer, got {seed!r}", source="--seed")
    from qbot_runtime.registry import resolve

    runnable = resolve("sim.choose_simulator")
    overrides = list(overrides)
    combos, tasks = [], []
    for combo in combinations(grid):
        sc = load_scenario(config_path, overrides + [f"{k}={v}" for k, v in combo.items()])
        seed0 = sc.sim.seed if seed is None else seed
        seeds = [seed0 + k for k in range(runs)]
        label, digest = combo_label(combo), scenario_digest(sc)
        if any(label == c[0] for c in combos):
            raise ConfigError(f"combination {label!r} appears twice", source="--grid")
        try:
            runnable(sc, None)  # what a worker would refuse, now
        except ConfigError as exc:
            raise ConfigError(exc.reason, source=f"{config_path} [{label}]", key=exc.key) from None
        combos.append((label, combo, seeds))
        tasks += [_Task(label, combo, s, sc, digest) for s in seeds]
    return combos, tasks


# -- the results file ------------------------------------------------------------------
def load_results(out_dir) -> dict[tuple[str, int], dict]:
    """Every complete record of ``out_dir/results.jsonl`` keyed by ``(label, seed)``."""
    path = Path(out_dir) / RESULTS_FILE
    done: dict[tuple[str, int], dict] = {}
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return done
    except OSError as exc:
        raise ConfigError(f"cannot read ({exc.strerror})", source=str(path)) from None
    for line in data.split(b"\n"):
        try:
            rec = json.loads(line)
        except ValueError:  # also bad UTF-8: a line cut short by a kill, or not ours
            continue
        if _is_record(rec):
            done[(rec["label"], rec["seed"])] = rec
    return done


def _is_record(rec) -> bool:
    """A complete run record: label, int seed, and equally long lists of ids and numbers."""
    if not isinstance(rec, dict) or not isinstance(rec.get("label"), str):
        return False
    seed = rec.get("seed")
    if isinstance(seed, bool) or not isinstance(seed, int) or not isinstance(rec.get("scenario"), str):
        return False
    ids, fre, le = rec.get("ids"), rec.get("fre"), rec.get("le")
    if not (isinstance(ids, list) and isinstance(fre, list) and isinstance(le, list)):
        return False
    if not ids or not len(ids) == len(fre) == len(le):
        return False
    return (all(isinstance(i, int) and not isinstance(i, bool) for i in ids)
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in fre + le))


class _ResultsFile:
    """Appends one JSON line per finished run and makes it durable at once."""

    def __init__(self, out_dir):
        self.path = Path(out_dir) / RESULTS_FILE
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "a+b")
            self._f.seek(0, os.SEEK_END)
            if self._f.tell() > 0:  # a previous sweep killed mid-line: start a fresh line
                self._f.seek(-1, os.SEEK_END)
                last = self._f.read(1)
                self._f.seek(0, os.SEEK_END)
                if last != b"\n":
                    self._f.write(b"\n")
        except OSError as exc:
            raise ConfigError(f"cannot open the results file ({exc.strerror})", source=str(self.path)) from None

    def append(self, rec: dict) -> None:
        try:
            self._f.write((json.dumps(rec) + "\n").encode())
            self._f.flush()
            os.fsync(self._f.fileno())
        except OSError as exc:
            raise ConfigError(f"cannot write the results file ({exc.strerror})", source=str(self.path)) from None

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


# -- running ---------------------------------------------------------------------------
def _run_task(scenario: Scenario, seed: int) -> dict:
    """One seeded run, reduced to the numbers a sweep keeps (top level: picklable)."""
    from qbot_runtime.registry import resolve

    r = resolve("sim.run_once")(scenario, seed)
    return {"ids": [int(i) for i in r.ids], "fre": [float(v) for v in r.fre],
            "le": [float(v) for v in r.le], "events": [int(v) for v in r.events],
            "samples": [int(v) for v in r.samples], "wall_s": float(r.wall_s)}


def _run_task_one_thread(scenario: Scenario, seed: int) -> dict:
    """_run_task on a cluster worker: the worker's threads run tasks side by side, so each
    simulation keeps to one thread (the batch world would otherwise use every core); the
    default is set for the worker thread running the task only."""
    one_thread_per_job()
    return _run_task(scenario, seed)


def _inline(tasks: list[_Task]) -> Iterator[tuple[_Task, dict]]:
    for t in tasks:
        yield t, _run_task(t.scenario, t.seed)


def _local_pool(tasks: list[_Task], jobs: int) -> Iterator[tuple[_Task, dict]]:
    return pool_map(_run_task, tasks, jobs, args=lambda t: (t.scenario, t.seed))


def _dask(tasks: list[_Task], scheduler, info: dict | None = None) -> Iterator[tuple[_Task, dict]]:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise ConfigError("a Dask scheduler was given but dask.distributed is not installed "
                          "(pip install qbot-runtime[cluster])", source="--scheduler") from None
    own = isinstance(scheduler, str)
    if own:
        try:
            client = Client(scheduler, timeout=SCHEDULER_TIMEOUT, set_as_default=False)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ConfigError(f"cannot connect to {scheduler!r} ({exc})", source="--scheduler") from None
    else:
        client = scheduler
    if info is not None:
        info["workers"] = sum(client.nthreads().values())  # a task per worker thread at a time
    futures = []
    try:
        by_key = {}
        for t in tasks:
            fut = client.submit(_run_task_one_thread, t.scenario, t.seed, pure=False)
            by_key[fut.key] = t
            futures.append(fut)
        for fut in as_completed(futures, loop=client.loop):
            yield by_key[fut.key], fut.result()
    finally:
        client.cancel([f for f in futures if not f.done()])
        if own:
            client.close()


def run_sweep(config_path, grid: dict[str, list], runs: int, seed: int | None = None,
              jobs: int | None = None, scheduler=None, out_dir=None,
              progress: bool | Progress | None = None, overrides: Iterable[str] = (),
              stats: dict | None = None) -> list[SweepRow]:
    """Run every combination of ``grid`` ``runs`` times; one :class:`SweepRow` each.

    Parameters
    ----------
    config_path
        the base scenario YAML.
    grid
        ``{dotted key: [values]}``; values are YAML text (as ``--set``) or plain Python
        scalars/lists. :func:`parse_grid` builds it from ``--grid`` arguments.
    runs, seed
        seeds ``seed .. seed + runs - 1`` for every combination (default each
        combination's ``sim.seed``).
    jobs
        local worker processes (default ``min(pending runs, CPUs)``; 1 = in this process).
        Ignored when ``scheduler`` is given.
    scheduler
        a Dask scheduler address (``tcp://host:port``) or a ``distributed.Client``.
    out_dir
        folder of ``results.jsonl``: finished runs are appended at once and skipped when
        the sweep is started again.
    progress
        True for a tqdm bar on stderr, or a callable ``(done, total, record)`` called after
        each run finished by this call.
    overrides
        ``key=value`` assignments applied to every combination before the grid's.
    stats
        a dict this call fills with what the sweep cost: ``runs`` (all), ``ran`` (by this
        call; the rest came from ``results.jsonl``), ``wall_s`` (of this call's runs),
        ``runs_per_hour`` (ran / wall_s x 3600; None when nothing ran), ``cost_per_run_s``
        (the mean wall time of one run in its worker), ``workers`` (processes, or a
        scheduler's worker threads), and ``sim_s`` and ``sizes`` of the runs that ran (for
        :func:`predict_from_bench`).

    Returns
    -------
    list of SweepRow
        in grid order (first key slowest), each over its seeds in order.

    Raises
    ------
    ConfigError
        a bad grid key or value, runs, seed or jobs, an unusable results file or
        scheduler, before any run starts.
    """
    if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
        raise ConfigError(f"must be an integer >= 1, got {jobs!r}", source="--jobs")
    combos, tasks = plan_sweep(config_path, grid, runs, seed, overrides)
    if scheduler is None:  # the local pool: every combination's filters must fit here
        workers = jobs or min(len(tasks), os.cpu_count() or 1)
        for t in {t.label: t for t in tasks}.values():
            check_memory(t.scenario, len(t.scenario.robots), min(workers, len(tasks)), source=str(config_path),
                         team_arrays=True)
    done: dict[tuple[str, int], dict] = {}
    sink = None
    if out_dir is not None:
        wanted = {(t.label, t.seed): t for t in tasks}
        for key, rec in load_results(out_dir).items():
            t = wanted.get(key)
            if t is None:
                continue
            if rec.get("scenario") != t.digest:
                raise ConfigError(f"holds run {key[0]!r} seed {key[1]} of a different scenario "
                                  "(the config changed); use another --out folder",
                                  source=str(Path(out_dir) / RESULTS_FILE))
            done[key] = rec
        sink = _ResultsFile(out_dir)
    pending = [t for t in tasks if (t.label, t.seed) not in done]
    total = len(tasks)
    bar = None
    if progress is True:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=total - len(pending), unit="run", desc="sweep")
    stream = None
    info: dict = {"workers": 0}
    t_start = time.perf_counter()
    try:
        if pending:
            if scheduler is not None:
                stream = _dask(pending, scheduler, info)
            else:
                workers = jobs or min(len(pending), os.cpu_count() or 1)
                info["workers"] = workers
                stream = _inline(pending) if workers <= 1 else _local_pool(pending, workers)
            for t, res in stream:
                rec = {"label": t.label, "combo": t.combo, "seed": t.seed, "scenario": t.digest, **res}
                if sink is not None:
                    sink.append(rec)
                done[(t.label, t.seed)] = rec
                if bar is not None:
                    bar.update(1)
                elif callable(progress):
                    progress(len(done), total, rec)
    finally:
        if stream is not None:
            stream.close()  # stops the executor now, also on Ctrl-C
        if bar is not None:
            bar.close()
        if sink is not None:
            sink.close()
    if stats is not None:
        wall = time.perf_counter() - t_start
        ran = [done[(t.label, t.seed)] for t in pending]
        stats.update({"runs": total, "ran": len(ran), "wall_s": wall, "workers": info["workers"],
                      "runs_per_hour": 3600.0 * len(ran) / wall if ran and wall > 0 else None,
                      "cost_per_run_s": sum(r["wall_s"] for r in ran) / len(ran) if ran else None,
                      # what the runs were, for a prediction from the bench (predict_from_bench)
                      "sim_s": [t.scenario.sim.duration for t in pending],
                      "sizes": sorted({(len(t.scenario.robots), t.scenario.particle_filter.particles)
                                       for t in pending})})
    return [_row(label, combo, seeds, done) for label, combo, seeds in combos]


def _row(label: str, combo: dict, seeds: list[int], done: dict) -> SweepRow:
    recs = [done[(label, s)] for s in seeds]
    ids = recs[0]["ids"]
    walls = [r["wall_s"] for r in recs if "wall_s" in r]
    return SweepRow(label, dict(combo), list(seeds),
                    summarise(ids, [r["fre"] for r in recs], [r["le"] for r in recs]),
                    sum(walls) / len(walls) if walls else math.nan)


# -- reporting -------------------------------------------------------------------------
def _cell(mean: float, std: float) -> str:
    if not math.isfinite(mean):
        return "nan"
    return f"{mean:.2f} ({std:.2f})"


def format_sweep(rows: list[SweepRow]) -> str:
    """One line per combination: the grid values, its runs and their mean wall time each (s/run),
    then fre_i (%) and LE_i (m) per robot."""
    if not rows:
        return "(no combinations)"
    keys = list(rows[0].combo)
    ids = [r.id for r in rows[0].robots]
    head = [*keys, "runs", "s/run"]
    for i in ids:
        head += [f"fre_{i} (%)", f"LE_{i} (m)"]
    body = []
    for row in rows:
        cells = [row.combo.get(k, "") for k in keys] + [str(row.runs), f"{row.run_wall_s:.2f}"]
        by_id = {r.id: r for r in row.robots}
        for i in ids:
            r = by_id.get(i)
            cells += ["-", "-"] if r is None else [_cell(r.fre_mean, r.fre_std), _cell(r.le_mean, r.le_std)]
        body.append(cells)
    widths = [max(len(h), *(len(b[c]) for b in body)) for c, h in enumerate(head)]
    fmt = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip()  # noqa: E731
    return "\n".join([fmt(head)] + [fmt(b) for b in body])


def format_cost(stats: dict, workers: str = "") -> str:
    """The sweep's cost in one line (``stats`` of :func:`run_sweep`)."""
    if not stats.get("ran"):
        return f"sweep: all {stats.get('runs', 0)} runs were in the results file; nothing ran"
    return (f"sweep: {stats['ran']} runs in {stats['wall_s']:.1f} s{(' (' + workers + ')') if workers else ''}: "
            f"{stats['runs_per_hour']:.0f} runs per hour, {stats['cost_per_run_s']:.2f} s of a worker per run"
            + (f" ({stats['runs'] - stats['ran']} more from the results file)" if stats['runs'] > stats['ran'] else ""))


def predict_from_bench(stats: dict, bench_doc: dict) -> str:
    """One line: the wall time ``qbot bench``'s sweep throughput predicted for the runs of
    ``stats`` (:func:`run_sweep`'s) on its workers, and what they took."""
    from qbot_runtime.tools.bench import predict_sweep_s

    if not stats.get("ran"):
        return "prediction: nothing ran"
    sims = stats["sim_s"]
    want = predict_sweep_s(bench_doc, len(sims), sum(sims) / len(sims), stats["workers"])
    if want is None:
        return "prediction: the bench file has no sweep measurement (qbot bench --json, this version)"
    line = (f"prediction from the bench: {want:.1f} s for {len(sims)} runs on {stats['workers']} workers; "
            f"took {stats['wall_s']:.1f} s ({stats['wall_s'] / want:.2f}x the prediction)")
    if stats.get("sizes") != [(3, 10000)]:
        line += " [the bench measures 3 robots x N = 10 000; these runs are other sizes]"
    return line


def rows_to_data(rows: list[SweepRow]) -> list[dict]:
    """The rows as plain data for JSON."""
    return [{"label": r.label, "combo": r.combo, "seeds": r.seeds, "run_wall_s": r.run_wall_s,
             "robots": [{"id": s.id, "fre_mean": s.fre_mean, "fre_std": s.fre_std,
                         "le_mean": s.le_mean, "le_std": s.le_std} for s in r.robots]}
            for r in rows]
