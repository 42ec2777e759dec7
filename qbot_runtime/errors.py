"""Typed errors of the runtime (docs/design.md section 3).

Every error the project raises on purpose derives from :class:`QbotError`, so a caller
can catch one type at the top of a program and print a clean message. Drivers never let a
``struct.error`` or ``OSError`` escape untyped; they wrap it in one of these.
"""

from __future__ import annotations


class QbotError(Exception):
    """Root of every error raised by qbot-runtime on purpose."""


class ConfigError(QbotError):
    """A configuration file or a ``--set`` override is malformed.

    Raised before any device is opened. The message names the file, the dotted key and
    the reason, e.g. ``config/paper_case1.yaml: particle_filter.particles: must be > 0``.
    """

    def __init__(self, reason: str, *, source: str | None = None, key: str | None = None):
        self.source = source
        self.key = key
        self.reason = reason
        parts = [p for p in (source, key) if p]
        super().__init__(": ".join(parts + [reason]))


class DeviceInitError(QbotError):
    """A device named by a URL could not be opened or did not answer on open."""


class DeviceIOError(QbotError):
    """Reading from or writing to an open device failed."""


class DeviceTimeout(DeviceIOError, TimeoutError):
    """A device did not answer within its timeout (also a :class:`TimeoutError`, so code
    that handles the built-in timeouts handles it too)."""


class PacketError(QbotError):
    """A radio packet is malformed, oversize, unsigned, forged or replayed."""
