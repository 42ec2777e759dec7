"""The signal module's line protocol, and the serial driver against its pty emulator."""

from __future__ import annotations

import itertools
import math
import threading
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.serial_sensor import LINE, ModuleSignalSample, SensorLineParser
from qbot_runtime.device_url import open_device
from qbot_runtime.errors import DeviceInitError
from sim_backend.emulators.signal_emulator import SignalModuleEmulator

WAIT = 5.0


class FakeClock:
    def __init__(self, t: float = 50.0):
        self.t = t

    def now(self) -> float:
        return self.t

    def sleep_until(self, deadline: float) -> None:
        self.t = max(self.t, deadline)


def wait_for(pred, timeout: float = WAIT) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.002)
    return pred()


def synced() -> SensorLineParser:
    return SensorLineParser(skip_first=False)


# ---- line parsing --------------------------------------------------------------------------

@pytest.mark.parametrize("line, expected", [
    (b"123,4.5", (123, 4.5)),
    (b"123,4.5\r", (123, 4.5)),
    (b"0,-42", (0, -42.0)),
    (b"4294967295,-4.275e1", (4294967295, -42.75)),
    (b"7,.5", (7, 0.5)),
    (b"7,+3.", (7, 3.0)),
    (b"7,1e-05", (7, 1e-05)),
])
def test_good_lines(line, expected):
    p = synced()
    assert p.feed(line + b"\n") == [expected]
    assert p.errors == 0


@pytest.mark.parametrize("line", [
    b"", b"abc", b"12,", b",5", b"1,2,3", b"-1,2", b"1,nan", b"1,inf", b"1,1_0", b" 1,2", b"1, 2",
    b"1,2 ", b"1,1e999", b"1.5,2", b"1,0x10", b"12345678901,1", b"1,2\r\r", b"\xff,1",
])
def test_bad_lines_dropped_and_counted(line):
    p = synced()
    assert p.feed(line + b"\n" + b"9,1.25\n") == [(9, 1.25)]
    assert p.bad_lines == 1


def test_first_partial_line_skipped_and_split_feed():
    p = SensorLineParser()
    out = []
    for b in b"3,45.67\n100,1.5\r\n101,-2\n102,":
        out += p.feed(bytes([b]))
    assert out == [(100, 1.5), (101, -2.0)] and p.partial == 1
    assert p.feed(b"3\n") == [(102, 3.0)]


def test_overlong_line_discarded_to_its_newline():
    p = SensorLineParser(max_line=16)
    p.feed(b"\n")
    assert p.feed(b"1," + b"9" * 40) == []
    assert p.feed(b"99999\n5,5\n") == [(5, 5.0)]
    assert p.overlong == 1 and p.bad_lines == 0
    assert p.feed(b"1," + b"1" * 30 + b"\n6,6\n") == [(6, 6.0)] and p.overlong == 2


good_sample = st.tuples(st.integers(0, 2**32 - 1),
                        st.floats(allow_nan=False, allow_infinity=False, width=64))
garbage_line = st.binary(max_size=80).map(lambda b: b.replace(b"\n", b"")).filter(
    lambda b: LINE.fullmatch(b) is None)


def render(sample) -> bytes:
    return f"{sample[0]},{sample[1]!r}\n".encode()


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400), st.lists(st.integers(1, 50), max_size=10))
def test_random_bytes_never_raise(data, cuts):
    p = SensorLineParser()
    pos, out = 0, []
    for c in cuts:
        out += p.feed(data[pos:pos + c])
        pos += c
    out += p.feed(data[pos:])
    assert all(math.isfinite(v) for _, v in out)
    assert len(p._buf) <= p.max_line + 1
    assert p.lines == len(out)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.lists(garbage_line, max_size=3), good_sample), min_size=1, max_size=8),
       st.lists(st.integers(1, 30), max_size=20))
def test_good_lines_around_garbage_delivered_in_any_chunking(chunks, cuts):
    data = b"\n" + b"".join(b"".join(g + b"\n" for g in gs) + render(s) for gs, s in chunks)
    p = SensorLineParser()
    pos, out = 0, []
    for c in cuts:
        out += p.feed(data[pos:pos + c])
        pos += c
    out += p.feed(data[pos:])
    # repr round-trips floats; values beyond 1e999-style exponents do not occur in repr
    assert out == [s for _, s in chunks]
    assert p.bad_lines + p.overlong == sum(len(gs) for gs, _ in chunks)


@settings(max_examples=200, deadline=None)
@given(st.lists(good_sample, min_size=1, max_size=6), st.data())
def test_bit_flip_and_truncation(samples, data):
    lines = [bytearray(render(s)) for s in samples]
    j = data.draw(st.integers(0, len(lines) - 1))
    i = data.draw(st.integers(0, len(lines[j]) - 2))  # not the newline itself
    lines[j][i] ^= 1 << data.draw(st.integers(0, 7))
    raw = b"\n" + b"".join(bytes(x) for x in lines)
    cut = data.draw(st.integers(0, len(raw)))
    p = SensorLineParser()
    out = p.feed(raw[:cut]) + p.feed(raw[cut:])
    others = [s for k, s in enumerate(samples) if k != j]
    # no single bit flip turns a digit, ',', '.', '-', '+' or 'e' into b"\n": line j stays one line
    assert b"\n" not in lines[j][:-1]
    m = LINE.fullmatch(bytes(lines[j][:-1]))
    if m is None or not math.isfinite(float(m.group(2))):
        assert out == others and p.bad_lines == 1
    else:  # the flip made another valid line (a digit changed): delivered as such
        assert out[:j] + out[j + 1:] == others and len(out) == len(samples)


# ---- the driver against its emulator -------------------------------------------------------

def test_reads_newest_sample_once_with_clock_time_and_module_time():
    counter = itertools.count()
    lock = threading.Lock()

    def reading():
        with lock:
            return float(next(counter))
    clock = FakeClock()
    with SignalModuleEmulator(reading, rate_hz=50.0) as emu:
        with open_device("sensor", f"serial-sensor://{emu.port}", clock=clock) as sensor:
            clock.t = 60.0
            assert wait_for(lambda: sensor.read() is not None)
            seen, nones, last = [], 0, None
            deadline = time.monotonic() + 0.6
            while time.monotonic() < deadline:
                s = sensor.read()
                if s is None:
                    nones += 1
                else:
                    seen.append(s)
                time.sleep(0.001)
            assert len(seen) >= 5 and nones > 0
            assert all(isinstance(s, ModuleSignalSample) and s.t == 60.0 for s in seen)
            values = [s.value for s in seen]
            stamps = [s.time_ms for s in seen]
            assert values == sorted(set(values))  # never the same sample twice, newest first
            assert stamps == sorted(stamps) and stamps[-1] > stamps[0]
            def rate_ok():
                rate = sensor.info()["sample_rate_hz"]
                return rate is not None and 25 < rate < 75
            assert wait_for(rate_ok)


def test_garbage_and_non_finite_readings_dropped_and_counted():
    flip = itertools.cycle([math.nan, 2.5, math.inf, 2.5])
    with SignalModuleEmulator(lambda: next(flip), rate_hz=100.0, line_ending="\r\n") as emu:
        with open_device("sensor", f"serial-sensor://{emu.port}") as sensor:
            emu.inject(b"garbage\n\xff\xfe\n12,abc\n")
            assert wait_for(lambda: sensor.info()["bad_lines"] >= 5)
            got = []

            def three():
                s = sensor.read()
                if s is not None:
                    got.append(s)
                return len(got) >= 3
            assert wait_for(three)
            assert all(s.value == 2.5 for s in got)


def test_close_is_idempotent_and_read_after_close_returns_at_once():
    with SignalModuleEmulator(lambda: 1.0) as emu:
        sensor = open_device("sensor", f"serial-sensor://{emu.port}")
        sensor.close()
        sensor.close()
        sensor.read()  # whatever was left, or None; it must not block or raise


def test_missing_device():
    with pytest.raises(DeviceInitError, match="does-not-exist-qbot"):
        open_device("sensor", "serial-sensor:///dev/does-not-exist-qbot")


def test_wrong_baud():
    with SignalModuleEmulator(lambda: 1.0, baud=115200) as emu:
        with pytest.raises(DeviceInitError, match=r"serial-sensor://.*no valid line.*9600 baud"):
            open_device("sensor", f"serial-sensor://{emu.port}?baud=9600&timeout=0.3")
        assert emu.lines_sent == 0
