"""Benchmarks: particle filter, one robot's step, the paper baseline and the in-process SIL.

Run it as ``qbot bench [--json PATH] [--quick] [--plot DIR]`` or as plain Python,
``python -m qbot_runtime.tools.bench [--json PATH] [--quick] [--plot DIR] [--sizes NAME=VALUE ...]``
(``--sizes`` changes one size of the plan, see :func:`plan_from_options`). Benchmarks are
measurements, not tests: nothing here asserts a speed.

What is measured
----------------
``pf``        one :meth:`ParticleFilter.update` (eqs. (11)-(14), ESS-triggered resampling
              included when it happens) for each N of the plan (default 1 000, 10 000,
              100 000), fed the readings of a robot driving towards the source.
``step``      one :meth:`RobotCore.step` (estimation, particle filter, fusion (15), leader
              (32), trigger (16)-(17), control (35), torques (5)-(7)) of robot 1 of a
              3-robot case-1 team at N = 10 000, with a pose, wheel speeds and a reading
              every tick and a neighbour's state packet every 25th tick (about the paper's
              communication frequency).
``baseline``  :func:`paper_update`, the plain numpy transcription of (11)-(14) that
              resamples every step, at N = 10 000, timed call by call alternating with the
              project's update in the same process, so ``speedup_vs_baseline`` (baseline
              median / project median) compares the two under the same conditions.
``sil``       the lock-step simulator: simulated seconds per wall second (``rtf``) and
              microseconds per tick of ``World(scenario, seed).run()`` for the paper's
              case 1 (3 robots, N = 10 000, 1 ms step) and 10, 30, 100 robots at N = 1 000,
              and the same for ``sim_backend.batch.batch_world.BatchWorld`` when it is importable,
              on one thread (``batch_world_1core``: the "one core" of the targets) and on
              every core (``batch_world``, which keeps its helper threads only while they make
              the ticks faster: ``thread_note`` says what it chose), and on one thread for
              150, 250 and 300 robots (``scale``: is the cost still linear?). Construction is timed
              apart (``build_s``) and a short run of the same team warms every cache first.

Every timing is taken after a warm-up (numba's compiled kernels loaded, caches filled);
per-call times are reported as the median (``p50``) and 99th percentile (``p99``) in µs.

Peak memory
-----------
Each measurement runs in its own fresh Python process (``python -m qbot_runtime.tools.bench
--worker``, the spec as JSON on stdin, the result as one JSON line on stdout), and
reports ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` at its end: the peak resident set of
that process, in MiB. It includes the interpreter and the imported libraries, so the
report also gives ``rss_floor_mb``, the peak of a process that only imports them and
makes one 16-particle update (which loads numba's compiler).
Measurements run one after another, never in parallel, so they do not disturb each other.

JSON document
-------------
``pf_us_p50``, ``pf_us_p99``            {N: µs} (keys are strings, as JSON needs)
``step_us_p50``, ``step_us_p99``         µs
``step_stages``                          {stage: {p50_us, p99_us, mean_us}} of the step (STEP_STAGES)
``step_counter_*``                       the same with ``particle_filter.draws: counter``
``baseline_us_p50``, ``baseline_us_p99`` µs; ``baseline_pf_us_p50`` the project's update
                                         measured alongside it (``baseline_pf_counter_*``:
                                         with draws counter, alongside too;
                                         ``speedup_counter_vs_baseline``)
``speedup_vs_baseline``                  baseline median / project median, same process
``sil_rtf``                              {variant: {robot count: simulated s per wall s}}
``sil_us_per_tick``                      {backend: {robot count: µs}}
``sil_cases``                            one record per SIL measurement (backend, robots,
                                         particles, dt, sim_s, steps, wall_s, build_s, rtf,
                                         us_per_tick, us_per_robot_tick, peak_rss_mb, threads
                                         asked for, threads_used at the end, thread_note)
``sil_linearity``                        the one-thread batch world's ns per robot-particle
                                         per tick by team size (the largest team's N), and
                                         the largest team's over the smallest's
``sweep``                                case 1 (3 x 10 000, one thread) in as many processes
                                         as usable cores at once: processes, duration,
                                         rtf_each, sim_s_per_wall_s (their sum), what
                                         :func:`predict_sweep_s` and ``qbot sweep --bench``
                                         predict a sweep's wall time from
``peak_rss_mb``                          {measurement name: MiB}; ``rss_floor_mb``
``machine``                              cpu model, cores, python, numpy, numba, numba_used
``plan``                                 the sizes that were measured

Timeouts: a measurement process that has not answered after ``BenchPlan.timeout`` seconds
(default 900) is killed and reported as a :class:`BenchError`.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import platform
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from qbot_runtime.errors import ConfigError, QbotError

#: the number of ticks between two neighbour packets fed to the step benchmark
NEIGHBOUR_EVERY = 25


class BenchError(QbotError):
    """A benchmark process failed or did not answer in time."""


@dataclass(frozen=True)
class SilCase:
    """One SIL measurement: a team of ``robots`` at ``particles`` each, for ``duration`` s."""

    robots: int
    particles: int
    duration: float


@dataclass(frozen=True)
class BenchPlan:
    """Sizes of every measurement; :meth:`full` and :meth:`quick` are the two presets.

    ``pf_calls`` timed updates are made at N <= 20 000; above, the count shrinks as
    20 000 / N (at least ``min_calls``) so every size takes a similar time.
    """

    pf_particles: tuple[int, ...] = (1000, 10000, 100000)
    pf_calls: int = 5000
    step_particles: int = 10000
    step_calls: int = 5000
    baseline_particles: int = 10000
    baseline_calls: int = 2000
    warmup_calls: int = 200
    min_calls: int = 500
    sil: tuple[SilCase, ...] = (SilCase(3, 10000, 2.0), SilCase(10, 1000, 2.0),
                                SilCase(30, 1000, 1.0), SilCase(100, 1000, 1.0))
    #: larger teams for the batch world on one thread only (World would take hours): is the
    #: cost per tick still linear in robots x particles?
    scale: tuple[SilCase, ...] = (SilCase(150, 1000, 0.5), SilCase(250, 1000, 0.5), SilCase(300, 1000, 0.5))
    #: case 1 in every core's process at once, one thread each (as a sweep runs it), for the
    #: case's whole 20 s (the rate changes over a run): the throughput a sweep's prediction
    #: uses; 0 s: not measured
    sweep_duration: float = 20.0
    sil_warmup_steps: int = 10
    dt: float = 0.001
    seed: int = 0
    backends: tuple[str, ...] = ("world", "batch_world")
    timeout: float = 900.0

    @classmethod
    def full(cls) -> "BenchPlan":
        """The whole suite: a couple of minutes on a 2-core machine."""
        return cls()

    @classmethod
    def quick(cls) -> "BenchPlan":
        """The same measurements with fewer calls and shorter horizons (about 20 s)."""
        return cls(pf_calls=400, step_calls=400, baseline_calls=200, warmup_calls=30, min_calls=60,
                   sil=(SilCase(3, 10000, 0.2), SilCase(10, 1000, 0.1),
                        SilCase(30, 1000, 0.04), SilCase(100, 1000, 0.01)),
                   scale=(SilCase(300, 1000, 0.01),), sweep_duration=0.2, sil_warmup_steps=3)

    def calls_for(self, n: int) -> int:
        return max(self.min_calls, min(self.pf_calls, self.pf_calls * 20000 // max(n, 1)))

    def validate(self) -> None:
        """Raise ConfigError if a size is not usable."""
        ints = {"pf_calls": self.pf_calls, "step_particles": self.step_particles,
                "step_calls": self.step_calls, "baseline_particles": self.baseline_particles,
                "baseline_calls": self.baseline_calls, "min_calls": self.min_calls}
        for name, v in ints.items():
            if not (isinstance(v, int) and v >= 1):
                raise ConfigError(f"must be an integer >= 1, got {v!r}", source="bench", key=name)
        if self.warmup_calls < 0 or self.sil_warmup_steps < 0:
            raise ConfigError("warm-up counts must be >= 0", source="bench")
        if not self.pf_particles or any(not (isinstance(n, int) and n >= 1) for n in self.pf_particles):
            raise ConfigError(f"must be integers >= 1, got {self.pf_particles!r}", source="bench", key="pf_particles")
        if not (self.dt > 0 and math.isfinite(self.dt)):
            raise ConfigError(f"must be > 0, got {self.dt!r}", source="bench", key="dt")
        for c in self.sil + self.scale:
            if c.robots < 1 or c.particles < 1 or not c.duration >= self.dt:
                raise ConfigError(f"bad SIL case {c}: robots, particles >= 1 and duration >= dt",
                                  source="bench", key="sil")
        unknown = set(self.backends) - {"world", "batch_world"}
        if unknown:
            raise ConfigError(f"unknown backends {sorted(unknown)} (known: world, batch_world)",
                              source="bench", key="backends")
        from qbot_runtime.config.scenario import RADIO_ID_MAX, SIM_TEAM_MAX

        for name, cases, most in (("sil", self.sil, RADIO_ID_MAX if "world" in self.backends else SIM_TEAM_MAX),
                                  ("scale", self.scale, SIM_TEAM_MAX)):
            for c in cases:
                if c.robots > most:
                    why = "World puts its robots on the air" if most == RADIO_ID_MAX else "the simulator's team limit"
                    raise ConfigError(f"SIL case of {c.robots} robots: at most {most} ({why})", source="bench",
                                      key=name)


# -- scenarios -------------------------------------------------------------------------
def bench_scenario(robots: int, particles: int, duration: float = 1.0, dt: float = 0.001,
                   draws: str = "generator"):
    """Case 1 of the paper (the config defaults are Tables 1 and 2) with ``robots`` robots.

    The team starts on a 1.5 m grid of ten robots a row from (3, 3), each robot's formation
    offset its place in the grid; the 3-robot team is ``config/paper_case1.yaml``'s. (On a
    1 m grid many pairs sit exactly 5 m apart, on the edge of the radio range, and their
    links flicker from tick to tick, which measures the flicker rather than the simulator.)
    Teams of more than 170 robots get an arena stretched north to hold the grid. Over 254
    robots the ids are over the radio's (a MAVLink system id is one byte): only the batch
    world runs such a team.
    """
    from qbot_runtime.config.scenario import Scenario, grid_team
    from qbot_runtime.config.schema import build

    l_shape = [(0, 0), (1, 0), (0, 1)]  # case 1's team
    team = [{"id": k + 1, "position": [3.0 + c, 3.0 + r], "velocity": [0.1, 0.1], "offset": [float(c), float(r)]}
            for k, (c, r) in enumerate(l_shape[:min(robots, 3)])]
    data = {"name": f"bench_{robots}x{particles}", "source": [15.0, 15.0], "robots": team,
            "sim": {"dt": dt, "duration": duration, "record_every": max(dt, 0.05)},
            "particle_filter": {"particles": particles, "draws": draws}}
    rows = math.ceil(robots / 10)
    if rows > 17:  # more than 170 robots: the arena grows north so the grid (the same density) fits
        data["arena"] = {"x_min": 0.0, "x_max": 30.0, "y_min": 0.0, "y_max": 3.0 + 1.5 * rows + 3.0}
    sc = build(Scenario, data, "", "bench")
    return sc if robots <= 3 else grid_team(sc, robots, spacing=1.5, cols=10)


def _drive(steps: int, dt: float, speed: float = 0.5, start=(3.0, 3.0), heading=math.pi / 4):
    """A body driving straight at ``speed`` m/s with a slow weave: (x, y, yaw, nu, omega) rows."""
    t = np.arange(steps) * dt
    omega = 0.3 * np.cos(2.0 * math.pi * 0.5 * t)
    yaw = heading + np.cumsum(omega) * dt
    x = start[0] + np.cumsum(speed * np.cos(yaw)) * dt
    y = start[1] + np.cumsum(speed * np.sin(yaw)) * dt
    return np.stack([x, y, yaw, np.full(steps, speed), omega], axis=1)


def _percentiles(ns: list[int]) -> tuple[float, float]:
    us = np.asarray(ns, float) / 1000.0
    return float(np.percentile(us, 50)), float(np.percentile(us, 99))


def _peak_rss_mb() -> float:
    import resource

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # Linux reports KiB, macOS bytes
    return peak / (1024.0 * 1024.0) if sys.platform == "darwin" else peak / 1024.0


# -- the measurements (each runs in its own process) -----------------------------------
def _readings(sc, steps: int, rng: np.random.Generator):
    """Hand positions along a drive towards the source and the readings taken there."""
    from qbot_runtime.algorithm.kinematics import hand_position
    from qbot_runtime.algorithm.signal_model import SignalModel

    path = _drive(steps, sc.sim.dt)
    L = sc.robot_model.hand_offset
    hands = np.array([hand_position(r[0], r[1], r[2], L) for r in path])
    field_model = SignalModel.from_config(sc.field)
    values = field_model.sample(hands, sc.source, rng)
    return path, hands, values


def _measure_pf(spec: dict) -> dict:
    from qbot_runtime.algorithm.particle_filter import ParticleFilter
    from qbot_runtime.algorithm.signal_model import SignalModel

    n, calls, warm = spec["particles"], spec["calls"], spec["warmup"]
    sc = bench_scenario(3, n, dt=spec["dt"], draws=spec.get("draws", "generator"))
    rng = np.random.default_rng(spec["seed"])
    _, hands, values = _readings(sc, calls + warm, rng)
    pf = ParticleFilter(sc.particle_filter, sc.arena, SignalModel.from_config(sc.field), rng)
    clock = time.perf_counter_ns
    ns = []
    for k in range(calls + warm):
        x, o = hands[k], float(values[k])
        t0 = clock()
        pf.update(x, o)
        t1 = clock()
        if k >= warm:
            ns.append(t1 - t0)
    p50, p99 = _percentiles(ns)
    return {"us_p50": p50, "us_p99": p99, "calls": calls, "resamples": pf.resamples}


#: the stages RobotCore.step marks: estimation = neighbours' packets, state (3)-(4) and the
#: filter (11)-(14); trigger = links, fusion (15), leader (32), (8) and (16)-(17); control = (35), (5)-(7)
STEP_STAGES = ("estimation", "trigger", "control")


def _measure_step(spec: dict) -> dict:
    from qbot_runtime.algorithm.kinematics import hand_position, wheel_speeds
    from qbot_runtime.comm.packets import StateMessage
    from qbot_runtime.ports import PoseSample, SignalSample, WheelSpeeds
    from qbot_runtime.algorithm.robot import RobotCore, TickInput

    n, calls, warm = spec["particles"], spec["calls"], spec["warmup"]
    dt = spec["dt"]
    sc = bench_scenario(3, n, dt=dt, draws=spec.get("draws", "generator"))
    steps = calls + warm
    rng = np.random.default_rng(spec["seed"])
    path, _, values = _readings(sc, steps, rng)
    L = sc.robot_model.hand_offset
    # the two neighbours drive the same path at their formation offsets
    mates = [r for r in sc.robots if r.id != 1]
    inputs = []
    for k in range(steps):
        x, y, yaw, nu, om = path[k]
        t = k * dt
        wl, wr = wheel_speeds(nu, om, sc.robot_model)
        msgs = []
        if k % NEIGHBOUR_EVERY == NEIGHBOUR_EVERY - 1:
            mate = mates[(k // NEIGHBOUR_EVERY) % len(mates)]
            hx, hy = hand_position(x, y, yaw, L)
            est = (15.0 + 0.5 * math.cos(t), 15.0 + 0.5 * math.sin(t))
            msgs.append(StateMessage(mate.id, t - 0.002, (hx + mate.offset[0], hy + mate.offset[1]),
                                     (nu * math.cos(yaw), nu * math.sin(yaw)), est, k // NEIGHBOUR_EVERY,
                                     (k // NEIGHBOUR_EVERY) & 0xFF))
        inputs.append(TickInput(t, PoseSample(t, float(x), float(y), float(yaw)),
                                WheelSpeeds(t, wl, wr), SignalSample(t, float(values[k])), msgs))
    from qbot_runtime.runtime.loop import StageTimer

    core = RobotCore(sc, 1, rng)
    # where a step's time goes: RobotCore marks the end of each of its stages (about 0.1 us a mark)
    timer = StageTimer(STEP_STAGES, size=max(calls, 1))
    clock = time.perf_counter_ns
    ns = []
    for k, inp in enumerate(inputs):
        core.timer = timer if k >= warm else None
        t0 = clock()
        timer.begin()
        core.step(inp)
        t1 = clock()
        if k >= warm:
            ns.append(t1 - t0)
    p50, p99 = _percentiles(ns)
    stages = {name: {"p50_us": s["p50_us"], "p99_us": s["p99_us"], "mean_us": s["mean_us"]}
              for name, s in timer.snapshot().items()}
    return {"us_p50": p50, "us_p99": p99, "calls": calls, "events": core.trigger.events, "stages": stages}


def _measure_baseline(spec: dict) -> dict:
    from qbot_runtime.algorithm.particle_filter import ParticleFilter, paper_update
    from qbot_runtime.algorithm.signal_model import SignalModel

    n, calls, warm = spec["particles"], spec["calls"], spec["warmup"]
    sc = bench_scenario(3, n, dt=spec["dt"])
    rng = np.random.default_rng(spec["seed"])
    _, hands, values = _readings(sc, calls + warm, rng)
    model = SignalModel.from_config(sc.field)
    pf = ParticleFilter(sc.particle_filter, sc.arena, model, np.random.default_rng(spec["seed"] + 1))
    sc_c = bench_scenario(3, n, dt=spec["dt"], draws="counter")
    pf_c = ParticleFilter(sc_c.particle_filter, sc_c.arena, model, np.random.default_rng(spec["seed"] + 1))
    base_rng = np.random.default_rng(spec["seed"] + 2)
    cloud = base_rng.uniform(pf.lo, pf.hi, size=(n, 2))
    R = sc.particle_filter.noise_variance
    kind = sc.particle_filter.predict_noise
    clock = time.perf_counter_ns
    base_ns, own_ns, counter_ns = [], [], []
    for k in range(calls + warm):
        x, o = hands[k], float(values[k])
        t0 = clock()
        cloud, _, _ = paper_update(cloud, x, o, model, R, base_rng, kind)
        t1 = clock()
        pf.update(x, o)
        t2 = clock()
        pf_c.update(x, o)
        t3 = clock()
        if k >= warm:
            base_ns.append(t1 - t0)
            own_ns.append(t2 - t1)
            counter_ns.append(t3 - t2)
    b50, b99 = _percentiles(base_ns)
    o50, o99 = _percentiles(own_ns)
    c50, c99 = _percentiles(counter_ns)
    return {"us_p50": b50, "us_p99": b99, "pf_us_p50": o50, "pf_us_p99": o99, "calls": calls,
            "speedup": b50 / o50, "pf_counter_us_p50": c50, "pf_counter_us_p99": c99, "speedup_counter": b50 / c50}


def _backend(name: str):
    """The simulator class of a SIL backend, or None if it cannot be imported."""
    from qbot_runtime.registry import resolve

    try:
        return resolve("sim.world" if name == "world" else "sim.batch_world")
    except ImportError:
        return None


def _measure_sil(spec: dict) -> dict:
    cls = _backend(spec["backend"])
    if cls is None:
        return {"missing": True}
    robots, n, dt = spec["robots"], spec["particles"], spec["dt"]
    kw = {} if spec.get("threads") is None else {"threads": spec["threads"]}
    if spec["warmup_steps"] > 0:  # the same team for a few ticks: kernels loaded, caches warm
        cls(bench_scenario(robots, n, spec["warmup_steps"] * dt, dt), spec["seed"] + 1, **kw).run()
    sc = bench_scenario(robots, n, spec["duration"], dt)
    t0 = time.perf_counter()
    world = cls(sc, spec["seed"], **kw)
    t1 = time.perf_counter()
    world.run()
    t2 = time.perf_counter()
    threads = getattr(world, "threads", 1)
    used = getattr(world, "threads_used", threads)  # the batch world keeps helpers only where they pay
    note = getattr(world, "thread_note", f"{threads} thread")
    if hasattr(world, "close"):
        world.close()
    wall = t2 - t1
    steps = sc.steps
    return {"backend": spec["backend"], "threads": threads, "threads_used": used, "thread_note": note,
            "robots": robots, "particles": n, "dt": dt,
            "sim_s": steps * dt, "steps": steps, "wall_s": wall, "build_s": t1 - t0,
            "rtf": steps * dt / wall, "us_per_tick": wall / steps * 1e6,
            "us_per_robot_tick": wall / steps / robots * 1e6}


def _measure_floor(spec: dict) -> dict:
    """The libraries every measurement loads, and numba's JIT through one tiny update."""
    import importlib

    importlib.import_module("qbot_runtime.algorithm.robot")
    from qbot_runtime.algorithm.particle_filter import ParticleFilter
    from qbot_runtime.algorithm.signal_model import SignalModel

    sc = bench_scenario(3, 16)
    ParticleFilter(sc.particle_filter, sc.arena, SignalModel.from_config(sc.field),
                   np.random.default_rng(0)).update((3.0, 3.0), -70.0)
    return {}


_MEASURES: dict[str, Callable[[dict], dict]] = {
    "pf": _measure_pf, "step": _measure_step, "baseline": _measure_baseline,
    "sil": _measure_sil, "floor": _measure_floor,
}


def _worker_main() -> int:
    """Child side: one spec on stdin, one JSON result line on stdout."""
    spec = json.loads(sys.stdin.read())
    out = _MEASURES[spec["kind"]](spec)
    out["peak_rss_mb"] = _peak_rss_mb()
    sys.stdout.write(json.dumps(out) + "\n")
    sys.stdout.flush()
    return 0


def _child_env() -> dict:
    """The parent's environment, with the folders qbot_runtime and sim_backend came from first."""
    env = dict(os.environ)
    roots = [str(Path(__file__).resolve().parents[2])]
    spec = importlib.util.find_spec("sim_backend")
    if spec is not None and spec.origin:
        roots.append(str(Path(spec.origin).resolve().parents[1]))
    old = env.get("PYTHONPATH")
    env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(roots + ([old] if old else [])))
    return env


def _run_isolated(spec: dict, timeout: float) -> dict:
    return _run_concurrently(spec, 1, timeout)[0]


def _run_concurrently(spec: dict, count: int, timeout: float) -> list[dict]:
    """``count`` measurement processes of ``spec`` started together; their results."""
    import tempfile

    cmd = [sys.executable, "-m", "qbot_runtime.tools.bench", "--worker"]
    procs = []
    try:
        for _ in range(count):
            err = tempfile.TemporaryFile(mode="w+")
            p = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err,
                                 text=True, env=_child_env())
            procs.append((p, err))
            p.stdin.write(json.dumps(spec))
            p.stdin.close()
        out = []
        deadline = time.monotonic() + timeout
        for p, err in procs:
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                raise BenchError(f"benchmark {spec['kind']} did not finish within {timeout:g} s") from None
            stdout = p.stdout.read()
            if p.returncode != 0:
                err.seek(0)
                tail = (err.read().strip().splitlines() or ["no output"])[-1]
                raise BenchError(f"benchmark {spec['kind']} failed (exit {p.returncode}): {tail}")
            try:
                out.append(json.loads(stdout.strip().splitlines()[-1]))
            except (IndexError, ValueError):
                raise BenchError(f"benchmark {spec['kind']} printed no result") from None
        return out
    except OSError as exc:
        raise BenchError(f"cannot start a benchmark process ({exc.strerror})") from None
    finally:
        for p, err in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
            p.stdout.close()
            err.close()


def predict_sweep_s(doc: dict, runs: int, duration: float, workers: int) -> float | None:
    """The wall time the bench predicts for ``runs`` runs of ``duration`` simulated seconds of
    case 1 (3 robots, N = 10 000) on ``workers`` worker processes, from ``doc["sweep"]``
    (every core's process running case 1 at once, one thread each): the runs go in rounds of
    ``workers``, each run taking its build time plus ``duration`` at the rate one of those
    processes kept. None if the document has no such measurement."""
    sw = doc.get("sweep")
    if not sw or runs < 1 or workers < 1 or not sw["sim_s_per_wall_s"] > 0:
        return None
    each = sw["sim_s_per_wall_s"] / sw["processes"]  # one process's rate with every core busy
    if workers < sw["processes"]:
        each = max(each, sw.get("rtf_alone", each))  # cores to spare: at most as fast as alone
    per_run = sw.get("build_s", 0.0) + duration / each
    # more workers than cores share them: the cores' total rate, spread over the workers
    per_run *= max(1.0, workers / sw["processes"])
    return math.ceil(runs / workers) * per_run


# -- the suite -------------------------------------------------------------------------
def machine_info() -> dict:
    """CPU model, cores and library versions of this machine."""
    from qbot_runtime.algorithm import pf_kernels

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith(("model name", "hardware", "cpu model")):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        usable = os.cpu_count() or 1
    numba_version = None
    if pf_kernels.HAVE_NUMBA:
        import numba

        numba_version = numba.__version__
    return {"cpu": cpu, "cores": os.cpu_count() or 1, "cores_usable": usable,
            "platform": platform.platform(), "python": platform.python_version(),
            "numpy": np.__version__, "numba": numba_version,
            "numba_used": bool(pf_kernels.HAVE_NUMBA)}


def plan_from_options(quick: bool = False, sizes: list[str] | tuple[str, ...] = ()) -> BenchPlan:
    """The preset (:meth:`BenchPlan.quick` or :meth:`~BenchPlan.full`) with ``name=value`` changes.

    ``name`` is a field of :class:`BenchPlan`; integer tuples take ``1000,10000``, ``sil``
    and ``scale`` take ``ROBOTSxPARTICLESxSECONDS,...`` (e.g. ``3x10000x1.0,10x1000x0.5``;
    ``scale=`` empty: none) and
    ``backends`` takes ``world,batch_world``. Raises ConfigError for an unknown name or
    an unusable value.
    """
    import dataclasses

    plan = BenchPlan.quick() if quick else BenchPlan.full()
    kinds = {f.name: f.type for f in dataclasses.fields(BenchPlan)}
    changes: dict = {}
    for item in sizes:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or name not in kinds:
            raise ConfigError(f"expects NAME=VALUE with NAME one of {', '.join(kinds)}, got {item!r}",
                              source="--sizes")
        try:
            if name in ("sil", "scale"):
                cases = []
                for part in (t for t in text.split(",") if t.strip()):
                    r, n, d = part.strip().lower().split("x")
                    cases.append(SilCase(int(r), int(n), float(d)))
                changes[name] = tuple(cases)
            elif name == "backends":
                changes[name] = tuple(v.strip() for v in text.split(",") if v.strip())
            elif name == "pf_particles":
                changes[name] = tuple(int(v) for v in text.split(","))
            elif name in ("dt", "timeout", "sweep_duration"):
                changes[name] = float(text)
            else:
                changes[name] = int(text)
        except ValueError:
            raise ConfigError(f"cannot read {text!r}", source="--sizes", key=name) from None
    plan = dataclasses.replace(plan, **changes)
    plan.validate()
    return plan


def run_benchmarks(quick: bool = False, progress: Callable[[str], None] | None = None,
                   plan: BenchPlan | None = None, plot_dir: str | Path | None = None) -> dict:
    """Run the suite and return the JSON document described in the module docstring.

    Parameters
    ----------
    quick
        use :meth:`BenchPlan.quick` (ignored when ``plan`` is given).
    progress
        called with a short text before each measurement.
    plan
        the sizes to measure; default :meth:`BenchPlan.full` or :meth:`BenchPlan.quick`.
    plot_dir
        if given, write ``sil_cost.png`` there (see :func:`plot_bench`).

    Raises
    ------
    ConfigError
        the plan has an unusable size.
    BenchError
        a measurement process failed or timed out.
    """
    plan = plan or (BenchPlan.quick() if quick else BenchPlan.full())
    plan.validate()
    say = progress or (lambda text: None)
    base = {"dt": plan.dt, "seed": plan.seed, "warmup": plan.warmup_calls}
    t_start = time.perf_counter()
    doc: dict = {"machine": machine_info(), "quick": bool(quick),
                 "plan": _plan_data(plan), "peak_rss_mb": {}}

    def run(name: str, spec: dict) -> dict:
        say(name)
        out = _run_isolated(spec, plan.timeout)
        if "peak_rss_mb" in out and not out.get("missing"):
            doc["peak_rss_mb"][name] = out["peak_rss_mb"]
        return out

    doc["rss_floor_mb"] = run("floor", {"kind": "floor"})["peak_rss_mb"]
    doc["peak_rss_mb"].pop("floor", None)
    doc["pf_us_p50"], doc["pf_us_p99"] = {}, {}
    for n in plan.pf_particles:
        r = run(f"pf_{n}", {**base, "kind": "pf", "particles": n, "calls": plan.calls_for(n)})
        doc["pf_us_p50"][str(n)], doc["pf_us_p99"][str(n)] = r["us_p50"], r["us_p99"]
    r = run(f"step_{plan.step_particles}",
            {**base, "kind": "step", "particles": plan.step_particles, "calls": plan.step_calls})
    doc["step_us_p50"], doc["step_us_p99"], doc["step_particles"] = r["us_p50"], r["us_p99"], plan.step_particles
    doc["step_stages"] = r["stages"]
    r = run(f"step_counter_{plan.step_particles}",
            {**base, "kind": "step", "particles": plan.step_particles, "calls": plan.step_calls, "draws": "counter"})
    doc["step_counter_us_p50"], doc["step_counter_us_p99"] = r["us_p50"], r["us_p99"]
    doc["step_counter_stages"] = r["stages"]
    r = run(f"baseline_{plan.baseline_particles}",
            {**base, "kind": "baseline", "particles": plan.baseline_particles, "calls": plan.baseline_calls})
    doc["baseline_us_p50"], doc["baseline_us_p99"] = r["us_p50"], r["us_p99"]
    doc["baseline_pf_us_p50"], doc["baseline_pf_us_p99"] = r["pf_us_p50"], r["pf_us_p99"]
    doc["baseline_particles"] = plan.baseline_particles
    doc["speedup_vs_baseline"] = r["speedup"]
    doc["baseline_pf_counter_us_p50"], doc["baseline_pf_counter_us_p99"] = r["pf_counter_us_p50"], r["pf_counter_us_p99"]
    doc["speedup_counter_vs_baseline"] = r["speedup_counter"]
    doc["sil_rtf"], doc["sil_us_per_tick"], doc["sil_cases"] = {}, {}, []
    doc["sil_backends_missing"] = []
    variants = []  # (key, backend, threads): the batch world on one core and on all of them
    for backend in plan.backends:
        if backend == "batch_world":
            variants.append(("batch_world_1core", backend, 1))
        variants.append((backend, backend, None))
    for key, backend, threads in variants:
        if backend in doc["sil_backends_missing"]:
            continue
        cases = plan.sil + (plan.scale if key == "batch_world_1core" else ())
        for case in cases:
            name = f"sil_{key}_{case.robots}x{case.particles}"
            r = run(name, {"kind": "sil", "backend": backend, "threads": threads, "robots": case.robots,
                           "particles": case.particles, "duration": case.duration, "dt": plan.dt,
                           "seed": plan.seed, "warmup_steps": plan.sil_warmup_steps})
            if r.get("missing"):
                doc["sil_backends_missing"].append(backend)
                break
            r["key"] = key
            doc["sil_cases"].append(r)
            doc["sil_rtf"].setdefault(key, {})[str(case.robots)] = r["rtf"]
            doc["sil_us_per_tick"].setdefault(key, {})[str(case.robots)] = r["us_per_tick"]
    doc["sil_linearity"] = sil_linearity(doc["sil_cases"])
    if plan.sweep_duration > 0 and "batch_world" in plan.backends and "batch_world" not in doc["sil_backends_missing"]:
        procs = machine_info()["cores_usable"]
        say(f"sweep_{procs}x_3x10000")
        spec = {"kind": "sil", "backend": "batch_world", "threads": 1, "robots": 3,
                "particles": 10000, "duration": plan.sweep_duration, "dt": plan.dt, "seed": plan.seed,
                "warmup_steps": plan.sil_warmup_steps}
        t0 = time.perf_counter()
        rs = _run_concurrently(spec, procs, plan.timeout)
        doc["sweep"] = {"processes": procs, "duration": plan.sweep_duration, "wall_s": time.perf_counter() - t0,
                        "rtf_each": [r["rtf"] for r in rs], "sim_s_per_wall_s": sum(r["rtf"] for r in rs),
                        "build_s": sum(r["build_s"] for r in rs) / len(rs),
                        "rtf_alone": doc["sil_rtf"].get("batch_world_1core", {}).get("3", 0.0)}
    doc["wall_s"] = time.perf_counter() - t_start
    if plot_dir is not None:
        doc["plots"] = [str(p) for p in plot_bench(doc, plot_dir)]
    return doc


def sil_linearity(cases: list[dict], key: str = "batch_world_1core") -> dict:
    """How far the one-thread batch world's cost per tick is from linear in robots x particles:
    ns per robot-particle per tick at each team size with the largest team's particle count,
    and the largest team's figure over the smallest team's (1.0 = linear)."""
    mine = [c for c in cases if _label(c) == key]
    if not mine:
        return {"key": key, "ns_per_robot_particle": {}}
    n = max(mine, key=lambda c: c["robots"])["particles"]
    mine = sorted((c for c in mine if c["particles"] == n), key=lambda c: c["robots"])
    per = {str(c["robots"]): c["us_per_tick"] * 1000.0 / (c["robots"] * c["particles"]) for c in mine}
    out = {"key": key, "particles": n, "ns_per_robot_particle": per}
    if len(mine) >= 2:
        out["largest_robots"], out["smallest_robots"] = mine[-1]["robots"], mine[0]["robots"]
        out["largest_over_smallest"] = per[str(mine[-1]["robots"])] / per[str(mine[0]["robots"])]
    return out


def _plan_data(plan: BenchPlan) -> dict:
    d = asdict(plan)
    d["sil"] = [asdict(c) for c in plan.sil]
    d["scale"] = [asdict(c) for c in plan.scale]
    d["pf_particles"] = list(plan.pf_particles)
    d["backends"] = list(plan.backends)
    return d


# -- reporting -------------------------------------------------------------------------
def format_bench(doc: dict) -> str:
    """The benchmark document as a plain-text report."""
    m = doc["machine"]
    numba = f"numba {m['numba']} (used)" if m.get("numba_used") else "numba not used"
    lines = [f"{m['cpu']}, {m['cores']} cores ({m.get('cores_usable', m['cores'])} usable), "
             f"Python {m['python']}, numpy {m['numpy']}, {numba}"
             + (" [quick]" if doc.get("quick") else ""), ""]
    lines.append(f"{'particle filter update':<28}{'p50 (us)':>12}{'p99 (us)':>12}")
    for n, p50 in doc["pf_us_p50"].items():
        lines.append(f"{'  N = ' + format(int(n), ','):<28}{p50:>12.1f}{doc['pf_us_p99'][n]:>12.1f}")
    lines.append(f"{'robot step, N = ' + format(doc['step_particles'], ','):<28}"
                 f"{doc['step_us_p50']:>12.1f}{doc['step_us_p99']:>12.1f}")
    for name, st in doc.get("step_stages", {}).items():
        lines.append(f"{'  ' + name:<28}{st['p50_us']:>12.1f}{st['p99_us']:>12.1f}   mean {st['mean_us']:.1f}")
    if "step_counter_us_p50" in doc:
        lines.append(f"{'  ... draws: counter':<28}{doc['step_counter_us_p50']:>12.1f}{doc['step_counter_us_p99']:>12.1f}")
    lines.append(f"{'paper (11)-(14), N = ' + format(doc['baseline_particles'], ','):<28}"
                 f"{doc['baseline_us_p50']:>12.1f}{doc['baseline_us_p99']:>12.1f}")
    lines.append(f"{'  project update alongside':<28}{doc['baseline_pf_us_p50']:>12.1f}"
                 f"{doc['baseline_pf_us_p99']:>12.1f}")
    if "baseline_pf_counter_us_p50" in doc:
        lines.append(f"{'  ... draws: counter':<28}{doc['baseline_pf_counter_us_p50']:>12.1f}"
                     f"{doc['baseline_pf_counter_us_p99']:>12.1f}")
    lines.append(f"speed-up of the project's update over the paper transcription: "
                 f"{doc['speedup_vs_baseline']:.2f}x"
                 + (f" ({doc['speedup_counter_vs_baseline']:.2f}x with draws: counter)"
                    if "speedup_counter_vs_baseline" in doc else ""))
    lines.append("")
    lines.append(format_sil_table(doc["sil_cases"]))
    if doc.get("sweep"):
        sw = doc["sweep"]
        lines.append(f"sweep throughput: case 1 in {sw['processes']} processes at once, one thread each: "
                     + ", ".join(f"{r:.2f}" for r in sw["rtf_each"])
                     + f" sim s per wall s, {sw['sim_s_per_wall_s']:.2f} together")
    lin = doc.get("sil_linearity", {})
    if "largest_over_smallest" in lin:
        per = ", ".join(f"{r}: {v:.1f}" for r, v in lin["ns_per_robot_particle"].items())
        lines.append(f"{lin['key']}, N = {lin['particles']}: ns per robot-particle per tick (robots: ns) {per}; "
                     f"{lin['largest_robots']} robots / {lin['smallest_robots']} = "
                     f"{lin['largest_over_smallest']:.2f} (1 = linear)")
    for b in doc.get("sil_backends_missing", []):
        lines.append(f"({b}: not importable, not measured)")
    lines.append("")
    lines.append(f"peak RSS per measurement process (MiB; an import-only process: "
                 f"{doc['rss_floor_mb']:.1f}):")
    for name, mb in doc["peak_rss_mb"].items():
        lines.append(f"  {name:<32}{mb:>8.1f}")
    if "wall_s" in doc:
        lines.append(f"suite wall time {doc['wall_s']:.1f} s")
    return "\n".join(lines)


def _label(case: dict) -> str:
    """The SIL variant of a case: its backend, ``batch_world_1core`` for one thread."""
    return case.get("key", case["backend"])


def format_sil_table(cases: list[dict]) -> str:
    """How the SIL's cost per tick grows with robots x particles."""
    head = (f"{'SIL backend':<18}{'robots':>7}{'N':>8}{'robots*N':>10}{'us/tick':>11}"
            f"{'us/robot':>10}{'sim s/wall s':>14}{'RSS MiB':>9}  threads")
    lines = [head]
    for c in sorted(cases, key=lambda c: (_label(c), c["robots"] * c["particles"], c["robots"])):
        lines.append(f"{_label(c):<18}{c['robots']:>7}{c['particles']:>8}{c['robots'] * c['particles']:>10}"
                     f"{c['us_per_tick']:>11.0f}{c['us_per_robot_tick']:>10.0f}{c['rtf']:>14.3f}"
                     f"{c.get('peak_rss_mb', math.nan):>9.1f}  {c.get('thread_note', c.get('threads', 1))}")
    return "\n".join(lines)


def plot_bench(doc: dict, out_dir: str | Path) -> list[Path]:
    """``sil_cost.png``: µs per tick against robots x particles, and per robot against robots."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create the plot folder ({exc.strerror})", source=str(out)) from None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.5), constrained_layout=True)
    markers = "osD^v"
    for b, backend in enumerate(dict.fromkeys(_label(c) for c in doc["sil_cases"])):
        mine = [c for c in doc["sil_cases"] if _label(c) == backend]
        # one line per particle count: the cost as the team grows
        for n in sorted({c["particles"] for c in mine}):
            cs = sorted((c for c in mine if c["particles"] == n), key=lambda c: c["robots"])
            style = markers[b % len(markers)] + "-"
            ax1.loglog([c["robots"] * n for c in cs], [c["us_per_tick"] for c in cs], style,
                       label=f"{backend}, N = {n}")
            ax2.loglog([c["robots"] for c in cs], [c["us_per_robot_tick"] for c in cs], style,
                       label=f"{backend}, N = {n}")
            for c in cs:
                ax1.annotate(f"{c['robots']}x{n}", (c["robots"] * n, c["us_per_tick"]),
                             textcoords="offset points", xytext=(4, 4), fontsize=8)
    ax1.set_xlabel("robots x particles")
    ax1.set_ylabel("wall time per tick (us)")
    ax1.set_title("SIL cost per tick")
    ax2.set_xlabel("robots")
    ax2.set_ylabel("wall time per robot per tick (us)")
    ax2.set_title("SIL cost per robot")
    for ax in (ax1, ax2):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    path = out / "sil_cost.png"
    try:
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise ConfigError(f"cannot write the plot ({exc.strerror})", source=str(path)) from None
    finally:
        plt.close(fig)
    return [path]


def write_json(doc: dict, path: str | Path) -> Path:
    """Write the document as indented JSON; ConfigError if the path is not writable."""
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(doc, indent=2) + "\n")
    except OSError as exc:
        raise ConfigError(f"cannot write ({exc.strerror})", source=str(p)) from None
    return p


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m qbot_runtime.tools.bench", description=__doc__.splitlines()[0])
    p.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the results as JSON (default: none)")
    p.add_argument("--quick", action="store_true", help="fewer calls, shorter horizons (about 20 s)")
    p.add_argument("--plot", type=Path, default=None, metavar="DIR", help="write sil_cost.png into DIR (default: none)")
    p.add_argument("--sizes", action="append", default=[], metavar="NAME=VALUE",
                   help="change one size of the plan, e.g. pf_particles=1000,10000 or sil=3x10000x1.0 (repeatable; default: the full plan)")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    return p


def main(argv: list[str] | None = None) -> int:
    """``python -m qbot_runtime.tools.bench [--json PATH] [--quick] [--plot DIR]``."""
    args = _parser().parse_args(argv)
    if args.worker:
        return _worker_main()
    try:
        plan = plan_from_options(args.quick, args.sizes)
        doc = run_benchmarks(args.quick, lambda s: print(f"measuring {s} ...", file=sys.stderr, flush=True),
                             plan=plan, plot_dir=args.plot)
        print(format_bench(doc))
        if args.json is not None:
            print(f"wrote {write_json(doc, args.json)}")
        for path in doc.get("plots", []):
            print(f"wrote {path}")
    except QbotError as exc:
        print(f"qbot bench: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
