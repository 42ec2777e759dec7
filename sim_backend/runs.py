"""One seeded run of a scenario, by the simulator that can run it (``sim.backend``).

The in-process simulators do not know each other: this module picks between the lock-step
:class:`~sim_backend.inprocess.world.World` and the vectorised
:class:`~sim_backend.batch.batch_world.BatchWorld`. ``qbot sim`` and ``qbot sweep`` find
:func:`run_once` through :mod:`qbot_runtime.registry`.
"""

from __future__ import annotations

from qbot_runtime.config.scenario import RADIO_ID_MAX, Scenario, check_on_air
from qbot_runtime.errors import ConfigError

from sim_backend.batch.batch_world import run_batch, supports
from sim_backend.inprocess.world import World
from sim_backend.results import RunResult


def choose_simulator(scenario: Scenario, log_dir=None) -> str:
    """'batch' or 'world': the simulator :func:`run_once` runs ``scenario`` in; ConfigError
    (naming the key) when neither can run it as asked. ``qbot sim`` and ``qbot sweep`` ask it
    before any run starts."""
    backend = scenario.sim.backend
    if backend == "world":
        check_on_air(scenario, "sim.backend 'world' (the per-robot simulator)")
        return "world"
    ok, why = supports(scenario)
    if backend == "batch" and not ok:
        raise ConfigError(f"sim.backend 'batch' cannot run this scenario: {why}", key="sim.backend")
    big = max(r.id for r in scenario.robots) > RADIO_ID_MAX  # World puts the team on the air
    if backend == "batch" and log_dir is not None:
        hint = "" if big else "; use 'world' or 'auto' with --log"
        raise ConfigError(f"sim.backend 'batch' writes no trial logs{hint}", key="sim.backend")
    if ok and log_dir is None:
        return "batch"
    if big:
        reason = why if not ok else "trial logs are written by the per-robot simulator only"
        raise ConfigError(f"robot ids over {RADIO_ID_MAX} run in the batch simulator only, and it cannot "
                          f"run this: {reason}", key="robots")
    return "world"


def run_once(scenario: Scenario, seed: int, progress=None, log_dir=None) -> RunResult:
    """One seeded run of a scenario; with ``log_dir``, one trial log per robot in it.

    ``sim.backend`` picks the simulator: the vectorised :class:`~sim_backend.batch.batch_world.BatchWorld`
    (``auto`` when the scenario allows it and no logs are asked for) or :class:`World`.
    Raises ConfigError as :func:`choose_simulator`.
    """
    if choose_simulator(scenario, log_dir) == "batch":
        return run_batch(scenario, seed, progress)  # its helper threads stop at the end
    return World(scenario, seed, log_dir).run(progress)
