"""The signal module on a serial line: readings o_r of the signal strength.

URL: ``serial-sensor:///dev/ttyACM0?baud=115200`` with options ``baud`` (115200, 8N1; a
standard rate from 9600 to 921600), ``timeout`` (1.0 s to wait for the first valid line on
open, at most 60) and ``max_line`` (64 bytes, 8 to 4096). Unknown options are refused.

Wire format: the module's microcontroller prints one ASCII line per sample::

    <time_ms>,<value>\\n        e.g.  "123456,-42.75\\n"  or  "123456,-4.275e1\\r\\n"

* ``time_ms``: unsigned decimal integer (1 to 10 digits), milliseconds since the module
  booted (it wraps or restarts at a reboot; the driver only uses it for the rate).
* ``value``: a decimal float, optional sign, optional fraction and exponent
  (``-42``, ``-42.75``, ``.5``, ``-4.275e1``); no ``nan``/``inf``, no underscores.
* an optional ``\\r`` before the ``\\n``; no other whitespace.

Bytes accumulate in a buffer and only complete lines are parsed. A line that does not
match, a line longer than ``max_line`` bytes (discarded up to its newline) and the partial
line the driver may join in the middle of on open (everything before the first newline)
are dropped and counted. :meth:`SerialSignalSensor.read` returns at once: the newest
sample not yet returned (older unread ones are superseded, and counted), stamped with the
injected clock's time at receipt and carrying the module's ``time_ms``, or None.
"""

from __future__ import annotations

import math
import re
import threading
import time
from collections import deque
from dataclasses import dataclass

import serial

from qbot_runtime.device_url import DeviceURL
from qbot_runtime.errors import DeviceInitError, DeviceIOError
from qbot_runtime.ports import Clock, SignalSample, SignalSensor

from .serial_link import close_serial, open_serial

BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)

LINE = re.compile(rb"(\d{1,10}),([-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d{1,3})?)\r?")


@dataclass(frozen=True)
class ModuleSignalSample(SignalSample):
    """A signal reading with the module's own timestamp."""

    time_ms: int = 0  #: the module's milliseconds since boot


class SensorLineParser:
    """Splits a byte stream into ``(time_ms, value)`` samples; never raises on bad input.

    Parameters
    ----------
    max_line : int
        Longest line accepted, newline excluded.
    skip_first : bool
        Drop everything up to the first newline (the line joined in the middle).
    """

    def __init__(self, max_line: int = 64, skip_first: bool = True):
        self.max_line = max_line
        self._synced = not skip_first
        self._buf = bytearray()
        self._overlong = False
        self.lines = 0
        self.bad_lines = 0
        self.overlong = 0
        self.partial = 0

    @property
    def errors(self) -> int:
        return self.bad_lines + self.overlong + self.partial

    def feed(self, data: bytes) -> list[tuple[int, float]]:
        out = []
        buf = self._buf
        buf += data
        while True:
            nl = buf.find(b"\n")
            if nl < 0:
                if len(buf) > self.max_line + 1:  # +1: a trailing \r may still come
                    if self._synced and not self._overlong:
                        self.overlong += 1
                    self._overlong = True
                    buf.clear()
                break
            line = bytes(buf[:nl])
            del buf[:nl + 1]
            if not self._synced:
                self._synced = True
                self._overlong = False
                if line:
                    self.partial += 1
                continue
            if self._overlong:
                self._overlong = False
                continue
            if len(line) > self.max_line + 1:
                self.overlong += 1
                continue
            m = LINE.fullmatch(line)
            if m is None:
                self.bad_lines += 1
                continue
            value = float(m.group(2))
            if not math.isfinite(value):  # e.g. 1e999
                self.bad_lines += 1
                continue
            self.lines += 1
            out.append((int(m.group(1)), value))
        return out


class SerialSignalSensor(SignalSensor):
    """The signal module behind the SignalSensor port (see the module docstring)."""

    def __init__(self, path: str, clock: Clock | None = None, *, baud: int = 115200,
                 timeout: float = 1.0, max_line: int = 64, where: str | None = None):
        self.where = where or f"serial-sensor://{path}"
        self.path, self.baud = path, baud
        if not (timeout > 0 and max_line > 0):
            raise DeviceInitError(f"{self.where}: timeout and max_line must be > 0")
        self.clock = clock
        self.parser = SensorLineParser(max_line=max_line)
        self._lock = threading.Lock()
        self._latest: ModuleSignalSample | None = None
        self._new = False
        self.superseded = 0
        self._stamps: deque[int] = deque(maxlen=50)
        self._first = threading.Event()
        self._closing = threading.Event()
        self._closed = False
        self._io_error: str | None = None
        self._ser = open_serial(path, baud, self.where, write_timeout=None)
        self._reader = threading.Thread(target=self._read_loop, name=f"{self.where} reader", daemon=True)
        self._reader.start()
        if not self._first.wait(timeout):
            self.close()
            raise DeviceInitError(f"{self.where}: no valid line from the signal module on {path} within "
                                  f"{timeout:g} s (is it powered, and is {baud} baud right?)")

    @classmethod
    def from_url(cls, url: DeviceURL, clock: Clock | None = None, **_context) -> "SerialSignalSensor":
        return cls(url.path, clock, where=url.text, **cls.url_options(url))

    @classmethod
    def url_options(cls, url: DeviceURL) -> dict:
        """The URL's options, validated (DeviceInitError), before anything opens."""
        url.check_options(("baud", "timeout", "max_line"))
        baud = url.option("baud", 115200, int)
        if baud not in BAUDS:
            raise DeviceInitError(f"{url.text}: option baud={baud} must be one of {', '.join(map(str, BAUDS))}")
        return {"baud": baud, "timeout": url.number("timeout", 1.0, 0.0, 60.0),
                "max_line": int(url.number("max_line", 64, 8, 4096, int))}

    def _now(self) -> float:
        return self.clock.now() if self.clock is not None else time.monotonic()

    def read(self) -> ModuleSignalSample | None:
        """The newest sample not yet returned, or None; never waits."""
        if self._io_error is not None:
            raise DeviceIOError(f"{self.where}: serial link failed: {self._io_error}")
        with self._lock:
            if not self._new:
                return None
            self._new = False
            return self._latest

    def info(self) -> dict:
        """Port, baud, the measured sample rate (module clock) and the parser's counters."""
        with self._lock:
            stamps = list(self._stamps)
        rate = None
        if len(stamps) >= 2 and stamps[-1] > stamps[0]:
            rate = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1000.0)
        p = self.parser
        return {"device": self.where, "port": self.path, "baud": self.baud, "sample_rate_hz": rate,
                "samples": p.lines, "bad_lines": p.bad_lines, "overlong": p.overlong,
                "partial": p.partial, "superseded": self.superseded, "io_error": self._io_error}

    def close(self) -> None:
        """Stop the reader and close the port. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._closing.set()
        if self._reader is not threading.current_thread():
            self._reader.join(timeout=2.0)
        close_serial(self._ser)

    def _read_loop(self) -> None:
        while not self._closing.is_set():
            try:
                data = self._ser.read(self._ser.in_waiting or 1)
            except (serial.SerialException, OSError, TypeError) as exc:
                if not self._closing.is_set():
                    self._io_error = str(exc)
                return
            if not data:
                continue
            samples = self.parser.feed(data)
            if not samples:
                continue
            t = self._now()
            with self._lock:
                for time_ms, _ in samples:
                    if self._stamps and time_ms < self._stamps[-1]:
                        self._stamps.clear()  # the module rebooted or wrapped
                    self._stamps.append(time_ms)
                if self._new:
                    self.superseded += 1
                self.superseded += len(samples) - 1
                time_ms, value = samples[-1]
                self._latest = ModuleSignalSample(t, value, time_ms)
                self._new = True
            self._first.set()
