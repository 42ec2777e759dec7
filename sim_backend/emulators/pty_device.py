"""A device emulator on a pseudo-terminal: the base of the pty emulators.

:class:`PtyEmulator` opens a pty pair; a driver opens :attr:`PtyEmulator.port` (the slave
path) with pyserial exactly as it would open a real serial port. The emulator keeps its
own slave descriptor open (never read) so the master sees no EIO when the driver closes,
and reads the slave's termios speed before answering: when the driver's baud differs from
the device's, the emulator discards what it receives and sends nothing, as a real device
at another speed would appear. Writes to the master are non-blocking; output nobody reads
is dropped and counted, never allowed to block the emulator's thread. A daemon thread
reads the master and, every ``period`` seconds, lets the subclass write its stream.
"""

from __future__ import annotations

import os
import pty
import select
import termios
import threading
import time
import tty
from collections import Counter
from typing import Callable

WheelSetter = Callable[[float, float], None]
WheelGetter = Callable[[], tuple[float, float]]


class PtyEmulator:
    """A serial device on a pty: a thread that reads the master and ticks at ``period`` s."""

    def __init__(self, baud: int, period: float | None):
        code = getattr(termios, f"B{int(baud)}", None)
        if code is None:
            raise ValueError(f"no termios speed for {baud} baud")
        self.baud, self._speed, self.period = int(baud), code, period
        self._master: int | None = None
        self._slave: int | None = None
        self._port: str | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wlock = threading.Lock()
        self.counters: Counter = Counter()

    @property
    def port(self) -> str:
        """The slave path a driver opens."""
        if self._port is None:
            raise RuntimeError("emulator not started")
        return self._port

    def start(self):
        if self._thread is not None:
            return self
        self._master, self._slave = pty.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self._port = os.ttyname(self._slave)
        self._thread = threading.Thread(target=self._run, name=f"{type(self).__name__}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread and close the pty. Idempotent."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def baud_matches(self) -> bool:
        """True when the slave's termios speed (set by whoever opened it) is the device's."""
        try:
            attrs = termios.tcgetattr(self._slave)
        except (termios.error, OSError, TypeError):
            return False
        return attrs[4] == self._speed and attrs[5] == self._speed

    def inject(self, data: bytes) -> None:
        """Write raw bytes to the driver (tests: garbage on the line)."""
        self._write(data)

    def _write(self, data: bytes) -> None:
        with self._wlock:
            view = memoryview(data)
            while view:
                try:
                    n = os.write(self._master, view)
                except BlockingIOError:
                    self.counters["tx_dropped_bytes"] += len(view)
                    return
                except (OSError, TypeError):
                    self.counters["tx_errors"] += 1
                    return
                view = view[n:]
            self.counters["tx_bytes"] += len(data)

    def _run(self) -> None:
        next_tick = time.monotonic() + (self.period or 0.0)
        while not self._stop.is_set():
            now = time.monotonic()
            wait = 0.05 if self.period is None else min(0.05, max(0.0, next_tick - now))
            try:
                ready, _, _ = select.select([self._master], [], [], wait)
            except (OSError, ValueError):
                return
            if ready:
                try:
                    data = os.read(self._master, 4096)
                except BlockingIOError:
                    data = b""
                except OSError:
                    time.sleep(0.01)
                    continue
                if data:
                    if self.baud_matches():
                        self.counters["rx_bytes"] += len(data)
                        self._on_bytes(data)
                    else:
                        self.counters["ignored_bytes"] += len(data)
            if self.period is not None:
                now = time.monotonic()
                if now >= next_tick:
                    self._on_tick(now)
                    next_tick += self.period
                    if next_tick < now:
                        next_tick = now + self.period

    def _on_bytes(self, data: bytes) -> None:
        """Bytes from the driver (baud matched)."""

    def _on_tick(self, now: float) -> None:
        """Every ``period`` s."""
