"""A byte-level signal module on a pseudo-terminal: it prints one line per sample.

Wire format (ASCII), ``rate_hz`` lines per second while the driver's baud matches::

    <time_ms>,<value>\\n

``time_ms`` is the unsigned milliseconds since the emulator started (the module's boot),
``value`` the reading formatted with ``repr`` (shortest round-trip decimal, e.g.
``-42.75``), optionally followed by ``\\r`` (``line_ending="\\r\\n"``). A non-finite
reading is printed as Python prints it (``nan``/``inf``), which a driver must reject.

Decoupled from any simulated world by ``reading() -> float``, called once per line.
"""

from __future__ import annotations

import time
from typing import Callable

from sim_backend.emulators.pty_device import PtyEmulator


class SignalModuleEmulator(PtyEmulator):
    """The signal module on a pty (see the module docstring)."""

    def __init__(self, reading: Callable[[], float], rate_hz: float = 100.0, baud: int = 115200, *,
                 line_ending: str = "\n"):
        if not rate_hz > 0:
            raise ValueError("rate_hz must be > 0")
        super().__init__(baud, 1.0 / rate_hz)
        self._reading = reading
        self.line_ending = line_ending
        self.lines_sent = 0
        self._t0 = time.monotonic()

    def start(self):
        self._t0 = time.monotonic()
        return super().start()

    def _on_tick(self, now: float) -> None:
        if not self.baud_matches():
            return
        value = float(self._reading())
        ms = int((now - self._t0) * 1000.0)
        self._write(f"{ms},{value!r}{self.line_ending}".encode("ascii"))
        self.lines_sent += 1
