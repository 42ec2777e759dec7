"""Field-trial logs: a non-blocking MCAP writer fed by the control loop.

:class:`TrialLog` records what a robot saw and did during a trial into one MCAP file that
Foxglove, the ``mcap`` CLI and :mod:`qbot_runtime.logs.log_reader` can open. The control loop calls
:meth:`TrialLog.write` at up to a few kilohertz; that call only puts a tuple on a bounded
queue and returns. A daemon writer thread encodes and writes.

File layout
-----------
An MCAP file (https://mcap.dev/spec), profile ``""``, written with the ``mcap`` package:

* Header, then one Metadata record per entry of ``metadata`` (name -> {key: str}), then
  ``"software"`` holding at least ``start_unix_time`` (``repr(time.time())`` at open),
  ``start_clock`` (``clock()`` at open), ``qbot_runtime``, ``mcap``, ``python`` and ``platform``
  (keys the caller gave win, except the two start times). These are written and fsynced
  before :class:`TrialLog` returns, so even a log killed at once carries them.
* Chunks (``compression``: ``"zstd"`` by default; ``"lz4"`` or None) holding, per channel, one
  Channel record (message encoding ``json``) and, per schema, one Schema record (encoding
  ``jsonschema``), both on first use, then the messages. The schemas are those of
  :mod:`qbot_runtime.logs.schemas` (every field typed and described; ``/scene`` is Foxglove's
  ``foxglove.SceneUpdate``); a channel it does not know gets a permissive object schema
  titled with the channel. A message's ``log_time`` and ``publish_time`` are
  **UTC** nanoseconds: the caller's time ``t`` (its monotonic clock; ``t`` stays in the
  messages) mapped through the offset measured at open, ``round(t * 1e9) + round(unix_ref *
  1e9) - round(clock_ref * 1e9)`` (``round``, not ``int``: ``int`` truncates ``2.3 * 1e9`` to
  ``2299999999``), so logs of robots on several machines lie on one time axis as far as their
  clocks agree. A simulated log declares its ``epoch`` (the UTC time of its clock's 0);
  ``software.log_time`` is ``"utc"`` in every log written so.
* On :meth:`TrialLog.close`: a Metadata record ``"log_end"`` (``end_unix_time`` and the
  :class:`TrialLogCounters` fields), DataEnd, the summary (schemas, channels, statistics,
  chunk and metadata indexes) and the footer. MCAP indexes metadata in the summary, so the
  start records need not be repeated at the end.

JSON values
-----------
float, int, bool, str, None, lists/tuples and nested dicts as JSON; NaN and +-inf as ``null``
(JSON has no such numbers); bytes, bytearray and memoryview as lowercase hex strings; numpy
scalars and arrays through ``.tolist()``. A message that is not a mapping, holds anything else,
or has a time that is not a finite number >= 0 is dropped and counted in ``rejected``.
The dict is encoded later on the writer thread: hand over a dict you no longer mutate.

Durability and timing
---------------------
``mcap``'s Writer keeps messages in an open chunk until it exceeds ``chunk_size``, so flushing
the file alone would leave up to a whole chunk in memory. ``mcap`` >= 1.6 has a public
``Writer.flush()`` that ends the open chunk (when it holds a message), writes it and flushes
the stream; the writer thread calls it and then ``os.fsync`` at least every
``flush_interval`` seconds (measured with ``clock``) while messages arrive, and on
:meth:`TrialLog.flush`. A process killed with SIGKILL, or a power loss after the fsync, thus
loses at most the last ``flush_interval`` seconds plus the queue; the complete chunks before
are recovered by :func:`qbot_runtime.logs.log_reader.open_log`. Each flush ends a chunk, so chunks
are at most ``chunk_size`` bytes and at most about ``flush_interval`` seconds of data (smaller
chunks compress a little worse).

Threads and blocking
--------------------
:meth:`write` never blocks and never raises: with the queue full (``queue_size``) or the log
closed or failed, the message is dropped and counted. :meth:`flush` and :meth:`close` block
(the queue drains first). If writing fails (disk full, I/O error) the writer thread records
the error, drops what follows, and :meth:`flush` / :meth:`close` raise :class:`TrialLogError`.
"""

from __future__ import annotations

import json
import math
import os
import platform
import queue
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

from qbot_runtime import __version__ as _QBOT_VERSION
from qbot_runtime.errors import ConfigError, QbotError
from qbot_runtime.logs.schemas import schema_for

try:  # the mcap package is a dependency of the logging feature only
    import mcap
    from mcap.writer import CompressionType, Writer
except ImportError:  # pragma: no cover - reported when a TrialLog is made
    mcap = None
    CompressionType = Writer = None

__all__ = ["TrialLog", "TrialLogCounters", "TrialLogError", "RawJSON", "encode_message", "SOFTWARE",
           "LOG_END", "MESSAGE_ENCODING", "SCHEMA_ENCODING"]

SOFTWARE = "software"  #: name of the metadata record with the start times and versions
LOG_END = "log_end"  #: name of the metadata record written on close
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"

_COMPRESSION = {"zstd": "ZSTD", "lz4": "LZ4", None: "NONE", "none": "NONE"}


class RawJSON(bytes):
    """A message its writer already encoded as compact UTF-8 JSON (an object): written as it
    is, without a second encoding. For large messages built incrementally (``/path``)."""

    __slots__ = ()


class TrialLogError(QbotError):
    """Writing the trial log failed (the file could not be written or synced)."""


@dataclass(frozen=True)
class TrialLogCounters:
    """A snapshot of a :class:`TrialLog`'s counters.

    Attributes
    ----------
    queued : int
        Messages accepted by :meth:`TrialLog.write`.
    written : int
        Messages handed to the MCAP writer.
    dropped : int
        Messages refused by :meth:`TrialLog.write` (queue full, log closed or failed).
    rejected : int
        Queued messages that could not be encoded (see the module docstring).
    bytes : int
        JSON payload bytes of the written messages (before compression).
    file_bytes : int
        Size of the file at the last flush.
    flushes : int
        Chunk closes followed by an fsync (timed and requested).
    """

    queued: int = 0
    written: int = 0
    dropped: int = 0
    rejected: int = 0
    bytes: int = 0
    file_bytes: int = 0
    flushes: int = 0


# -- JSON encoding -----------------------------------------------------------------------------

def _default(obj):
    """``json.dumps`` hook for the types JSON lacks."""
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return bytes(obj).hex()
    tolist = getattr(obj, "tolist", None)  # numpy scalars and arrays
    if callable(tolist):
        return tolist()
    raise TypeError(f"cannot log a value of type {type(obj).__name__}")


def _finite(obj):
    """A copy of ``obj`` with non-finite floats replaced by None (the slow path)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, (str, int, type(None), bytes, bytearray, memoryview)):
        return obj
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return _finite(tolist())
    return obj  # left for _default to refuse


def encode_message(message: Mapping) -> bytes:
    """Compact UTF-8 JSON of one message, following the rules of the module docstring.

    Raises
    ------
    TypeError
        ``message`` is not a mapping or holds a value JSON cannot carry.
    ValueError
        ``message`` is circular.
    """
    if not isinstance(message, Mapping):
        raise TypeError(f"a log message must be a mapping, not {type(message).__name__}")
    try:
        text = json.dumps(message, allow_nan=False, default=_default, separators=(",", ":"))
    except ValueError:  # NaN/inf somewhere (or a circular message, refused again below)
        try:
            cleaned = _finite(message)
        except RecursionError:
            raise ValueError("circular log message") from None
        text = json.dumps(cleaned, allow_nan=False, default=_default, separators=(",", ":"))
    return text.encode("utf-8")


def _metadata_records(metadata, clock_now: float, unix_now: float) -> dict[str, dict[str, str]]:
    """Validate the caller's metadata and add the ``software`` record."""
    records: dict[str, dict[str, str]] = {}
    if metadata is not None:
        if not isinstance(metadata, Mapping):
            raise ConfigError("metadata must map record names to {key: text}", key="metadata")
        for name, data in metadata.items():
            if not isinstance(name, str) or not name:
                raise ConfigError(f"metadata record name {name!r} is not a non-empty string",
                                  key="metadata")
            if not isinstance(data, Mapping):
                raise ConfigError(f"metadata record {name!r} must map keys to text",
                                  key=f"metadata.{name}")
            rec = {}
            for k, v in data.items():
                if not isinstance(k, str):
                    raise ConfigError(f"metadata key {k!r} is not a string", key=f"metadata.{name}")
                if not isinstance(v, (str, int, float, bool)) and v is not None:
                    raise ConfigError(f"metadata value of {k!r} is a {type(v).__name__}, not text",
                                      key=f"metadata.{name}")
                rec[k] = v if isinstance(v, str) else repr(v) if isinstance(v, float) else str(v)
            records[name] = rec
    software = {
        "qbot_runtime": _QBOT_VERSION,
        "mcap": getattr(mcap, "__version__", None) or _mcap_version(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
    }
    software.update(records.get(SOFTWARE, {}))
    software["start_unix_time"] = repr(float(unix_now))
    software["start_clock"] = repr(float(clock_now))
    records[SOFTWARE] = software
    return records


def _mcap_version() -> str:
    try:
        from importlib.metadata import version
        return version("mcap")
    except Exception:  # pragma: no cover - metadata missing in odd installs
        return "unknown"


# -- the writer --------------------------------------------------------------------------------

class _Flush:
    """A flush request travelling through the queue behind the messages before it."""

    __slots__ = ("done",)

    def __init__(self):
        self.done = threading.Event()


_STOP = object()


class TrialLog:
    """A non-blocking MCAP trial log (see the module docstring for the file layout).

    Parameters
    ----------
    path : str or os.PathLike
        File to create (replaced if it exists); its folder must exist.
    metadata : dict of str to dict of str to str, optional
        MCAP metadata records written at the start, e.g. ``{"config": {"robot": yaml_text,
        "scenario": yaml_text}, "software": {"seed": "7"}}``. int/float/bool values are
        turned into text. The ``software`` record is completed by the log.
    flush_interval : float
        Seconds (of ``clock``) between chunk closes + fsync while messages arrive, > 0.
    chunk_size : int
        Uncompressed bytes after which a chunk is closed regardless of time.
    queue_size : int
        Messages the queue holds; beyond that :meth:`write` drops and counts.
    compression : {"zstd", "lz4", None}
        Chunk compression; both codecs come with the ``mcap`` package's dependencies
        (``zstandard``, ``lz4`` wheels), no system library is needed.
    clock : callable
        Monotonic seconds, used for the flush timer and (without ``epoch``) as the clock the
        callers' times are read on: ``start_clock`` and the UTC offset are measured at open.
    epoch : float, optional
        For simulated logs: the UTC time (Unix seconds) of the callers' time 0.

    Raises
    ------
    ConfigError
        Bad options or metadata, or the file cannot be created.
    """

    def __init__(self, path, *, metadata: dict[str, dict[str, str]] | None = None,
                 flush_interval: float = 0.5, chunk_size: int = 1 << 20,
                 queue_size: int = 100_000, compression: str | None = "zstd",
                 clock: Callable[[], float] = time.monotonic, epoch: float | None = None):
        if Writer is None:
            raise ConfigError("trial logs need the 'mcap' package (pip install 'mcap>=1.6')")
        if not hasattr(Writer, "flush"):
            raise ConfigError(f"trial logs need mcap >= 1.6 (Writer.flush); found {_mcap_version()}")
        if not (isinstance(flush_interval, (int, float)) and math.isfinite(flush_interval)
                and flush_interval > 0):
            raise ConfigError(f"flush_interval must be a positive number of seconds, got {flush_interval!r}")
        if not isinstance(chunk_size, int) or chunk_size < 1:
            raise ConfigError(f"chunk_size must be a positive int, got {chunk_size!r}")
        if not isinstance(queue_size, int) or queue_size < 1:
            raise ConfigError(f"queue_size must be a positive int, got {queue_size!r}")
        key = compression.lower() if isinstance(compression, str) else compression
        if key not in _COMPRESSION:
            raise ConfigError(f"compression must be 'zstd', 'lz4' or None, got {compression!r}")
        self.path = Path(path)
        self.flush_interval = float(flush_interval)
        self.compression = None if _COMPRESSION[key] == "NONE" else key
        self._clock = clock
        # log_time is UTC: the caller's time t maps to unix_ref + (t - clock_ref), in integer ns
        if epoch is None:  # t is this clock's: the offset is measured now
            clock_ref, unix_ref = clock(), time.time()
        else:  # t is a simulated time whose 0 is the declared epoch
            if isinstance(epoch, bool) or not (isinstance(epoch, (int, float)) and math.isfinite(epoch) and epoch >= 0):
                raise ConfigError(f"epoch must be a Unix time in seconds, got {epoch!r}")
            clock_ref, unix_ref = 0.0, float(epoch)
        self._offset_ns = round(unix_ref * 1e9) - round(clock_ref * 1e9)
        records = _metadata_records(metadata, clock_ref, unix_ref)
        records[SOFTWARE]["log_time"] = "utc"  # log_time = UTC ns; the messages' t is the clock's
        if epoch is not None:
            records[SOFTWARE]["simulated_epoch"] = repr(float(epoch))
        self.metadata = records
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise ConfigError(f"cannot create the log file: {exc.strerror or exc}",
                              source=str(self.path)) from None
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size,
                                  compression=getattr(CompressionType, _COMPRESSION[key]))
            self._writer.start()
            for name, data in records.items():
                self._writer.add_metadata(name, data)
            self._sync()
        except Exception as exc:
            try:
                self._file.close()  # flushes Python's buffer: fails again on a full device
            except OSError:
                pass
            reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
            raise ConfigError(f"cannot write the log file: {reason}", source=str(self.path)) from None
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._lock = threading.Lock()  # guards the counters touched by callers' threads
        self._queued = self._dropped = 0
        self._written = self._rejected = self._bytes = 0
        self._flushes = 0
        self._file_bytes = self._file.tell()
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._error: BaseException | None = None
        self.error_time: float | None = None  #: ``clock()`` when writing first failed
        self._closed = False
        self._close_lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name=f"trial-log:{self.path.name}",
                                        daemon=True)
        self._thread.start()

    # -- caller side ---------------------------------------------------------------------------
    def utc(self, t: float) -> float:
        """The UTC time (Unix seconds) of the caller's time ``t``: what ``log_time`` says."""
        return (round(float(t) * 1e9) + self._offset_ns) / 1e9

    def write(self, channel: str, t: float, message: dict) -> None:
        """Queue one message; returns at once, from any thread, never raises.

        Parameters
        ----------
        channel : str
            Topic, e.g. ``"/pose"``; its schema and channel are registered on first use.
        t : float
            Seconds of the loop's monotonic clock; log and publish time are ``round(t*1e9)`` ns.
        message : dict or RawJSON
            JSON-able fields (see the module docstring), or the message already encoded.
        """
        if self._closed or self._error is not None:
            with self._lock:
                self._dropped += 1
            return
        try:
            self._queue.put_nowait((channel, t, message))
        except queue.Full:
            with self._lock:
                self._dropped += 1
            return
        with self._lock:
            self._queued += 1

    def flush(self, timeout: float | None = None) -> None:
        """Block until everything queued before this call is in a closed chunk and fsynced.

        Parameters
        ----------
        timeout : float, optional
            Give up after this many seconds (``TrialLogError``); None waits as long as the
            writer thread lives.

        Raises
        ------
        TrialLogError
            The writer thread failed, or the timeout passed.
        """
        if self._closed:
            self._raise_if_failed()
            return
        req = _Flush()
        deadline = None if timeout is None else time.monotonic() + timeout
        self._put_blocking(req, deadline)
        while not req.done.wait(0.05):
            if not self._thread.is_alive():
                break
            if deadline is not None and time.monotonic() > deadline:
                raise TrialLogError(f"{self.path}: flush did not finish within {timeout} s")
        self._raise_if_failed()

    def close(self) -> None:
        """Drain the queue, write the summary and footer, close the file (idempotent).

        Raises
        ------
        TrialLogError
            Writing failed at some point; the file is closed anyway (without a footer when
            the failure came first).
        """
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
            self._put_blocking(_STOP, None)
            self._thread.join()
            while True:  # a write() that raced close() may have queued behind the stop
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if isinstance(item, _Flush):
                    item.done.set()
                elif item is not _STOP:
                    with self._lock:
                        self._dropped += 1
            try:
                if self._error is None:
                    try:
                        self._writer.flush()
                        self._writer.add_metadata(LOG_END, self._end_record())
                        self._writer.finish()
                        self._file.flush()
                        os.fsync(self._file.fileno())
                    except Exception as exc:
                        self._error = exc
            finally:
                try:
                    self._file.close()
                except OSError as exc:
                    self._error = self._error or exc
        self._raise_if_failed()

    @property
    def counters(self) -> TrialLogCounters:
        """A snapshot of the counters (see :class:`TrialLogCounters`)."""
        with self._lock:
            queued, dropped = self._queued, self._dropped
        return TrialLogCounters(queued=queued, written=self._written, dropped=dropped,
                                rejected=self._rejected, bytes=self._bytes,
                                file_bytes=self._file_bytes, flushes=self._flushes)

    @property
    def error(self) -> BaseException | None:
        """The write error that stopped the log (disk full, I/O error), or None; cheap to poll."""
        return self._error

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "TrialLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"TrialLog({str(self.path)!r}, closed={self._closed})"

    # -- internals -----------------------------------------------------------------------------
    def _put_blocking(self, item, deadline: float | None) -> None:
        while True:
            try:
                self._queue.put(item, timeout=0.05)
                return
            except queue.Full:
                if not self._thread.is_alive():
                    return  # nobody will read it; the caller sees the error or the dead thread
                if deadline is not None and time.monotonic() > deadline:
                    raise TrialLogError(f"{self.path}: the log queue stayed full") from None

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            raise TrialLogError(f"{self.path}: writing the log failed: {self._error}") from self._error

    def _end_record(self) -> dict[str, str]:
        rec = {k: str(v) for k, v in asdict(self.counters).items()}
        rec["end_unix_time"] = repr(time.time())
        return rec

    def _sync(self) -> None:
        """End the open chunk, flush Python's buffer and fsync (writer thread or __init__)."""
        self._writer.flush()
        os.fsync(self._file.fileno())
        self._file_bytes = self._file.tell()

    def _add(self, channel, t, message) -> None:
        try:
            if not isinstance(channel, str) or not channel:
                raise TypeError("channel must be a non-empty string")
            ns = round(float(t) * 1e9) + self._offset_ns  # ValueError/OverflowError for NaN/inf
            if ns < 0 or ns >= 1 << 64:
                raise ValueError("time outside 0 .. 2**64 ns")
            data = bytes(message) if isinstance(message, RawJSON) else encode_message(message)
        except (TypeError, ValueError, OverflowError, RecursionError):
            self._rejected += 1
            return
        cid = self._channels.get(channel)
        if cid is None:
            name, schema = schema_for(channel)
            sid = self._schemas.get(name)
            if sid is None:
                sid = self._schemas[name] = self._writer.register_schema(name, SCHEMA_ENCODING, schema)
            cid = self._writer.register_channel(channel, MESSAGE_ENCODING, sid)
            self._channels[channel] = cid
        self._writer.add_message(cid, log_time=ns, data=data, publish_time=ns)
        self._written += 1
        self._bytes += len(data)

    def _run(self) -> None:
        q, clock, interval = self._queue, self._clock, self.flush_interval
        last_flush = clock()
        dirty = False
        while True:
            timeout = max(0.0, last_flush + interval - clock()) if dirty else None
            try:
                item = q.get(timeout=timeout)
            except queue.Empty:
                item = None
            if item is _STOP:
                return
            try:
                if isinstance(item, _Flush):
                    if self._error is None:
                        self._sync()
                        self._flushes += 1
                    last_flush, dirty = clock(), False
                    item.done.set()
                    continue
                if item is not None:
                    if self._error is None:
                        self._add(*item)
                        dirty = True
                    else:
                        with self._lock:
                            self._dropped += 1
                if dirty and self._error is None and clock() - last_flush >= interval:
                    self._sync()
                    self._flushes += 1
                    last_flush, dirty = clock(), False
            except Exception as exc:  # disk full, I/O error: keep draining, report on flush/close
                self.error_time = clock()
                self._error = exc
                dirty = False
                if isinstance(item, _Flush):
                    item.done.set()
