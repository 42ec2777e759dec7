"""Devices named by URL, resolved lazily to driver classes (docs/design.md section 2).

A robot config names each device by a URL, for example::

    xbee:///dev/ttyUSB0?baud=115200&mode=api2
    udp://239.255.42.100:15500?ttl=0&iface=127.0.0.1
    natnet://192.168.1.10?rigid_body=qbot1&up=y&multicast=239.255.42.99
    serial-sensor:///dev/ttyACM0?baud=115200
    create:///dev/ttyS0
    kobuki:///dev/ttyUSB0

:func:`open_device` parses the URL, looks the scheme up in :data:`SCHEMES` for the port
kind (``radio``, ``mocap``, ``sensor``, ``base``), imports the driver module on first use
(the way python-can resolves ``can.Bus(interface=...)`` and pyserial
``serial_for_url``), and calls the driver's ``from_url(url, **context)``. Other packages
can add schemes through the entry-point group ``qbot_runtime.devices`` with names
``KIND.SCHEME`` and values ``"module:Class"``. A scheme of :data:`SCHEMES` is always its
built-in driver (an entry point of the same name is not used), so the installed packages'
metadata is read only for a scheme that is not built in: that scan (``importlib.metadata``,
tens of milliseconds) stays off the path of ``qbot estop`` and of every built-in device.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass, field
from urllib.parse import parse_qsl, urlsplit

from .errors import ConfigError, DeviceInitError

SCHEMES: dict[str, dict[str, str]] = {
    "radio": {
        "xbee": "drivers.xbee:XBeeRadio",
        "udp": "drivers.udp_radio:UdpRadio",
    },
    "mocap": {
        "natnet": "drivers.natnet:NatNetMocap",
    },
    "sensor": {
        "serial-sensor": "drivers.serial_sensor:SerialSignalSensor",
    },
    "base": {
        "create": "drivers.create:CreateBase",
        "kobuki": "drivers.kobuki:KobukiBase",
    },
}


@dataclass(frozen=True)
class DeviceURL:
    """A parsed device URL: ``scheme://host:port/path?key=value&...``."""

    text: str
    scheme: str
    host: str
    port: int | None
    path: str
    options: dict[str, str] = field(default_factory=dict)

    def option(self, name: str, default=None, kind=str):
        """The option ``name`` converted by ``kind``; a bad value is a DeviceInitError."""
        if name not in self.options:
            return default
        raw = self.options[name]
        try:
            return kind(raw)
        except (TypeError, ValueError):
            raise DeviceInitError(f"{self.text}: option {name}={raw!r} is not a valid {kind.__name__}") from None

    def number(self, name: str, default, lo: float, hi: float, kind=float, *, lo_open: bool = True):
        """The option ``name`` as a finite number in ``(lo, hi]`` (``[lo, hi]`` with
        ``lo_open=False``); ``default`` when absent. DeviceInitError naming the URL, the
        option and the range otherwise (NaN and inf included)."""
        value = self.option(name, default, kind)
        if value is None:
            return None
        ok = math.isfinite(value) and (lo < value if lo_open else lo <= value) and value <= hi
        if not ok:
            left = "(" if lo_open else "["
            raise DeviceInitError(f"{self.text}: option {name}={self.options.get(name, value)} "
                                  f"must be a number in {left}{lo:g}, {hi:g}]")
        return value

    def check_options(self, known) -> None:
        """DeviceInitError if the URL has an option not in ``known`` (a typo must not be ignored)."""
        unknown = sorted(set(self.options) - set(known))
        if unknown:
            raise DeviceInitError(f"{self.text}: unknown option(s) {', '.join(unknown)} "
                                  f"(known: {', '.join(sorted(known))})")


def parse_url(text: str) -> DeviceURL:
    if not isinstance(text, str) or "://" not in text:
        raise ConfigError(f"not a device URL (scheme://...): {text!r}")
    parts = urlsplit(text)
    try:
        port = parts.port
    except ValueError:
        raise ConfigError(f"bad port in device URL {text!r}") from None
    return DeviceURL(text, parts.scheme.lower(), parts.hostname or "", port, parts.path,
                     dict(parse_qsl(parts.query, keep_blank_values=True)))


def _entry_points(kind: str) -> dict[str, str]:
    from importlib.metadata import entry_points

    out = {}
    for ep in entry_points(group="qbot_runtime.devices"):
        k, _, scheme = ep.name.partition(".")
        if k == kind:
            out[scheme] = ep.value
    return out


def driver_class(kind: str, scheme: str):
    """The driver class registered for ``scheme`` under the port ``kind``: the built-in one
    of :data:`SCHEMES`, else the entry point ``KIND.SCHEME`` of an installed package."""
    if kind not in SCHEMES:
        raise ConfigError(f"unknown device kind {kind!r} (known: {', '.join(SCHEMES)})")
    target = SCHEMES[kind].get(scheme)
    if target is None:  # not built in: only now ask the installed packages
        added = _entry_points(kind)
        target = added.get(scheme)
        if target is None:
            known = sorted({*SCHEMES[kind], *added})
            raise ConfigError(f"unknown {kind} URL scheme {scheme!r} (known: {', '.join(known)})")
    module, _, attr = target.partition(":")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise DeviceInitError(f"the {scheme}:// {kind} driver cannot be loaded: {exc}") from None


def open_device(kind: str, url: str, **context):
    """Open the device at ``url`` as a port of ``kind``; context goes to ``from_url``."""
    parsed = parse_url(url)
    return driver_class(kind, parsed.scheme).from_url(parsed, **context)


def open_base(url: str, scenario, clock=None):
    """The motor base of ``url`` as ``qbot run`` opens it: behind its guard process
    (:mod:`drivers.base_guard`) when the scenario's ``failsafe.guard`` is on."""
    fs = scenario.failsafe
    if fs.guard:
        from .registry import resolve

        return resolve("base.guard").from_url(parse_url(url), robot_model=scenario.robot_model, clock=clock,
                                              timeout=fs.guard_timeout)
    return open_device("base", url, robot_model=scenario.robot_model, clock=clock)
