"""Devices that come back: a lost device is closed and reopened with back-off.

A USB serial adapter that re-enumerates, a radio unplugged and plugged in again, a network
interface that goes down for a moment: normal events in a lab, which must not end a run.
:class:`Reopening` wraps one open port. While the device works, every call goes straight
to it. The first :class:`~qbot_runtime.errors.DeviceIOError` a call raises marks the
device *lost*: the call returns what "nothing new" means for that port (no pose, no
sample, no frames; a command is dropped), the broken device is closed in a background
thread, and the same thread tries to open it again after ``backoff`` s, doubling the wait
after every failed try up to ``backoff_max`` (0.25 s by default: a device replugged within
2 s is back before a HOLD turns into a STOP, and a failed open of a missing device costs
next to nothing; ``retry_failed`` is reported for tries 1, 2, 4, 8, ...). When a try succeeds the new device takes the
old one's place and calls reach it again.

Every loss and every reopening is reported to ``on_event(kind, event, detail)`` (from
whichever thread saw it), which the runtime turns into ``/failsafe`` log records; the
failsafe reads :attr:`Reopening.lost` each tick (HOLD for the sensor and the radio, STOP for
the base; a lost mocap has no pose and reaches STOP by its timeout).

No I/O of its own and no knowledge of any driver: ``opener`` is a callable that returns an
open port (``lambda: open_device(kind, url, ...)``).
"""

from __future__ import annotations

import inspect
import threading
from typing import Callable

from qbot_runtime.errors import DeviceIOError, QbotError
from qbot_runtime.ports import Mocap, MotorBase, PoseSample, Radio, RadioMeta, SignalSample, SignalSensor, WheelSpeeds

EventSink = Callable[[str, str, str], None]


class Reopening:
    """One device kind, reopened with back-off when it fails (see the module docstring).

    Parameters
    ----------
    kind
        ``"radio"``, ``"mocap"``, ``"sensor"`` or ``"base"`` (names in events).
    device
        The open device.
    opener
        Opens a new one; may raise any :class:`~qbot_runtime.errors.QbotError`.
    backoff, backoff_max
        First wait and longest wait between tries, s.
    on_event
        ``on_event(kind, event, detail)`` with event ``"lost"``, ``"reopened"`` or
        ``"retry_failed"``.
    """

    def __init__(self, kind: str, device, opener: Callable[[], object], *, backoff: float = 0.1,
                 backoff_max: float = 5.0, on_event: EventSink | None = None):
        self.kind = kind
        self._dev = device
        self._opener = opener
        self.backoff, self.backoff_max = float(backoff), float(backoff_max)
        self.on_event = on_event
        self.lost = False
        self.reason: str | None = None
        self.losses = 0
        self.reopens = 0
        self.tries = 0
        self._closed = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    @property
    def device(self):
        """The open device, or None while lost."""
        return None if self.lost else self._dev

    def _event(self, event: str, detail: str) -> None:
        sink = self.on_event
        if sink is not None:
            try:
                sink(self.kind, event, detail)
            except Exception:  # noqa: BLE001 - reporting must never break the device path
                pass

    def _call(self, name: str, default, *args):
        if self.lost:
            return default
        dev = self._dev
        try:
            return getattr(dev, name)(*args)
        except DeviceIOError as exc:
            self.fail(str(exc), dev)
            return default

    def fail(self, reason: str, dev=None) -> None:
        """Mark the device lost (once) and start reopening it."""
        with self._lock:
            if self.lost or self._closed.is_set() or (dev is not None and dev is not self._dev):
                return
            self.lost, self.reason = True, reason
            self.losses += 1
            broken = self._dev
            self._thread = threading.Thread(target=self._reopen, args=(broken,), name=f"reopen {self.kind}",
                                            daemon=True)
        self._event("lost", reason)
        self._thread.start()

    def _reopen(self, broken) -> None:
        try:
            broken.close()
        except Exception:  # noqa: BLE001 - it is broken; closing is best effort
            pass
        wait = self.backoff
        while not self._closed.wait(wait):
            self.tries += 1
            try:
                dev = self._opener()
            except QbotError as exc:
                wait = min(2 * wait, self.backoff_max)
                if self.tries & (self.tries - 1) == 0:  # tries 1, 2, 4, 8, ...: a long loss is not a flood of records
                    self._event("retry_failed", f"try {self.tries}: {exc} (next try in {wait:g} s)")
                continue
            with self._lock:
                if self._closed.is_set():
                    closing = dev
                else:
                    closing = None
                    self._dev, self.lost, self.reason = dev, False, None
                    self.reopens += 1
            if closing is not None:
                try:
                    closing.close()
                except Exception:  # noqa: BLE001
                    pass
                return
            self._event("reopened", f"after {self.tries} tr{'y' if self.tries == 1 else 'ies'}")
            self.tries = 0
            return

    def close(self) -> None:
        """Close the device (or stop trying to reopen it). Idempotent."""
        self._closed.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)
        with self._lock:
            dev, lost = self._dev, self.lost
        if not lost:
            dev.close()

    def info(self) -> dict:
        """The device's own report, and how often it was lost and reopened."""
        dev = self._dev
        out = dict(dev.info()) if hasattr(dev, "info") else {}
        out.update(lost=self.lost, losses=self.losses, reopens=self.reopens)
        return out

    def __getattr__(self, name):
        # counters, info() and driver-specific attributes of the current device
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self._dev, name)


class ReopeningMocap(Reopening, Mocap):
    def latest(self) -> PoseSample | None:
        return self._call("latest", None)


class ReopeningSensor(Reopening, SignalSensor):
    def read(self) -> SignalSample | None:
        return self._call("read", None)


class ReopeningRadio(Reopening, Radio):
    def send(self, payload: bytes) -> None:
        self._call("send", None, payload)

    def poll(self, limit: int | None = None) -> list[tuple[bytes, RadioMeta]]:
        """The device's frames; ``limit`` is passed on to a radio whose poll takes one, so a
        flood stays queued in (and is dropped and counted by) the driver."""
        dev = self._dev
        cached = getattr(self, "_limit_cache", None)
        if cached is None or cached[0] is not dev:  # once per (re)opened device: inspect is slow
            cached = self._limit_cache = (dev, _takes_limit(dev))
        if limit is None or not cached[1]:
            return self._call("poll", [])
        return self._call("poll", [], limit)

    @property
    def max_payload(self) -> int:
        return self._dev.max_payload

    @property
    def counters(self):
        return self._dev.counters


def _takes_limit(radio) -> bool:
    try:
        return "limit" in inspect.signature(radio.poll).parameters
    except (TypeError, ValueError):
        return False


class ReopeningBase(Reopening, MotorBase):
    def command(self, tau_left: float, tau_right: float) -> None:
        self._call("command", None, tau_left, tau_right)

    def brake(self, decel: float) -> None:
        self._call("brake", None, decel)

    def stop(self) -> None:
        self._call("stop", None)

    def wheel_speeds(self) -> WheelSpeeds | None:
        return self._call("wheel_speeds", None)

    def rearm(self) -> None:
        if not self.lost and hasattr(self._dev, "rearm"):
            self._call("rearm", None)

    def feedback_age(self, now: float) -> float | None:
        """Seconds since the base last reported (None if it cannot tell, or while lost)."""
        if self.lost:
            return None
        fn = getattr(self._dev, "feedback_age", None)
        return None if fn is None else fn(now)


WRAPPERS = {"mocap": ReopeningMocap, "sensor": ReopeningSensor, "radio": ReopeningRadio, "base": ReopeningBase}


def wrap(kind: str, device, opener, **kw) -> Reopening:
    """The :class:`Reopening` port of ``kind`` around ``device``."""
    return WRAPPERS[kind](kind, device, opener, **kw)

