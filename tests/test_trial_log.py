"""Trial logs: the MCAP writer, recovery of cut files, info and export (docs/design.md section 7)."""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from qbot_runtime.errors import ConfigError, QbotError
from qbot_runtime.logs.export import export, format_export
from qbot_runtime.logs.log_reader import format_info, log_info, open_log
from qbot_runtime.logs.schemas import schema_for
from qbot_runtime.logs.trial_log import TrialLog, encode_message

ROOT = Path(__file__).resolve().parents[1]


def wait_for(pred, timeout=10.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def sample(i: int) -> dict:
    """A message with every value type the writer accepts."""
    return {
        "i": i,
        "x": i * 0.25 + 0.1,
        "nan": float("nan"),
        "inf": -math.inf if i % 2 else math.inf,
        "big": 2**62 + i,
        "ok": i % 3 == 0,
        "name": f"robot-{i}-ü",
        "none": None,
        "pos": [i * 1.5, -2.0],
        "pair": (1, 2),
        "nested": {"a": {"b": i, "c": [True, {"d": "e"}]}},
        "raw": bytes([i % 256, 0xFF, 0x00]),
        "np_f32": np.float32(0.5),
        "np_i64": np.int64(-7),
        "np_arr": np.array([1.0, np.nan]),
    }


def expected(i: int) -> dict:
    return {
        "i": i, "x": i * 0.25 + 0.1, "nan": None, "inf": None, "big": 2**62 + i,
        "ok": i % 3 == 0, "name": f"robot-{i}-ü", "none": None, "pos": [i * 1.5, -2.0],
        "pair": [1, 2], "nested": {"a": {"b": i, "c": [True, {"d": "e"}]}},
        "raw": bytes([i % 256, 0xFF, 0x00]).hex(), "np_f32": 0.5, "np_i64": -7,
        "np_arr": [1.0, None],
    }


CHANNELS = ("/pose", "/signal", "/cmd")


def write_many(path, n=600, **kw):
    sent = []
    kw.setdefault("epoch", 0.0)  # the writer's t is UTC itself here: log_time == t, exactly
    with TrialLog(path, metadata={"config": {"robot": "id: 3\n", "scenario": "dt: 0.001\n"},
                                  "software": {"seed": 7}}, **kw) as log:
        for i in range(n):
            ch = CHANNELS[i % 3]
            t = 1000.0 + i * 0.001
            log.write(ch, t, sample(i))
            sent.append((ch, t, expected(i)))
    return log, sent


def check_same(got, sent):
    assert len(got) == len(sent)
    for (ch, t, msg), (ch2, t2, msg2) in zip(got, sent):
        assert ch == ch2 and abs(t - t2) < 1e-9 and msg == msg2


# -- writer: round trip ------------------------------------------------------------------------

@pytest.mark.parametrize("compression", ["zstd", "lz4", None])
def test_round_trip_of_every_value_type_on_several_channels(tmp_path, compression):
    path = tmp_path / "trial.mcap"
    log, sent = write_many(path, compression=compression, chunk_size=4096)
    c = log.counters
    assert (c.queued, c.written, c.dropped, c.rejected) == (600, 600, 0, 0)
    assert c.bytes > 600 * 100

    lf = open_log(path)
    assert lf.complete and lf.unreadable_tail_bytes == 0
    assert lf.channels == {"/pose": 200, "/signal": 200, "/cmd": 200}
    assert lf.metadata["config"] == {"robot": "id: 3\n", "scenario": "dt: 0.001\n"}
    sw = lf.metadata["software"]
    assert sw["seed"] == "7" and sw["log_time"] == "utc" and sw["simulated_epoch"] == "0.0" and "python" in sw
    assert lf.metadata["log_end"]["written"] == "600"
    check_same(list(lf.messages()), sent)
    check_same(list(lf.messages(["/signal"])), [s for s in sent if s[0] == "/signal"])
    assert abs(lf.start_time - 1000.0) < 1e-9 and abs(lf.end_time - 1000.599) < 1e-9

    # what other MCAP tools see: JSON messages, a JSON schema named like the channel's schema
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 600
        assert len(summary.chunk_indexes) > 3  # chunk_size forced several chunks
        for channel in summary.channels.values():
            assert channel.message_encoding == "json"
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data)["title"] == schema.name == schema_for(channel.topic)[0]
        if compression:
            assert {ci.compression for ci in summary.chunk_indexes} == {compression}
        _, channel, message = next(reader.iter_messages())
        assert message.log_time == message.publish_time == round(1000.0 * 1e9)


def test_nan_and_bytes_give_valid_json():
    data = encode_message({"a": float("nan"), "b": [math.inf], "c": b"\x01\xab"})
    assert json.loads(data) == {"a": None, "b": [None], "c": "01ab"}
    assert b"NaN" not in data and b"Infinity" not in data
    with pytest.raises(TypeError):
        encode_message({"s": {1, 2}})
    with pytest.raises(TypeError):
        encode_message([1, 2])


def test_unencodable_messages_are_rejected_and_counted(tmp_path):
    path = tmp_path / "r.mcap"
    with TrialLog(path, epoch=0.0) as log:  # t is UTC here: -1 s is before 1970, refused
        log.write("/a", 1.0, {"ok": 1})
        log.write("/a", 2.0, {"bad": object()})
        log.write("/a", float("nan"), {"ok": 2})
        log.write("/a", -1.0, {"ok": 3})
        log.write("/a", 3.0, ["not", "a", "dict"])
        circular: dict = {}
        circular["self"] = circular
        log.write("/a", 4.0, circular)
        log.write("", 5.0, {"ok": 4})
        log.write("/a", 6.0, {"ok": 5})
    assert log.counters.rejected == 6 and log.counters.written == 2
    assert [(t, m) for _, t, m in open_log(path).messages()] == [(1.0, {"ok": 1}), (6.0, {"ok": 5})]


def test_full_queue_drops_and_counts_without_blocking(tmp_path):
    gate = threading.Event()
    main = threading.current_thread()

    def clock():  # holds the writer thread at its first clock reading, so the queue fills
        if threading.current_thread() is not main:
            gate.wait(10)
        return time.monotonic()

    path = tmp_path / "d.mcap"
    log = TrialLog(path, queue_size=3, clock=clock)
    try:
        for i in range(10):
            log.write("/a", float(i), {"i": i})  # must return although nobody drains
        c = log.counters
        assert (c.queued, c.dropped, c.written) == (3, 7, 0)
    finally:
        gate.set()
        log.close()
    assert log.counters.written == 3
    assert [m["i"] for _, _, m in open_log(path).messages()] == [0, 1, 2]
    assert open_log(path).metadata["log_end"]["dropped"] == "7"


def test_close_is_idempotent_and_writes_after_close_are_dropped(tmp_path):
    path = tmp_path / "c.mcap"
    log = TrialLog(path)
    log.write("/a", 1.0, {"i": 1})
    log.close()
    log.close()
    log.write("/a", 2.0, {"i": 2})
    log.flush()  # a no-op once closed
    assert log.closed and log.counters.dropped == 1 and log.counters.written == 1
    assert open_log(path).complete


def test_writer_errors_are_typed(tmp_path):
    with pytest.raises(ConfigError, match="cannot create"):
        TrialLog(tmp_path / "missing-folder" / "x.mcap")
    with pytest.raises(ConfigError, match="flush_interval"):
        TrialLog(tmp_path / "x.mcap", flush_interval=0)
    with pytest.raises(ConfigError, match="compression"):
        TrialLog(tmp_path / "x.mcap", compression="bz2")
    with pytest.raises(ConfigError, match="metadata"):
        TrialLog(tmp_path / "x.mcap", metadata={"config": {"robot": ["not", "text"]}})


# -- flushing and durability -------------------------------------------------------------------

def test_flush_makes_messages_readable_from_a_copy_while_the_writer_is_open(tmp_path):
    path, copy = tmp_path / "live.mcap", tmp_path / "copy.mcap"
    with TrialLog(path, flush_interval=1000.0) as log:  # only flush() closes the chunk here
        for i in range(50):
            log.write("/a", 10.0 + i * 0.01, {"i": i})
        log.flush()
        assert log.counters.flushes == 1
        shutil.copyfile(path, copy)
        lf = open_log(copy)
        assert not lf.complete
        assert [m["i"] for _, _, m in lf.messages()] == list(range(50))
        assert lf.metadata["software"]["start_unix_time"]
        log.write("/a", 11.0, {"i": 50})
    assert open_log(path).recovered_messages == 51


def test_chunks_are_closed_by_time_while_messages_arrive(tmp_path):
    """No flush() call: the writer thread must close the chunk by itself (flush_interval)."""
    path, copy = tmp_path / "timed.mcap", tmp_path / "copy.mcap"
    with TrialLog(path, flush_interval=0.05, chunk_size=1 << 20) as log:
        for i in range(20):
            log.write("/a", 1.0 + i * 0.001, {"i": i})

        def readable():
            log.write("/b", 2.0, {"keepalive": True})  # messages keep arriving
            shutil.copyfile(path, copy)
            got = [m["i"] for ch, _, m in open_log(copy).messages() if ch == "/a"]
            return got == list(range(20))

        wait_for(readable, timeout=15.0, what="a timed chunk close")
        # the writer counts a flush once its write returned, so the copy may be readable a moment earlier
        wait_for(lambda: log.counters.flushes >= 1, timeout=5.0, what="the flush counted")


CHILD = r"""
import sys, time
from qbot_runtime.logs.trial_log import TrialLog
log = TrialLog(sys.argv[1], flush_interval=0.2,
               metadata={"config": {"robot": "id: 1\n"}})
start = time.monotonic()
i, flushed = 0, False
while time.monotonic() - start < 30.0:           # the parent kills us long before
    t = time.monotonic()
    log.write("/a", t, {"i": i, "x": i * 0.5, "nan": float("nan")})
    log.write("/b", t, {"i": i, "raw": bytes([i % 256])})
    i += 1
    if not flushed and t - start > 1.2:
        log.flush()
        print(f"flushed {i}", flush=True)
        flushed = True
    time.sleep(max(0.0, start + i * 0.001 - time.monotonic()))
"""


def test_sigkill_loses_nothing_before_the_last_confirmed_flush(tmp_path):
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE,
                             text=True, env=env)
    try:
        line = child.stdout.readline()  # blocks until the child has flushed (or died)
        assert line.startswith("flushed "), f"child said {line!r}, rc={child.poll()}"
        n = int(line.split()[1])
        os.kill(child.pid, signal.SIGKILL)
        assert child.wait(timeout=20) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        child.stdout.close()
    assert n > 500  # ~1.2 s at ~1 kHz

    with pytest.raises(Exception):  # the indexed reader alone cannot read a cut file
        with open(path, "rb") as f:
            list(make_reader(f).iter_messages())

    lf = open_log(path)
    assert not lf.complete
    got_a = [m for ch, _, m in lf.messages(["/a"])]
    got_b = [m for ch, _, m in lf.messages(["/b"])]
    assert len(got_a) >= n and len(got_b) >= n
    assert [m["i"] for m in got_a] == list(range(len(got_a)))  # a gap-free prefix
    assert got_a[n - 1] == {"i": n - 1, "x": (n - 1) * 0.5, "nan": None}
    assert got_b[n - 1]["raw"] == bytes([(n - 1) % 256]).hex()
    assert lf.metadata["config"] == {"robot": "id: 1\n"}

    info = log_info(path)
    assert info["complete"] is False
    rec = info["recovered"]
    assert rec["messages"] == len(got_a) + len(got_b) == lf.recovered_messages
    assert rec["span"] >= 1.0  # 1.2 s written before the confirmed flush
    assert rec["readable_bytes"] + rec["unreadable_tail_bytes"] == path.stat().st_size
    text = format_info(info)
    assert "CUT" in text and f"recovered  {rec['messages']:,} messages" in text
    assert "bytes at the tail" in text


# -- reader: recovery --------------------------------------------------------------------------

def test_a_complete_file_cut_before_its_footer_gives_the_same_messages(tmp_path):
    path = tmp_path / "full.mcap"
    write_many(path, n=300, chunk_size=2048)
    with open(path, "rb") as f:
        data_end = make_reader(f).get_summary().chunk_indexes[-1]
        cut_at = data_end.chunk_start_offset + data_end.chunk_length + data_end.message_index_length
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:cut_at])
    full, part = open_log(path), open_log(cut)
    assert full.complete and not part.complete
    assert list(full.messages()) == list(part.messages())
    assert part.unreadable_tail_bytes == 0 and part.channels == full.channels
    assert log_info(path)["recovered"] is None and "complete" in format_info(log_info(path))

    blob = path.read_bytes()
    for cut_len, footer_kept in ((len(blob) - 1, True), (len(blob) - 8 - 3, False),
                                 (cut_at + 5, False)):
        cut.write_bytes(blob[:cut_len])
        lf = open_log(cut)
        assert lf.complete is footer_kept
        assert list(lf.messages()) == list(full.messages())


@pytest.fixture(scope="module")
def fuzz_log(tmp_path_factory):
    """A small log of many chunks, all channels registered in the first one."""
    path = tmp_path_factory.mktemp("fuzz") / "base.mcap"
    sent = []
    with TrialLog(path, chunk_size=1024, flush_interval=1000.0, epoch=0.0) as log:
        for i in range(400):
            ch = CHANNELS[i % 3]
            t = 5.0 + i * 0.001
            log.write(ch, t, {"i": i, "v": [i, i * 0.5]})
            sent.append((ch, round(t * 1e9), i))
    with open(path, "rb") as f:
        chunks = [(c.chunk_start_offset, c.chunk_start_offset + c.chunk_length,
                   c.message_start_time, c.message_end_time)
                  for c in make_reader(f).get_summary().chunk_indexes]
    return _Fuzz((path.read_bytes(), sent, chunks, path.parent))


class _Fuzz(tuple):
    def __repr__(self):  # keep hypothesis reports short
        return "<fuzz log>"


def _read_all(path):
    try:
        lf = open_log(path)
    except ConfigError:
        return None
    return [(ch, round(t * 1e9), m.get("i")) for ch, t, m in lf.messages()], lf


FUZZ = settings(max_examples=40, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])


@FUZZ
@given(st.data())
def test_fuzz_truncated_files_recover_every_complete_chunk(fuzz_log, data):
    blob, sent, chunks, folder = fuzz_log
    cut = data.draw(st.integers(0, len(blob) - 1))
    path = folder / "trunc.mcap"
    path.write_bytes(blob[:cut])
    res = _read_all(path)
    if res is None:
        assert cut <= 8  # only a file without the whole magic is refused
        return
    got, lf = res
    assert got == sent[: len(got)]  # a prefix, in order, nothing invented
    whole = sum(1 for s in sent for c in chunks if c[1] <= cut and c[2] <= s[1] <= c[3])
    assert len(got) >= whole
    assert lf.recovered_messages == len(got)
    assert lf.complete == (cut >= len(blob) - 8)  # only the trailing magic cut: footer present


@FUZZ
@given(st.data())
def test_fuzz_bit_flips_in_a_chunk_lose_that_chunk_only(fuzz_log, data):
    blob, sent, chunks, folder = fuzz_log
    k = data.draw(st.integers(1, len(chunks) - 1))
    start, end, t0, t1 = chunks[k]
    flips = data.draw(st.lists(st.tuples(st.integers(start + 9 + 40, end - 1), st.integers(0, 7)),
                               min_size=1, max_size=4))
    buf = bytearray(blob)
    for off, bit in flips:
        buf[off] ^= 1 << bit
    path = folder / "flip.mcap"
    path.write_bytes(bytes(buf))
    got, lf = _read_all(path)
    lost = [s for s in sent if t0 <= s[1] <= t1]
    if got != sent:  # a flip can hit bytes that do not matter (e.g. zstd padding)
        assert got == [s for s in sent if not t0 <= s[1] <= t1]
        assert lost


@FUZZ
@given(st.binary(min_size=0, max_size=300), st.integers(0, 5000))
def test_fuzz_garbage_never_raises_out_of_the_reader(fuzz_log, junk, where):
    blob, sent, _chunks, folder = fuzz_log
    where = min(where, len(blob))
    path = folder / "junk.mcap"
    path.write_bytes(blob[:where] + junk + blob[where:])
    res = _read_all(path)
    if res is None:
        assert where < 8
        return
    got, lf = res
    originals = set(sent)
    assert all(g in originals for g in got)  # nothing invented
    assert [sent.index(g) for g in got] == sorted(sent.index(g) for g in got)
    lf.summary()


# -- export ------------------------------------------------------------------------------------

def test_csv_export_names_columns_after_fields(tmp_path):
    path = tmp_path / "e.mcap"
    _log, sent = write_many(path, n=30)
    res = export(path, "csv", tmp_path / "csv")
    assert set(res.files) == set(CHANNELS) and res.rows == {c: 10 for c in CHANNELS}
    assert res.files["/pose"].name == "pose.csv"
    with open(res.files["/signal"], newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    first = [s for s in sent if s[0] == "/signal"][0]
    assert len(rows) == 10
    assert float(rows[0]["utc"]) == pytest.approx(first[1], abs=1e-9)
    assert float(rows[0]["x"]) == first[2]["x"]
    assert "nan" not in rows[0] and "none" not in rows[0]  # never filled: no column
    assert rows[0]["nested_a_b"] == str(first[2]["i"]) and json.loads(rows[0]["nested_a_c"]) == [True, {"d": "e"}]
    assert rows[0]["pos_0"] == repr(first[2]["pos"][0]) and rows[0]["raw"] == first[2]["raw"]
    assert rows[0]["name"] == first[2]["name"] and rows[0]["ok"] in ("true", "false")
    assert "wrote csv" in format_export(res)


def test_parquet_export_has_typed_columns(tmp_path):
    import pyarrow.parquet as pq  # in the test extra: this test always runs
    path = tmp_path / "p.mcap"
    _log, sent = write_many(path, n=30)
    res = export(path, "parquet", tmp_path / "pq", channels=["/cmd", "/pose"])
    assert set(res.files) == {"/cmd", "/pose"}
    table = pq.read_table(res.files["/cmd"])
    assert table.num_rows == 10
    types = {f.name: str(f.type) for f in table.schema}
    assert types["utc"] == "double" and types["i"] == "int64" and types["ok"] == "bool"
    assert types["name"] == "string" and types["x"] == "double" and types["nested_a_b"] == "int64"
    assert "nan" not in types and "np_arr_0" in types
    row = table.slice(0, 1).to_pylist()[0]
    first = [s for s in sent if s[0] == "/cmd"][0]
    assert row["i"] == first[2]["i"] and row["np_arr_0"] == 1.0 and "np_arr_1" not in row  # always null


def test_parquet_without_pyarrow_says_which_extra_to_install(tmp_path, monkeypatch):
    path = tmp_path / "p.mcap"
    write_many(path, n=3)
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # import pyarrow -> ImportError
    with pytest.raises(QbotError, match=r"parquet.*extra"):
        export(path, "parquet", tmp_path / "pq")


def test_tlog_export_round_trips_bytes_and_times_and_pymavlink_reads_it(tmp_path):
    from pymavlink import mavutil

    from qbot_runtime.comm.mavlink_codec import MavlinkCodec
    from qbot_runtime.comm.packets import StateMessage

    key = bytes(range(32))
    tx = MavlinkCodec(2, key=key)
    path = tmp_path / "radio.mcap"
    packets = []
    with TrialLog(path) as log:
        log.write("/pose", 50.0, {"x": 1.0})
        for i in range(40):
            msg = StateMessage(2, i * 0.01, (1.0 + i, 2.0), (0.1, -0.2), (5.0, 6.0), i, i)
            raw = tx.encode(msg)
            ch = "/radio/tx" if i % 2 else "/radio/rx"
            t = 50.0 + 0.0005 + i * 0.0125
            log.write(ch, t, {"raw": raw.hex(), "len": len(raw)})
            packets.append((t, raw, msg))
        log.write("/radio/rx", 51.0, {"raw": "zz-not-hex"})
    res = export(path, "tlog", tmp_path / "out" / "radio.tlog")
    assert res.rows == {"/radio/rx": 20, "/radio/tx": 20} and res.skipped == 1

    sw = open_log(path).metadata["software"]
    start_unix, start_clock = float(sw["start_unix_time"]), float(sw["start_clock"])
    blob, pos, stamps = res.out.read_bytes(), 0, []
    for t, raw, _ in packets:
        (us,) = struct.unpack_from(">Q", blob, pos)
        assert abs(us - (t - start_clock + start_unix) * 1e6) <= 1  # the packet's UTC time, in us
        assert blob[pos + 8: pos + 8 + len(raw)] == raw
        stamps.append(us)
        pos += 8 + len(raw)
    assert pos == len(blob)

    rx = MavlinkCodec(9, key=key, new_stream_window_s=None)
    conn = mavutil.mavlink_connection(str(res.out))
    seen = []
    while (m := conn.recv_msg()) is not None:
        seen.append(m)
    conn.close()
    assert len(seen) == len(packets)
    for m, us, (_, raw, msg) in zip(seen, stamps, packets):
        assert bytes(m.get_msgbuf()) == raw  # unknown to pymavlink's dialect, bytes intact
        assert abs(m._timestamp * 1e6 - us) <= 1
        assert rx.decode(bytes(m.get_msgbuf())).position == pytest.approx(msg.position)


def test_export_works_on_a_cut_log(tmp_path):
    path, copy = tmp_path / "live.mcap", tmp_path / "cut.mcap"
    with TrialLog(path) as log:
        for i in range(25):
            log.write("/a", 1.0 + i, {"i": i})
        log.flush()
        shutil.copyfile(path, copy)
    res = export(copy, "csv", tmp_path / "cutcsv")
    assert not res.complete and res.rows == {"/a": 25}
    assert "cut log" in format_export(res)


# -- errors ------------------------------------------------------------------------------------

def test_bad_path_format_and_channel_give_one_clear_error(tmp_path):
    path = tmp_path / "ok.mcap"
    write_many(path, n=6)
    with pytest.raises(ConfigError, match="no such log file") as e:
        open_log(tmp_path / "nope.mcap")
    assert "nope.mcap" in str(e.value)
    with pytest.raises(ConfigError, match="not a file"):
        log_info(tmp_path)
    (tmp_path / "text.mcap").write_text("hello, not mcap\n")
    with pytest.raises(ConfigError, match="not an MCAP file"):
        log_info(tmp_path / "text.mcap")
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(ConfigError, match="empty"):
        open_log(tmp_path / "empty.mcap")
    with pytest.raises(ConfigError, match=r"unknown export format 'xml'.*csv, parquet, tlog"):
        export(path, "xml", tmp_path / "x")
    with pytest.raises(ConfigError, match=r"unknown channel '/nope'.*/pose"):
        export(path, "csv", tmp_path / "x", channels=["/pose", "/nope"])
    with pytest.raises(ConfigError, match="unknown channel"):
        open_log(path).messages("/nope")
    with pytest.raises(ConfigError, match="no radio channels"):
        export(path, "tlog", tmp_path / "x.tlog")
    (tmp_path / "afile").write_text("x")
    with pytest.raises(ConfigError, match="must be a folder"):
        export(path, "csv", tmp_path / "afile")


def test_log_time_is_utc_whatever_clock_the_writer_uses(tmp_path):
    """A robot's monotonic clock and a simulation's declared epoch both give UTC log times."""
    import time as _time

    robot = tmp_path / "robot.mcap"
    before = _time.time()
    with TrialLog(robot) as log:  # time.monotonic, as qbot run uses it
        log.write("/tick", _time.monotonic(), {"k": 0})
    after = _time.time()
    lf = open_log(robot)
    (_, t, _), = list(lf.messages())
    assert before - 0.01 <= t <= after + 0.01  # UTC seconds, not seconds since boot
    sw = lf.metadata["software"]
    assert sw["log_time"] == "utc" and "simulated_epoch" not in sw
    sim = tmp_path / "sim.mcap"
    epoch = 1_767_225_600.0  # 2026-01-01 00:00 UTC
    with TrialLog(sim, epoch=epoch) as log:
        log.write("/tick", 0.0, {"k": 0})
        log.write("/tick", 20.0, {"k": 20000})
    times = [t for _, t, _ in open_log(sim).messages()]
    assert times == pytest.approx([epoch, epoch + 20.0], abs=1e-6)
    assert open_log(sim).metadata["software"]["simulated_epoch"] == repr(epoch)
    with pytest.raises(ConfigError, match="epoch"):
        TrialLog(tmp_path / "bad.mcap", epoch=float("nan"))
