"""Reading field-trial logs: indexed reading, recovery of cut files, info and export.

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

Export formats (:func:`export`)
-------------------------------
``csv``
    Folder ``out`` with one file per channel, named from the topic (``/radio/tx`` ->
    ``radio.tx.csv``). First column ``log_time`` (seconds, ``repr`` precision), then the
    flattened message fields in first-seen order: nested keys joined with ``.``, list items
    by index (``pos.0``, ``pos.1``); a field a message lacks (or null) is an empty cell.
``parquet``
    The same tables, one ``.parquet`` file per channel (needs ``pyarrow``: the ``parquet``
    extra). Column types: bool, int64, float64 (ints mixed with floats too) or string
    (anything mixed); nulls allowed everywhere.
``tlog``
    One file ``out`` of the radio traffic (channels ``/radio/tx`` and ``/radio/rx``, whose
    messages carry the packet as a hex string in field ``raw``), as MAVLink tools expect it:
    each record is an 8-byte big-endian count of microseconds since the Unix epoch followed by
    the packet bytes. Epoch time = ``software.start_unix_time`` + (t - the log's first message
    time), computed in integer microseconds.

Errors are :class:`~qbot_runtime.errors.ConfigError` (a :class:`QbotError`) with one clear
message: a missing/unreadable/non-MCAP path, an unknown format, an unknown channel.
"""

from __future__ import annotations

import csv
import io
import json
import math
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
    from mcap.records import Channel, Footer, Message, Metadata
    from mcap.stream_reader import StreamReader
except ImportError:  # pragma: no cover - reported by open_log
    StreamReader = None

__all__ = ["LogFile", "open_log", "log_info", "format_info", "export", "format_export",
           "ExportResult", "FORMATS", "RADIO_CHANNELS", "tlog_start_us"]

MAGIC = b"\x89MCAP0\r\n"
FORMATS = ("csv", "parquet", "tlog")
RADIO_CHANNELS = ("/radio/tx", "/radio/rx")
_OP_CHUNK = 0x06
_HDR = struct.Struct("<BQ")  # record opcode, record length
_MAX_CHUNK_UNCOMPRESSED = 1 << 30  # a larger claimed size is damage, not data
_BATCH = 8192  # rows per parquet record batch


# -- the recovery scan -------------------------------------------------------------------------

@dataclass
class _ScanStats:
    counts: dict[str, int] = field(default_factory=dict)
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
            topic = summary.channels[cid].topic
            st.counts[topic] = st.counts.get(topic, 0) + stats.channel_message_counts.get(cid, 0)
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
    return "-" if x is None else f"{x:.3f} s"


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


# -- export ------------------------------------------------------------------------------------

@dataclass
class ExportResult:
    """What :func:`export` wrote.

    Attributes
    ----------
    fmt : str
    out : pathlib.Path
        The folder (csv, parquet) or file (tlog) written.
    files : dict of str to pathlib.Path
        Channel -> file (for tlog every channel maps to the one file).
    rows : dict of str to int
        Channel -> rows (tlog: packets) written.
    skipped : int
        Messages left out (tlog: no valid hex ``raw`` field).
    complete : bool
        Whether the source log was complete.
    """

    fmt: str
    out: Path
    files: dict[str, Path]
    rows: dict[str, int]
    skipped: int = 0
    complete: bool = True


def format_export(result: ExportResult) -> str:
    """The text ``qbot log export`` prints for an :class:`ExportResult`."""
    lines = [f"wrote {result.fmt} to {result.out}"
             + ("" if result.complete else " (from a cut log: recovered messages only)")]
    for ch, n in result.rows.items():
        lines.append(f"  {ch}: {n:,} {'packets' if result.fmt == 'tlog' else 'rows'}"
                     + ("" if result.fmt == "tlog" else f" -> {result.files[ch].name}"))
    if result.skipped:
        lines.append(f"  skipped {result.skipped:,} messages without a valid 'raw' hex field")
    return "\n".join(lines)


def _flatten(obj, prefix: str, out: dict) -> None:
    if isinstance(obj, dict):
        for k, v in obj.items():
            _flatten(v, f"{prefix}.{k}" if prefix else str(k), out)
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _flatten(v, f"{prefix}.{i}" if prefix else str(i), out)
    else:
        out[prefix] = obj


def _file_stem(channel: str, used: set[str]) -> str:
    parts = [p for p in channel.split("/") if p]
    safe = ".".join("".join(c if c.isalnum() or c in "-_" else "_" for c in p) for p in parts)
    stem = safe or "root"
    base, n = stem, 2
    while stem in used:
        stem, n = f"{base}~{n}", n + 1
    used.add(stem)
    return stem


_KIND_ORDER = ("bool", "int", "float", "str")


def _kind(v) -> str | None:
    if v is None:
        return None
    if isinstance(v, bool):
        return "bool"
    if isinstance(v, int):
        return "int" if -(1 << 63) <= v < (1 << 63) else "str"
    if isinstance(v, float):
        return "float"
    return "str"


def _columns(log: LogFile, topics: list[str]):
    """Pass 1: the flattened columns of each channel, in first-seen order, and their kinds."""
    cols: dict[str, dict[str, set]] = {t: {} for t in topics}
    for topic, _t, msg in log.messages(topics):
        flat: dict = {}
        _flatten(msg, "", flat)
        known = cols[topic]
        for k, v in flat.items():
            kinds = known.setdefault(k, set())
            kind = _kind(v)
            if kind:
                kinds.add(kind)
    return cols


def _time_column(cols: dict) -> str:
    name = "log_time"
    while name in cols:
        name = "_" + name
    return name


def _export_csv(log: LogFile, topics: list[str], out: Path) -> ExportResult:
    cols = _columns(log, topics)
    used: set[str] = set()
    files = {t: out / f"{_file_stem(t, used)}.csv" for t in topics}
    rows = {t: 0 for t in topics}
    handles, writers, order = {}, {}, {}
    try:
        for t in topics:
            handles[t] = open(files[t], "w", newline="", encoding="utf-8")
            writers[t] = csv.writer(handles[t])
            order[t] = list(cols[t])
            writers[t].writerow([_time_column(cols[t]), *order[t]])
        for topic, ts, msg in log.messages(topics):
            flat: dict = {}
            _flatten(msg, "", flat)
            writers[topic].writerow([repr(ts), *(_cell(flat.get(k)) for k in order[topic])])
            rows[topic] += 1
    except OSError as exc:
        raise ConfigError(f"cannot write the export: {exc.strerror or exc}", source=str(out)) from None
    finally:
        for h in handles.values():
            h.close()
    return ExportResult("csv", out, files, rows, complete=log.complete)


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _arrow_type(pa, kinds: set):
    if not kinds:
        return pa.float64()
    if kinds == {"bool"}:
        return pa.bool_()
    if kinds == {"int"}:
        return pa.int64()
    if kinds <= {"int", "float"}:
        return pa.float64()
    return pa.string()


def _convert(v, typ, pa):
    if v is None:
        return None
    if typ == pa.string():
        return v if isinstance(v, str) else json.dumps(v)
    if typ == pa.float64():
        return float(v)
    return v


def _export_parquet(log: LogFile, topics: list[str], out: Path) -> ExportResult:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise ConfigError("parquet export needs pyarrow: install the 'parquet' extra "
                          "(pip install 'qbot-runtime[parquet]')") from None
    cols = _columns(log, topics)
    used: set[str] = set()
    files = {t: out / f"{_file_stem(t, used)}.parquet" for t in topics}
    rows = {t: 0 for t in topics}
    schemas, writers, batches = {}, {}, {}
    try:
        for t in topics:
            fields = [pa.field(_time_column(cols[t]), pa.float64(), nullable=False)]
            fields += [pa.field(k, _arrow_type(pa, kinds)) for k, kinds in cols[t].items()]
            schemas[t] = pa.schema(fields)
            writers[t] = pq.ParquetWriter(files[t], schemas[t])
            batches[t] = []

        def emit(t):
            schema, batch = schemas[t], batches[t]
            arrays = [pa.array([r[0] for r in batch], pa.float64())]
            for i, f in enumerate(list(schema)[1:], start=1):
                arrays.append(pa.array([_convert(r[i], f.type, pa) for r in batch], f.type))
            writers[t].write_batch(pa.record_batch(arrays, schema=schema))
            batch.clear()

        for topic, ts, msg in log.messages(topics):
            flat: dict = {}
            _flatten(msg, "", flat)
            batches[topic].append([ts, *(flat.get(k) for k in cols[topic])])
            rows[topic] += 1
            if len(batches[topic]) >= _BATCH:
                emit(topic)
        for t in topics:
            if batches[t]:
                emit(t)
    except OSError as exc:
        raise ConfigError(f"cannot write the export: {exc.strerror or exc}", source=str(out)) from None
    finally:
        for w in writers.values():
            w.close()
    return ExportResult("parquet", out, files, rows, complete=log.complete)


def tlog_start_us(log: LogFile) -> int:
    """Epoch microseconds of the log's first message (``software.start_unix_time``).

    Logs without ``start_unix_time`` map the log's clock directly (t seconds -> t * 1e6 us).
    """
    first = log.start_time or 0.0
    try:
        start_unix = float(log.metadata[SOFTWARE]["start_unix_time"])
        if not math.isfinite(start_unix):
            raise ValueError
    except (KeyError, ValueError):
        return round(first * 1e6)
    return round(start_unix * 1e6)


def _export_tlog(log: LogFile, topics: list[str], out: Path) -> ExportResult:
    start_us = tlog_start_us(log)
    first = log.start_time or 0.0
    rows = {t: 0 for t in topics}
    skipped = 0
    try:
        with open(out, "wb") as f:
            for topic, ts, msg in log.messages(topics):
                raw = msg.get("raw")
                try:
                    packet = bytes.fromhex(raw)
                except (TypeError, ValueError):
                    skipped += 1
                    continue
                us = start_us + round((ts - first) * 1e6)
                if not packet or not 0 <= us < 1 << 64:
                    skipped += 1
                    continue
                f.write(us.to_bytes(8, "big") + packet)
                rows[topic] += 1
    except OSError as exc:
        raise ConfigError(f"cannot write the export: {exc.strerror or exc}", source=str(out)) from None
    return ExportResult("tlog", out, {t: out for t in topics}, rows, skipped, log.complete)


def _default_out(path: Path, fmt: str) -> Path:
    return path.with_suffix(".tlog") if fmt == "tlog" else path.with_name(f"{path.stem}_{fmt}")


def export(path, fmt: str, out=None, channels: Iterable[str] | str | None = None) -> ExportResult:
    """Export a log (complete or cut) to csv, parquet or tlog.

    Parameters
    ----------
    path : str or os.PathLike
        The MCAP log.
    fmt : {"csv", "parquet", "tlog"}
    out : str or os.PathLike, optional
        Folder (csv, parquet; created if needed) or file (tlog). Default: next to the log,
        ``<stem>_csv/``, ``<stem>_parquet/`` or ``<stem>.tlog``.
    channels : iterable of str or str, optional
        Channels to export (comma-separated string accepted). Default: all (tlog: those of
        ``/radio/tx`` and ``/radio/rx`` that the log has).

    Returns
    -------
    ExportResult

    Raises
    ------
    ConfigError
        Unknown format, bad path, unknown channel, tlog from a log without radio channels,
        output not writable, or parquet without pyarrow.
    """
    if not isinstance(fmt, str) or fmt.lower() not in FORMATS:
        raise ConfigError(f"unknown export format {fmt!r} (formats: {', '.join(FORMATS)})")
    fmt = fmt.lower()
    log = open_log(path)
    topics_set = log._topics(channels)
    if topics_set is None:
        topics = [c for c in log.channels if fmt != "tlog" or c in RADIO_CHANNELS]
        if fmt == "tlog" and not topics:
            raise ConfigError(f"no radio channels ({', '.join(RADIO_CHANNELS)}) in the log",
                              source=str(log.path))
    else:
        topics = [c for c in log.channels if c in topics_set]
    out = _default_out(log.path, fmt) if out is None else Path(out)
    try:
        if fmt == "tlog":
            if out.is_dir():
                raise ConfigError("tlog output must be a file, not a folder", source=str(out))
            out.parent.mkdir(parents=True, exist_ok=True)
        else:
            if out.exists() and not out.is_dir():
                raise ConfigError(f"{fmt} output must be a folder", source=str(out))
            out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create the output: {exc.strerror or exc}", source=str(out)) from None
    if fmt == "csv":
        return _export_csv(log, topics, out)
    if fmt == "parquet":
        return _export_parquet(log, topics, out)
    return _export_tlog(log, topics, out)
