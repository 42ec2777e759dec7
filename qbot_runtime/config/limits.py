"""Limits a real deployment has, checked before anything starts.

The schema bounds every key by what makes sense anywhere (``sim.dt`` in [1e-5, 0.1] s,
``particle_filter.particles`` up to 1e8); what fits on *this* machine depends on its
memory, so the commands that run particle filters ask :func:`check_memory` first, with
how many filters one process holds and how many such processes run at once. One filter
costs about :data:`BYTES_PER_PARTICLE` bytes a particle at its peak (positions, weights,
the resampling buffers and the compiled kernels' scratch; measured with N = 1e6).
"""

from __future__ import annotations

import os

from qbot_runtime.errors import ConfigError

BYTES_PER_PARTICLE = 160
HEADROOM = 0.8  #: at most this fraction of the available memory is planned for the filters
#: the batch simulator's two ||M|| caches at their fullest (sim_backend.batch.batch_world.M_CACHE_BYTES)
M_CACHES_BYTES = 2 * (64 << 20)


def available_memory() -> int | None:
    """Bytes of memory available now (Linux's MemAvailable), else physical memory, else None."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, AttributeError):
        return None


def _gb(n: float) -> str:
    return f"{n / 1e9:.3g} GB"


def team_bytes(sc) -> int:
    """The batch simulator's arrays of a team of n robots beyond its filters: each robot's view
    of every pair (n^3 bools, and the view keys, n^3 / 16 bytes), the neighbour tables and the
    packets in flight (about 110 + D bytes per robot pair, D = radio.latency / sim.dt), and at
    most :data:`M_CACHES_BYTES` of its ||M|| caches."""
    n = len(sc.robots)
    delay = max(1, int(round(sc.radio.latency / sc.sim.dt)))
    return n ** 3 + n ** 3 // 16 + n * n * (110 + delay) + M_CACHES_BYTES


def check_memory(sc, filters: int, processes: int = 1, source: str | None = None,
                 available: int | None = None, team_arrays: bool = False) -> None:
    """ConfigError when ``filters`` particle filters per process, in ``processes`` processes
    at once, would not fit in the available memory (naming ``particle_filter.particles``), or
    with ``team_arrays`` (a simulator's process: :func:`team_bytes` each) the team would not
    (naming ``robots``)."""
    n = sc.particle_filter.particles
    filters_need = BYTES_PER_PARTICLE * n * max(1, filters) * max(1, processes)
    team_need = team_bytes(sc) * max(1, processes) if team_arrays else 0
    need = filters_need + team_need
    have = available_memory() if available is None else available
    if have is not None and need > HEADROOM * have:
        if team_need > filters_need:
            at_once = f" ({processes} processes at once)" if processes > 1 else ""
            raise ConfigError(f"a team of {len(sc.robots)} robots needs about {_gb(need)} in the simulator{at_once}; "
                              f"this machine has {_gb(have)} of memory available", source=source or sc.name,
                              key="robots")
        who = f"{filters} filter(s)" + (f" in each of {processes} processes" if processes > 1 else "")
        raise ConfigError(f"{n} particles for {who} need about {_gb(need)}; this machine has {_gb(have)} "
                          "of memory available", source=source or sc.name, key="particle_filter.particles")
