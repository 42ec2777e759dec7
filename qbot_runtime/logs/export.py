"""Exporting field-trial logs: ``qbot log export FILE --format csv|parquet|tlog``.

Formats
-------
``csv``
    Folder ``out`` with one file per channel, named from the topic (``/radio/tx`` ->
    ``radio.tx.csv``), one row per message. First column ``utc`` (the message's log time in
    UTC seconds, ``repr`` precision), then the message's fields in first-seen order, named
    from the channel's JSON Schema (:mod:`qbot_runtime.logs.schemas`): nested keys joined
    with ``_`` (``decoded_px``), the items of fixed-length arrays by their titles
    (``pose_x``, ``pose_y``, ``pose_yaw``), variable-length arrays (``rx``, ``devices_lost``)
    as one JSON text cell; the tick time is the column ``t``. A field a message lacks (or
    null) is an empty cell; a column no message fills is left out. Without a schema (another
    writer's log), lists of up to 8 scalars are split by index (``pos_0``). By default the
    Foxglove drawings ``/scene`` and ``/path`` are left out (their numbers are those of
    ``/state`` and ``/estimate``); ``channels`` names them to have them.
``parquet``
    The same tables, one ``.parquet`` file per channel (needs ``pyarrow``: the ``parquet``
    extra). Column types from the schema and the values: bool, int64, float64 (ints mixed
    with floats too) or string (text, JSON text, anything mixed); nulls allowed everywhere.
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


# -- tables: columns named after the fields ---------------------------------------------------

def _resolve(schema):
    """The non-null alternative of a nullable schema (``anyOf: [X, null]``), else itself."""
    if not isinstance(schema, dict):
        return None
    for alt in schema.get("anyOf", ()):
        if isinstance(alt, dict) and alt.get("type") != "null":
            return alt
    return schema


def _is_container(schema) -> bool:
    return isinstance(schema, dict) and (schema.get("type") == "object" or "prefixItems" in schema
                                         or "properties" in schema)


def _declared_kind(schema) -> str | None:
    """The column kind a leaf schema declares (None when it declares none or several)."""
    if not isinstance(schema, dict):
        return None
    if "enum" in schema:
        return "str"
    types = schema.get("type")
    types = [types] if isinstance(types, str) else list(types or ())
    types = [t for t in types if t != "null"]
    if len(types) != 1:
        return "str" if len(types) > 1 else None
    return {"integer": "int", "number": "float", "boolean": "bool", "string": "str"}.get(types[0])


def _join(prefix: str, name) -> str:
    return f"{prefix}_{name}" if prefix else str(name)


_SHORT_LIST = 8  # without a schema, lists of at most this many scalars become columns


def _flatten(obj, schema, prefix: str, out: dict) -> None:
    """``out[column] = (value, declared kind)``: objects by key and fixed-length arrays by
    their items' titles (``pose_x``), joined with ``_``; variable-length arrays as one JSON
    text column; a null object or array adds no column."""
    schema = _resolve(schema)
    if isinstance(obj, dict):
        props = schema.get("properties", {}) if isinstance(schema, dict) else {}
        extra = schema.get("additionalProperties") if isinstance(schema, dict) else None
        for k, v in obj.items():
            sub = props.get(k, extra if isinstance(extra, dict) else None)
            _flatten(v, sub, _join(prefix, k), out)
    elif isinstance(obj, list):
        items = schema.get("prefixItems") if isinstance(schema, dict) else None
        if items is not None and len(obj) <= len(items):
            for i, v in enumerate(obj):
                _flatten(v, items[i], _join(prefix, items[i].get("title", i)), out)
        elif schema is None and len(obj) <= _SHORT_LIST and not any(isinstance(v, (dict, list)) for v in obj):
            for i, v in enumerate(obj):
                _flatten(v, None, _join(prefix, i), out)
        else:
            out[prefix or "value"] = (json.dumps(obj, separators=(",", ":")), "str")
    elif obj is None:
        if not _is_container(schema):
            out.setdefault(prefix or "value", (None, _declared_kind(schema)))
    else:
        out[prefix or "value"] = (obj, _declared_kind(schema))


def _file_stem(channel: str, used: set[str]) -> str:
    parts = [p for p in channel.split("/") if p]
    safe = ".".join("".join(c if c.isalnum() or c in "-_" else "_" for c in p) for p in parts)
    stem = safe or "root"
    base, n = stem, 2
    while stem in used:
        stem, n = f"{base}~{n}", n + 1
    used.add(stem)
    return stem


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


def _column_kind(kinds: set) -> str:
    """One kind for a column from the kinds its cells had (and the schema declared)."""
    if kinds == {"bool"}:
        return "bool"
    if kinds == {"int"}:
        return "int"
    if kinds <= {"int", "float"}:
        return "float"
    return "str"


@dataclass
class _Table:
    """One channel's columns: names in first-seen order and their kinds."""

    columns: list[str]
    kinds: dict[str, str]
    time: str  #: the name of the UTC column


def _rows(log: LogFile, topics):
    """``(topic, utc_seconds, {column: (value, declared kind)})`` of every message."""
    to_utc = _utc_of(log)
    schemas = log.schemas
    for topic, ts, msg in log.messages(topics):
        flat: dict = {}
        _flatten(msg, schemas.get(topic), "", flat)
        yield topic, to_utc(ts), flat


def _tables(log: LogFile, topics: list[str]) -> dict[str, _Table]:
    """Pass 1: every channel's columns; a column no message filled is left out."""
    seen: dict[str, dict[str, set]] = {t: {} for t in topics}
    for topic, _utc, flat in _rows(log, topics):
        cols = seen[topic]
        for k, (v, declared) in flat.items():
            kinds = cols.setdefault(k, set())
            kind = _kind(v)
            if kind is not None:
                kinds.add(kind)
                if declared is not None:
                    kinds.add(declared)
    tables = {}
    for t in topics:
        cols = {k: _column_kind(kinds) for k, kinds in seen[t].items() if kinds}
        time_name = "utc"
        while time_name in cols:
            time_name = "_" + time_name
        tables[t] = _Table(list(cols), cols, time_name)
    return tables


def _default_topics(log: LogFile) -> list[str]:
    """csv and parquet: every channel but the Foxglove drawings (``/scene``, ``/path``),
    whose numbers are those of /state and /estimate; name them to have them."""
    return [c for c in log.channels
            if not str((log.schemas.get(c) or {}).get("title", "")).startswith("foxglove.")]


def _export_csv(log: LogFile, topics: list[str], out: Path) -> ExportResult:
    tables = _tables(log, topics)
    used: set[str] = set()
    files = {t: out / f"{_file_stem(t, used)}.csv" for t in topics}
    rows = {t: 0 for t in topics}
    handles, writers = {}, {}
    try:
        for t in topics:
            handles[t] = open(files[t], "w", newline="", encoding="utf-8")
            writers[t] = csv.writer(handles[t])
            writers[t].writerow([tables[t].time, *tables[t].columns])
        for topic, utc, flat in _rows(log, topics):
            table = tables[topic]
            writers[topic].writerow([repr(utc), *(_cell(flat.get(k, (None,))[0], table.kinds[k])
                                                  for k in table.columns)])
            rows[topic] += 1
    except OSError as exc:
        raise ConfigError(f"cannot write the export: {exc.strerror or exc}", source=str(out)) from None
    finally:
        for h in handles.values():
            h.close()
    return ExportResult("csv", out, files, rows, complete=log.complete)


def _cell(v, kind: str) -> str:
    if v is None:
        return ""
    if kind == "float":
        return repr(float(v))
    if kind == "bool":
        return "true" if v else "false"
    if kind == "str" and not isinstance(v, str):
        return json.dumps(v)
    return str(v)


def _arrow_type(pa, kind: str):
    return {"bool": pa.bool_(), "int": pa.int64(), "float": pa.float64()}.get(kind, pa.string())


def _convert(v, kind: str):
    if v is None:
        return None
    if kind == "str":
        return v if isinstance(v, str) else json.dumps(v)
    if kind == "float":
        return float(v)
    return v


def _export_parquet(log: LogFile, topics: list[str], out: Path) -> ExportResult:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise ConfigError("parquet export needs pyarrow, the project's 'parquet' extra: in a clone of the "
                          "project pip install -e '.[parquet]', else pip install 'pyarrow>=14'") from None
    tables = _tables(log, topics)
    used: set[str] = set()
    files = {t: out / f"{_file_stem(t, used)}.parquet" for t in topics}
    rows = {t: 0 for t in topics}
    schemas, writers, batches = {}, {}, {}
    try:
        for t in topics:
            table = tables[t]
            fields = [pa.field(table.time, pa.float64(), nullable=False)]
            fields += [pa.field(k, _arrow_type(pa, table.kinds[k])) for k in table.columns]
            schemas[t] = pa.schema(fields, metadata={"channel": t, "time": "utc: UTC seconds of the log_time; "
                                                                          "t: the robot's tick time, s"})
            writers[t] = pq.ParquetWriter(files[t], schemas[t])
            batches[t] = []

        def emit(t):
            table, batch = tables[t], batches[t]
            arrays = [pa.array([r[0] for r in batch], pa.float64())]
            for i, k in enumerate(table.columns, start=1):
                kind = table.kinds[k]
                arrays.append(pa.array([_convert(r[i], kind) for r in batch], _arrow_type(pa, kind)))
            writers[t].write_batch(pa.record_batch(arrays, schema=schemas[t]))
            batch.clear()

        for topic, utc, flat in _rows(log, topics):
            batches[topic].append([utc, *(flat.get(k, (None,))[0] for k in tables[topic].columns)])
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


def _utc_of(log: LogFile):
    """seconds of log time -> UTC seconds (the identity for a UTC log)."""
    if utc_log(log):
        return lambda ts: ts
    start, first = tlog_start_us(log) / 1e6, log.start_time or 0.0
    return lambda ts: start + (ts - first)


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
        topics = [c for c in log.channels if c in RADIO_CHANNELS] if fmt == "tlog" else _default_topics(log)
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
