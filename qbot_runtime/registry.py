"""Backends found by name, resolved lazily (docs/design.md section 2).

``qbot_runtime`` never imports ``drivers`` or ``sim_backend`` at module level; it names
what it needs here as ``"module:attribute"`` strings and imports them on first use, the
way python-can resolves ``can.Bus(interface=...)``.
"""

from __future__ import annotations

import importlib
from typing import Any

from .errors import ConfigError

BACKENDS: dict[str, str] = {
    # the in-process simulator: run_once(scenario, seed, progress=None) -> RunResult
    "sim.run_once": "sim_backend.runs:run_once",
    # the simulator run_once would use, ConfigError naming the key if none: choose_simulator(scenario, log_dir)
    "sim.choose_simulator": "sim_backend.runs:choose_simulator",
    # threads of the in-process simulator's runs made by this thread: set_default_threads(n)
    "sim.set_default_threads": "sim_backend.batch.batch_world:set_default_threads",
    # every emulated device of a team: Emulation(scenario_path, out_dir, ...)
    "sim.emulation": "sim_backend.emulators.emulate:Emulation",
    # the simulator classes, for the benchmarks: World(scenario, seed), BatchWorld(scenario, seed, ...)
    "sim.world": "sim_backend.inprocess.world:World",
    "sim.batch_world": "sim_backend.batch.batch_world:BatchWorld",
    # a motor base behind its guard process: GuardedBase.from_url(url, robot_model, clock, timeout=...)
    "base.guard": "drivers.base_guard:GuardedBase",
}


def resolve(name: str) -> Any:
    """Import and return the object registered under ``name``."""
    try:
        target = BACKENDS[name]
    except KeyError:
        raise ConfigError(f"unknown backend {name!r} (known: {', '.join(sorted(BACKENDS))})") from None
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)
