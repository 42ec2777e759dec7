"""Reading field-trial logs: indexed reading, recovery of cut files, ``qbot log info``.

Export to other formats is :mod:`qbot_runtime.logs.export`.

The logs are the MCAP files of :class:`qbot_runtime.logs.trial_log.TrialLog` (JSON messages, one
JSON-schema per channel, metadata records). :func:`open_log` reads any such file:

Complete file (footer and trailing magic present)
    Read through its summary with ``mcap``'s indexed reader (``SeekingReader``); message
    counts, times and metadata come from the summary without scanning the data.
Cut file (no footer: the writer was killed, lost power, or is still writing)
    Read sequentially, record by record, each record parsed by ``mcap.stream_reader
    .StreamReader`` with CRC checks: every message of every complete chunk is recovered and
    the scan stops quietly at the truncated tail. A record that fails (bad CRC, bad length,
    undecodable) is skipped by searching forward for the next chunk whose CRC checks out, so
    the good chunks around damaged bytes are still delivered. Nothing raises for a bad tail.

Messages come out in the order they were written (which is log-time order when one clock
feeds the writer), as ``(channel, t_seconds, dict)`` with ``t_seconds = log_time / 1e9``;
the same order for a complete and a recovered file.

Errors are :class:`~qbot_runtime.errors.ConfigError` (a :class:`QbotError`) with one clear
message: a missing/unreadable/non-MCAP path, an unknown format, an unknown channel.
"""

from __future__ import annotations

import io
import json
import mmap
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from qbot_runtime.errors import ConfigError
from qbot_runtime.logs.trial_log import LOG_END, SOFTWARE

try:
    from mcap.exceptions import EndOfFile
    from mcap.reader import SeekingReader
    from mcap.records import Channel, Footer, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
except ImportError:  # pragma: no cover - reported by open_log
    StreamReader = None

__all__ = ["LogFile", "open_log", "log_info", "format_info"]

MAGIC = b"\x89MCAP0\r\n"
_OP_CHUNK = 0x06
_HDR = struct.Struct("<BQ")  # record opcode, record length
_MAX_CHUNK_UNCOMPRESSED = 1 << 30  # a larger claimed size is damage, not data


# -- the recovery scan -------------------------------------------------------------------------

@dataclass
class _ScanStats:
    counts: dict[str, int] = field(default_factory=dict)
    schemas: dict[str, object] = field(default_factory=dict)  #: topic -> parsed JSON Schema (or None)
    start_ns: int | None = None
    end_ns: int | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    good_end: int = len(MAGIC)  # end offset of the last record read
    tail_bytes: int = 0  # bytes after the last readable record that could not be read
    skipped_bytes: int = 0  # damaged bytes skipped between readable records
    bad_records: int = 0  # damaged regions skipped
    orphans: int = 0  # messages whose channel record was lost
    footer: bool = False


def _parse_record(buf) -> list | None:
    """The records in one whole record's bytes (a chunk gives its inner records), or None."""
    reader = StreamReader(io.BytesIO(buf), skip_magic=True, validate_crcs=True)
    out = []
    try:
        for rec in reader.records:
            out.append(rec)
    except EndOfFile:
        pass  # end of this one record (also where a footer looks for the trailing magic)
    except Exception:  # bad CRC, garbage lengths, bad compression, bad UTF-8, ...
        return None
    return out or None


def _plausible_chunk(mm, q: int, size: int) -> int | None:
    """End offset of a CRC-checked chunk record starting at ``q``, or None."""
    if q + _HDR.size > size:
        return None
    _op, length = _HDR.unpack_from(mm, q)
    end = q + _HDR.size + length
    if length < 40 or end > size:
        return None
    # message_start, message_end, uncompressed_size, uncompressed_crc follow the header
    _t0, _t1, usize, crc = struct.unpack_from("<QQQI", mm, q + _HDR.size)
    if crc == 0 or usize > _MAX_CHUNK_UNCOMPRESSED:
        return None  # unchecked or absurd: not a sync point
    recs = _parse_record(mm[q:end])
    return end if recs is not None else None


def _resync(mm, pos: int, size: int) -> int | None:
    """Offset of the next good chunk after ``pos``, or None."""
    q = pos + 1
    while True:
        q = mm.find(bytes([_OP_CHUNK]), q, size)
        if q < 0:
            return None
        if _plausible_chunk(mm, q, size) is not None:
            return q
        q += 1


def _scan(path: Path, size: int, stats: _ScanStats, topics: set[str] | None = None
          ) -> Iterator[tuple[str, int, bytes]]:
    """Yield ``(topic, log_time_ns, data)`` of every recoverable message, filling ``stats``."""
    channels: dict[int, str] = {}
    schemas: dict[int, object] = {}
    with open(path, "rb") as f:
        if size <= len(MAGIC):
            return
        with mmap.mmap(f.fileno(), size, access=mmap.ACCESS_READ) as mm:
            pos = len(MAGIC)
            while pos < size:
                recs = None
                if pos + _HDR.size <= size:
                    _op, length = _HDR.unpack_from(mm, pos)
                    end = pos + _HDR.size + length
                    if end <= size:
                        recs = _parse_record(mm[pos:end])
                if recs is None:
                    nxt = _resync(mm, pos, size)
                    if nxt is None:
                        stats.tail_bytes = size - pos
                        return
                    stats.skipped_bytes += nxt - pos
                    stats.bad_records += 1
                    pos = nxt
                    continue
                for rec in recs:
                    if isinstance(rec, Message):
                        topic = channels.get(rec.channel_id)
                        if topic is None:
                            stats.orphans += 1
                            continue
                        stats.counts[topic] = stats.counts.get(topic, 0) + 1
                        t = rec.log_time
                        stats.start_ns = t if stats.start_ns is None else min(stats.start_ns, t)
                        stats.end_ns = t if stats.end_ns is None else max(stats.end_ns, t)
                        if topics is None or topic in topics:
                            yield topic, t, rec.data
                    elif isinstance(rec, Channel):
                        channels[rec.id] = rec.topic
                        stats.counts.setdefault(rec.topic, 0)
                        stats.schemas.setdefault(rec.topic, schemas.get(rec.schema_id))
                    elif isinstance(rec, Schema):
                        schemas[rec.id] = _parse_schema(rec.encoding, rec.data)
                    elif isinstance(rec, Metadata):
                        stats.metadata[rec.name] = dict(rec.metadata)
                    elif isinstance(rec, Footer):
                        stats.footer = True
                pos = end
                stats.good_end = end
                if stats.footer:
                    return


# -- the log file ------------------------------------------------------------------------------

def _check_path(path) -> tuple[Path, int]:
    if StreamReader is None:
        raise ConfigError("reading trial logs needs the 'mcap' package (pip install 'mcap>=1.6')")
    p = Path(path)
    if not p.exists():
        raise ConfigError("no such log file", source=str(p))
    if not p.is_file():
        raise ConfigError("not a file", source=str(p))
    try:
        with open(p, "rb") as f:
            head = f.read(len(MAGIC))
            size = os.fstat(f.fileno()).st_size
    except OSError as exc:
        raise ConfigError(f"cannot read the log: {exc.strerror or exc}", source=str(p)) from None
    if size == 0:
        raise ConfigError("empty file, not an MCAP log", source=str(p))
    if head != MAGIC[: len(head)] or len(head) < len(MAGIC):
        raise ConfigError("not an MCAP file (bad magic)", source=str(p))
    return p, size


def _parse_schema(encoding: str, data: bytes):
    """A channel's JSON Schema as a dict (None for another encoding or bad JSON)."""
    if encoding != "jsonschema":
        return None
    return _decode(data)


def _decode(data: bytes):
    try:
        obj = json.loads(data)
    except (ValueError, UnicodeDecodeError):
        return None
    return obj if isinstance(obj, dict) else None


class LogFile:
    """One trial log opened for reading (see the module docstring).

    Do not construct directly; use :func:`open_log`.

    Attributes
    ----------
    path : pathlib.Path
    file_bytes : int
        Size of the file when it was opened (a file still being written is read up to there).
    complete : bool
        True when the footer is present (the writer closed the file).
    metadata : dict of str to dict of str to str
        The metadata records by name.
    channels : dict of str to int
        Message count per channel, in first-seen order.
    schemas : dict of str to dict or None
        Each channel's JSON Schema (None when the log has none for it or it is not JSON
        Schema); the exports name their columns from it.
    start_time, end_time : float or None
        First and last message time, seconds (None when there is no message).
    recovered_messages : int
        Messages readable in the file (for a complete file, all of them).
    unreadable_tail_bytes : int
        Bytes at the end that could not be read (0 for a complete file).
    skipped_bytes, damaged_regions, orphan_messages : int
        Damage skipped in the middle of a cut file (normally 0).
    undecodable_messages : int
        Messages whose JSON did not decode to an object; updated as :meth:`messages` runs.
    """

    def __init__(self, path: Path, size: int):
        self.path, self.file_bytes = path, size
        self.undecodable_messages = 0
        self._summary = None
        self._stats = _ScanStats()
        if not self._try_indexed():
            for _ in _scan(path, size, self._stats):
                pass
            self.complete = self._stats.footer
        st = self._stats
        self.channels = dict(st.counts)
        self.schemas = {t: st.schemas.get(t) for t in self.channels}
        self.metadata = st.metadata
        self.start_time = None if st.start_ns is None else st.start_ns / 1e9
        self.end_time = None if st.end_ns is None else st.end_ns / 1e9
        self.recovered_messages = sum(self.channels.values())
        self.unreadable_tail_bytes = st.tail_bytes
        self.skipped_bytes, self.damaged_regions = st.skipped_bytes, st.bad_records
        self.orphan_messages = st.orphans

    def _try_indexed(self) -> bool:
        """Read counts, times and metadata from the summary; False when there is none."""
        if self.file_bytes < 2 * len(MAGIC) + 9:
            return False
        try:
            with open(self.path, "rb") as f:
                f.seek(self.file_bytes - len(MAGIC))
                if f.read(len(MAGIC)) != MAGIC:
                    return False
                f.seek(0)
                reader = SeekingReader(f, validate_crcs=True)
                summary = reader.get_summary()
                if summary is None or summary.statistics is None:
                    return False
                metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        except Exception:  # a damaged footer or summary: fall back to the scan
            return False
        stats = summary.statistics
        st = self._stats
        for cid in sorted(summary.channels):
            channel = summary.channels[cid]
            topic = channel.topic
            st.counts[topic] = st.counts.get(topic, 0) + stats.channel_message_counts.get(cid, 0)
            schema = summary.schemas.get(channel.schema_id)
            if schema is not None:
                st.schemas.setdefault(topic, _parse_schema(schema.encoding, schema.data))
        if stats.message_count:
            st.start_ns, st.end_ns = stats.message_start_time, stats.message_end_time
        st.metadata = metadata
        st.good_end = self.file_bytes
        st.footer = True
        self._summary = summary
        self.complete = True
        return True

    # -- messages ------------------------------------------------------------------------------
    def _topics(self, channels) -> set[str] | None:
        if channels is None:
            return None
        if isinstance(channels, str):
            channels = [c for c in channels.split(",") if c]
        wanted = list(channels)
        unknown = [c for c in wanted if c not in self.channels]
        if unknown:
            known = ", ".join(self.channels) or "none"
            raise ConfigError(f"unknown channel {', '.join(map(repr, unknown))} (channels: {known})",
                              source=str(self.path))
        return set(wanted)

    def messages(self, channels: Iterable[str] | str | None = None
                 ) -> Iterator[tuple[str, float, dict]]:
        """Iterate ``(channel, t_seconds, message)`` in the order written.

        Parameters
        ----------
        channels : iterable of str or str, optional
            Only these channels (a string may list them comma-separated). None: all.

        Raises
        ------
        ConfigError
            A channel the log does not have (raised at the call, before iterating).
        """
        topics = self._topics(channels)
        return self._messages(topics)

    def raw_messages(self, channels: Iterable[str] | str | None = None) -> Iterator[tuple[str, int, bytes]]:
        """Iterate ``(channel, log_time_ns, message bytes)`` in the order written, undecoded."""
        return self._raw(self._topics(channels))

    def _messages(self, topics):
        for topic, ns, data in self._raw(topics):
            obj = _decode(data)
            if obj is None:
                self.undecodable_messages += 1
                continue
            yield topic, ns / 1e9, obj

    def _raw(self, topics) -> Iterator[tuple[str, int, bytes]]:
        done = 0
        if self._summary is not None:
            try:
                with open(self.path, "rb") as f:
                    reader = SeekingReader(f, validate_crcs=True)
                    for _schema, channel, msg in reader.iter_messages(
                            topics=None if topics is None else sorted(topics),
                            log_time_order=False):
                        yield channel.topic, msg.log_time, msg.data
                        done += 1
                return
            except Exception:
                pass  # a damaged chunk in a complete file: the scan below skips it
        skip = done
        for item in _scan(self.path, self.file_bytes, _ScanStats(), topics):
            if skip:
                skip -= 1
                continue
            yield item

    # -- summary -------------------------------------------------------------------------------
    def summary(self) -> dict:
        """What :func:`log_info` returns for this file."""
        duration = 0.0 if self.start_time is None else self.end_time - self.start_time
        info = {
            "path": str(self.path),
            "file_bytes": self.file_bytes,
            "complete": self.complete,
            "channels": dict(self.channels),
            "messages": self.recovered_messages,
            "start_time": self.start_time,
            "end_time": self.end_time,
            "duration": duration,
            "metadata": list(self.metadata),
            "software": dict(self.metadata.get(SOFTWARE, {})),
            "log_end": dict(self.metadata.get(LOG_END, {})) or None,
            "recovered": None,
        }
        if not self.complete:
            info["recovered"] = {
                "messages": self.recovered_messages,
                "start_time": self.start_time,
                "end_time": self.end_time,
                "span": duration,
                "readable_bytes": self._stats.good_end,
                "unreadable_tail_bytes": self.unreadable_tail_bytes,
                "skipped_bytes": self.skipped_bytes,
                "damaged_regions": self.damaged_regions,
                "orphan_messages": self.orphan_messages,
            }
        return info

    def __enter__(self) -> "LogFile":
        return self

    def __exit__(self, *exc) -> None:
        return None

    def __repr__(self) -> str:
        return (f"LogFile({str(self.path)!r}, complete={self.complete}, "
                f"messages={self.recovered_messages})")


def open_log(path) -> LogFile:
    """Open a trial log for reading, complete or cut.

    Raises
    ------
    ConfigError
        The path does not exist, is not a file, cannot be read, or is not an MCAP file.
    """
    p, size = _check_path(path)
    return LogFile(p, size)


# -- info --------------------------------------------------------------------------------------

def log_info(path) -> dict:
    """A summary of a log: channels and counts, times, metadata names, completeness.

    Returns
    -------
    dict
        ``path``, ``file_bytes``, ``complete``, ``channels`` (name -> messages), ``messages``,
        ``start_time``, ``end_time`` (s or None), ``duration`` (s), ``metadata`` (record
        names), ``software`` and ``log_end`` (those records' contents; ``log_end`` None when
        absent), and ``recovered``: None for a complete file, else ``messages``,
        ``start_time``, ``end_time``, ``span``, ``readable_bytes``,
        ``unreadable_tail_bytes``, ``skipped_bytes``, ``damaged_regions``,
        ``orphan_messages``.
    """
    return open_log(path).summary()


def _t(x: float | None) -> str:
    """A log time: UTC as ISO 8601 (times after 2001 are UTC seconds), else seconds."""
    if x is None:
        return "-"
    if x > 1e9:
        import datetime

        return datetime.datetime.fromtimestamp(x, datetime.timezone.utc).isoformat(timespec="milliseconds")
    return f"{x:.3f} s"


def format_info(info: dict) -> str:
    """The text ``qbot log info`` prints for :func:`log_info`'s dict."""
    lines = [f"file       {info['path']} ({info['file_bytes']:,} bytes)"]
    rec = info.get("recovered")
    if info["complete"]:
        lines.append("status     complete (footer and index present)")
    else:
        lines.append("status     CUT: no footer (writer killed or still writing)")
        lines.append(f"recovered  {rec['messages']:,} messages spanning {rec['span']:.3f} s "
                     f"({_t(rec['start_time'])} .. {_t(rec['end_time'])})")
        lines.append(f"unreadable {rec['unreadable_tail_bytes']:,} bytes at the tail")
        if rec["damaged_regions"]:
            lines.append(f"damaged    {rec['damaged_regions']} region(s), "
                         f"{rec['skipped_bytes']:,} bytes skipped")
        if rec["orphan_messages"]:
            lines.append(f"orphans    {rec['orphan_messages']:,} messages of lost channels")
    lines.append(f"time       {_t(info['start_time'])} .. {_t(info['end_time'])} "
                 f"(duration {info['duration']:.3f} s)")
    lines.append(f"messages   {info['messages']:,} on {len(info['channels'])} channel(s)")
    width = max((len(c) for c in info["channels"]), default=0)
    for name, n in info["channels"].items():
        lines.append(f"  {name:<{width}}  {n:>10,}")
    lines.append(f"metadata   {', '.join(info['metadata']) or '-'}")
    end = info.get("log_end")
    if end and "dropped" in end:
        lines.append(f"writer     dropped {end['dropped']}, rejected {end.get('rejected', '?')}, "
                     f"flushes {end.get('flushes', '?')}")
    return "\n".join(lines)
