"""Exporting field-trial logs: ``qbot log export FILE --format csv|parquet|tlog``.

Formats
-------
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
    the packet bytes, at the message's UTC time (older logs, whose times were the writer's
    monotonic clock: ``software.start_unix_time`` + (t - the log's first message time)),
    computed in integer microseconds.

Errors are :class:`~qbot_runtime.errors.ConfigError` with one clear message: an unknown
format or channel, an output that cannot be written, parquet without pyarrow.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from qbot_runtime.errors import ConfigError
from qbot_runtime.logs.log_reader import LogFile, open_log
from qbot_runtime.logs.trial_log import SOFTWARE

__all__ = ["export", "format_export", "ExportResult", "FORMATS", "RADIO_CHANNELS", "tlog_start_us"]

FORMATS = ("csv", "parquet", "tlog")
RADIO_CHANNELS = ("/radio/tx", "/radio/rx")
_BATCH = 8192  # rows per parquet record batch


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


def utc_log(log: LogFile) -> bool:
    """Whether the log's times are UTC (``software.log_time == "utc"``, every log since the
    runtime wrote them so); older logs carry their writer's monotonic clock."""
    return log.metadata.get(SOFTWARE, {}).get("log_time") == "utc"


def tlog_start_us(log: LogFile) -> int:
    """Epoch microseconds of the log's first message.

    A UTC log's time is the epoch time; an older log's is mapped through
    ``software.start_unix_time``, and one without it directly (t seconds -> t * 1e6 us).
    """
    first = log.start_time or 0.0
    if utc_log(log):
        return round(first * 1e6)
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
