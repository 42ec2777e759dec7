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


def check_memory(sc, filters: int, processes: int = 1, source: str | None = None,
                 available: int | None = None) -> None:
    """ConfigError naming ``particle_filter.particles`` when ``filters`` particle filters per
    process, in ``processes`` processes at once, would not fit in the available memory."""
    n = sc.particle_filter.particles
    need = BYTES_PER_PARTICLE * n * max(1, filters) * max(1, processes)
    have = available_memory() if available is None else available
    if have is not None and need > HEADROOM * have:
        who = f"{filters} filter(s)" + (f" in each of {processes} processes" if processes > 1 else "")
        raise ConfigError(f"{n} particles for {who} need about {_gb(need)}; this machine has {_gb(have)} "
                          "of memory available", source=source or sc.name, key="particle_filter.particles")
