"""Motor bases: Create OI and Kobuki codecs, the torque -> wheel-speed model, and each
driver against its byte-level emulator over a pty."""

from __future__ import annotations

import math
import threading
import time

import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.base_model import BaseLimits, RateLimiter, WheelSetpointModel, clamp_pair
from drivers.create import CreateStreamParser, drive_direct, stream_frame, stream_request, REQUESTED_IDS
from drivers.kobuki import (KobukiPacketParser, base_control, packet, speed_radius,
                            wheels_from_speed_radius)
from qbot_runtime.config.scenario import RobotModelSection
from qbot_runtime.device_url import open_device
from qbot_runtime.errors import DeviceInitError
from sim_backend.emulators.create_emulator import FULL, OFF, PASSIVE, SAFE, CreateEmulator
from sim_backend.emulators.kobuki_emulator import KobukiEmulator, firmware_wheel_speeds

MODEL = RobotModelSection()
WAIT = 5.0  # generous deadline for anything that crosses a pty


class FakeClock:
    def __init__(self, t: float = 100.0):
        self.t = t

    def now(self) -> float:
        return self.t

    def sleep_until(self, deadline: float) -> None:
        self.t = max(self.t, deadline)


class World:
    """The emulators' view of a world: wheels take the commanded speeds at once."""

    def __init__(self):
        self.lock = threading.Lock()
        self.v = (0.0, 0.0)
        self.history: list[tuple[float, float]] = []

    def set(self, v_l: float, v_r: float) -> None:
        with self.lock:
            self.v = (v_l, v_r)
            self.history.append(self.v)

    def get(self) -> tuple[float, float]:
        with self.lock:
            return self.v


def wait_for(pred, timeout: float = WAIT, step=None) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if step is not None:
            step()
        if pred():
            return True
        time.sleep(0.002)
    return pred()


def drive(base, clock: FakeClock, tau_l: float, tau_r: float):
    """A control loop step: 1 ms of fake time and one torque command."""
    def step():
        clock.t += 0.001
        base.command(tau_l, tau_r)
    return step


# ---- Create OI codec -----------------------------------------------------------------------

def test_drive_direct_bytes_right_first_big_endian():
    # R = -100 mm/s = 0xFF9C, L = 200 mm/s = 0x00C8
    assert drive_direct(0.2, -0.1) == bytes([0x91, 0xFF, 0x9C, 0x00, 0xC8])
    # clamped to +-500: R = -500 = 0xFE0C, L = 500 = 0x01F4
    assert drive_direct(1.0, -1.0) == bytes([0x91, 0xFE, 0x0C, 0x01, 0xF4])
    assert drive_direct(0.0, 0.0) == bytes([145, 0, 0, 0, 0])


def test_stream_request_and_spec_checksum_example():
    assert stream_request([35, 41, 42]) == bytes([148, 3, 35, 41, 42])
    # the OI spec's example stream frame: 19 5 29 2 25 13 0 163 sums to 0 mod 256
    assert sum(bytes([19, 5, 29, 2, 25, 13, 0, 163])) & 0xFF == 0


HAND_FRAME = bytes([19, 17, 35, 2, 22, 0x3B, 0x60, 25, 0x09, 0x60, 26, 0x0B, 0xB8,
                    41, 0xFF, 0x9C, 42, 0x00, 0xC8, 0xF1])
HAND_VALUES = {35: 2, 22: 15200, 25: 2400, 26: 3000, 41: -100, 42: 200}


def test_stream_frame_hand_computed():
    assert stream_frame(HAND_VALUES) == HAND_FRAME
    p = CreateStreamParser(REQUESTED_IDS)
    assert p.feed(HAND_FRAME) == [HAND_VALUES]
    assert p.errors == 0
    bad = bytearray(HAND_FRAME)
    bad[-1] ^= 0x01
    assert p.feed(bytes(bad)) == [] and p.bad_checksum == 1


def test_create_parser_split_feed():
    p = CreateStreamParser(REQUESTED_IDS)
    out = []
    for b in HAND_FRAME * 2:
        out += p.feed(bytes([b]))
    assert out == [HAND_VALUES, HAND_VALUES]


create_values = st.fixed_dictionaries({
    35: st.integers(0, 3), 22: st.integers(0, 65535), 25: st.integers(0, 65535),
    26: st.integers(0, 65535), 41: st.integers(-500, 500), 42: st.integers(-500, 500)}
).map(lambda d: {i: d[i] for i in REQUESTED_IDS})  # frames carry the ids in request order
no_header = st.binary(max_size=40).map(lambda b: b.replace(b"\x13", b""))


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300), st.lists(st.integers(1, 40), max_size=10))
def test_create_parser_random_bytes_never_raise(data, cuts):
    p = CreateStreamParser(REQUESTED_IDS)
    pos = 0
    for c in cuts:
        p.feed(data[pos:pos + c])
        pos += c
    p.feed(data[pos:])
    assert p.frames + p.errors >= 0 and len(p._buf) <= p.n + 3


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(no_header, create_values), min_size=1, max_size=6), no_header)
def test_create_parser_good_frames_around_garbage(chunks, tail):
    p = CreateStreamParser(REQUESTED_IDS)
    data = b"".join(g + stream_frame(v) for g, v in chunks) + tail
    assert p.feed(data) == [v for _, v in chunks]
    assert p.skipped_bytes == sum(len(g) for g, _ in chunks) + len(tail)


@settings(max_examples=300, deadline=None)
@given(st.lists(create_values, min_size=3, max_size=6), st.data())
def test_create_parser_bit_flip_drops_only_that_frame(frames, data):
    j = data.draw(st.integers(0, len(frames) - 1))
    raw = [bytearray(stream_frame(v)) for v in frames]
    i = data.draw(st.integers(0, len(raw[j]) - 1))
    raw[j][i] ^= 1 << data.draw(st.integers(0, 7))
    p = CreateStreamParser(REQUESTED_IDS)
    out = p.feed(b"".join(bytes(r) for r in raw))
    assert out == frames[:j] + frames[j + 1:]
    assert p.errors >= 1


@settings(max_examples=100, deadline=None)
@given(st.lists(create_values, min_size=1, max_size=4), st.data())
def test_create_parser_truncated(frames, data):
    raw = b"".join(stream_frame(v) for v in frames)
    cut = data.draw(st.integers(0, len(raw)))
    p = CreateStreamParser(REQUESTED_IDS)
    whole = cut // 20
    assert p.feed(raw[:cut]) == frames[:whole]
    assert p.feed(raw[cut:]) == frames[whole:]  # the rest completes the cut frame


# ---- Kobuki codec --------------------------------------------------------------------------

def test_kobuki_packet_bytes_and_checksum():
    # len 6 = sub-id, sub-len, 4 data bytes; cs = 06^01^04^64^00^00^00 = 0x67
    assert packet(base_control(100, 0)) == bytes.fromhex("AA55 06 01 04 6400 0000 67")
    # speed -200 = 0xFF38 (LE 38 FF), radius 1: cs = 06^01^04^38^FF^01^00 = 0xC5
    assert packet(base_control(-200, 1)) == bytes.fromhex("AA55 06 01 04 38FF 0100 C5")


@pytest.mark.parametrize("v_l, v_r, expected", [
    (0.0, 0.0, (0, 0)),
    (0.3, 0.3, (300, 0)),            # straight
    (-0.25, -0.25, (-250, 0)),
    (-0.1, 0.1, (100, 1)),           # pure rotation, counter-clockwise
    (0.1, -0.1, (100, -1)),          # pure rotation, clockwise
    (0.1, 0.3, (300, 230)),          # r = b/2 (vr+vl)/(vr-vl) = 115 * 0.4 / 0.2 = 230 mm
    (0.3, 0.1, (300, -230)),
    (-0.3, -0.1, (-300, -230)),      # backwards: speed is the outer (more negative) wheel
    (-0.1000, 0.1020, (101, 1)),     # radius 1.1 mm rounds into pure rotation
])
def test_speed_radius_cases(v_l, v_r, expected):
    assert speed_radius(v_l, v_r, 0.230) == expected


def test_speed_radius_huge_radius_is_straight():
    speed, radius = speed_radius(0.300, 0.301, 0.230)  # r = 115 * 601 / 1 mm > int16
    assert radius == 0 and abs(speed - 300.5) <= 0.5


@settings(max_examples=300, deadline=None)
@given(st.floats(-0.7, 0.7), st.floats(-0.7, 0.7))
def test_speed_radius_round_trips_through_the_firmware(v_l, v_r):
    speed, radius = speed_radius(v_l, v_r, 0.230)
    for l, r in (wheels_from_speed_radius(speed, radius, 0.230), firmware_wheel_speeds(speed, radius)):
        # integer mm rounding of speed (0.5 mm/s) and radius: d(inner)/d(radius) =
        # speed b / (|r| + b/2)^2, times 0.5 mm; a radius beyond int16 is driven straight
        # radius +-1 (spin) also stands for |r| < 1.5 mm: forward speed up to 1.5 mm x |omega| lost
        if radius == 0:
            tol = abs(v_r - v_l) / 2 + 0.0006
        elif abs(radius) == 1:
            tol = 0.0011 + 0.0015 * abs(v_r - v_l) / 0.230
        else:
            tol = 0.0011 + 0.5 * abs(speed) * 230.0 / (max(abs(radius), 1) + 115.0) ** 2 / 1000.0
        assert abs(l - v_l) <= tol and abs(r - v_r) <= tol


def kobuki_feedback(ts, left, right) -> bytes:
    import struct
    body = struct.pack("<HBBBHHbbBBBB", ts, 0, 0, 0, left, right, 0, 0, 0, 0, 160, 0)
    return packet(bytes([1, 15]) + body)


kobuki_frames = st.lists(st.tuples(st.integers(0, 65535), st.integers(0, 65535), st.integers(0, 65535)),
                         min_size=1, max_size=6)
no_aa = st.binary(max_size=40).map(lambda b: b.replace(b"\xaa", b""))


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300), st.lists(st.integers(1, 40), max_size=10))
def test_kobuki_parser_random_bytes_never_raise(data, cuts):
    p = KobukiPacketParser()
    pos = 0
    for c in cuts:
        p.feed(data[pos:pos + c])
        pos += c
    p.feed(data[pos:])
    assert len(p._buf) <= 259


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(no_aa, st.tuples(st.integers(0, 65535), st.integers(0, 65535),
                                           st.integers(0, 65535))), min_size=1, max_size=6), no_aa)
def test_kobuki_parser_good_packets_around_garbage(chunks, tail):
    p = KobukiPacketParser()
    data = b"".join(g + kobuki_feedback(*f) for g, f in chunks) + tail
    out = p.feed(data)
    assert [subs[0][1] for subs in out] == [kobuki_feedback(*f)[5:-1] for _, f in chunks]
    assert p.skipped_bytes == sum(len(g) for g, _ in chunks) + len(tail)


@settings(max_examples=300, deadline=None)
@given(kobuki_frames.filter(lambda f: len(f) >= 3), st.data())
def test_kobuki_parser_bit_flip_drops_only_that_packet(frames, data):
    j = data.draw(st.integers(0, len(frames) - 1))
    raw = [bytearray(kobuki_feedback(*f)) for f in frames]
    i = data.draw(st.integers(0, len(raw[j]) - 1))
    raw[j][i] ^= 1 << data.draw(st.integers(0, 7))
    # a flipped length byte is only found out once len + 4 bytes have arrived; the real
    # stream goes on, so 14 more packets (> 255 + 4 bytes) follow
    frames = frames + [(k, k, k) for k in range(14)]
    raw += [bytearray(kobuki_feedback(k, k, k)) for k in range(14)]
    p = KobukiPacketParser()
    out = p.feed(b"".join(bytes(r) for r in raw))
    expect = [kobuki_feedback(*f)[5:-1] for k, f in enumerate(frames) if k != j]
    assert [subs[0][1] for subs in out] == expect
    assert p.errors >= 1


@settings(max_examples=100, deadline=None)
@given(kobuki_frames, st.data())
def test_kobuki_parser_truncated(frames, data):
    raw = b"".join(kobuki_feedback(*f) for f in frames)
    cut = data.draw(st.integers(0, len(raw)))
    p = KobukiPacketParser()
    size = len(kobuki_feedback(0, 0, 0))
    assert len(p.feed(raw[:cut])) == cut // size
    assert len(p.feed(raw[cut:])) == len(frames) - cut // size


def test_kobuki_parser_skips_unknown_subpayloads_and_rejects_bad_lengths():
    p = KobukiPacketParser()
    both = packet(bytes([4, 2, 9, 9]) + bytes([1, 15]) + bytes(15))
    assert p.feed(both) == [[(4, bytes([9, 9])), (1, bytes(15))]]
    short = packet(bytes([1, 15]) + bytes(10))  # sub-len says 15, 10 present
    assert p.feed(short) == [] and p.malformed == 1


# ---- the torque -> wheel-speed model -------------------------------------------------------

def test_model_integrates_torques_into_wheel_speeds():
    clock = FakeClock()
    m = WheelSetpointModel(MODEL, clock, BaseLimits(v_max=0.5, accel=1.0))
    m.command(0.01, 0.01)  # first command: dt = 0
    assert m.target() == (0.0, 0.0)
    clock.t += 0.01
    m.command(0.01, 0.01)
    # F/m = (b/J_w)(tau_l + tau_r)/2 = 15 * 0.01 = 0.15 m/s^2; nu = 0.15 * 0.01
    assert m.target() == pytest.approx((0.0015, 0.0015))
    m.stop()
    clock.t += 0.01
    m.command(-0.01, 0.01)
    clock.t += 0.01
    m.command(-0.01, 0.01)
    # tau l/(2J) = 15 * 0.01 = 0.15; omega = 0.15 * 2J/l / J * dt; wheels -+ omega l/2 = -+0.0015
    assert m.target() == pytest.approx((-0.0015, 0.0015))


def test_model_clamps_keeping_the_turn_and_rejects_non_finite():
    clock = FakeClock()
    m = WheelSetpointModel(MODEL, clock, BaseLimits(v_max=0.5, accel=1.0, max_dt=1.0))
    m.command(1.0, 3.0)
    clock.t += 1.0
    m.command(1.0, 3.0)
    v_l, v_r = m.target()
    assert max(abs(v_l), abs(v_r)) == pytest.approx(0.5)
    assert v_r > v_l > 0
    assert clamp_pair(0.2, 1.0, 0.5) == pytest.approx((0.1, 0.5))
    m.command(math.nan, 1.0)
    m.command(1.0, math.inf)
    m.command("x", 1.0)
    assert m.rejected == 3 and m.target() == (0.0, 0.0)


def test_model_follows_encoders():
    clock = FakeClock()
    m = WheelSetpointModel(MODEL, clock, BaseLimits(v_max=0.5, accel=1.0, follow_tau=0.1))
    m.follow(0.2, 0.2, 0.1)  # k = 1 - e^-1
    assert m.target()[0] == pytest.approx(0.2 * (1 - math.exp(-1.0)))
    snap = WheelSetpointModel(MODEL, clock, BaseLimits(v_max=0.5, accel=1.0, follow_tau=0.0))
    snap.follow(-0.1, 0.3, 0.02)
    assert snap.target() == pytest.approx((-0.1, 0.3))
    off = WheelSetpointModel(MODEL, clock, BaseLimits(v_max=0.5, accel=1.0, follow_tau=-1.0))
    off.follow(0.3, 0.3, 0.02)
    assert off.target() == (0.0, 0.0)


def test_rate_limiter_steps():
    r = RateLimiter(accel=1.0, rate=50.0)
    assert r.step((0.1, -0.1)) == pytest.approx((0.02, -0.02))
    assert r.step((0.1, -0.01)) == pytest.approx((0.04, -0.01))
    r.reset()
    assert r.output == (0.0, 0.0)


# ---- Create against its emulator -----------------------------------------------------------

@pytest.fixture
def create_rig():
    world = World()
    with CreateEmulator(world.set, world.get) as emu:
        yield world, emu


def assert_ramp(history, v_max, max_step):
    for a, b in zip(history, history[1:]):
        for k in (0, 1):
            assert abs(b[k] - a[k]) <= max_step + 0.0011  # + mm rounding
    assert all(abs(v) <= v_max + 0.0006 for h in history for v in h)


def test_create_forward_clamped_rate_limited_and_stops(create_rig):
    world, emu = create_rig
    clock = FakeClock()
    base = open_device("base", f"create://{emu.port}?accel=2&v_max=0.3&rate=50", robot_model=MODEL, clock=clock)
    try:
        assert emu.mode == SAFE
        assert wait_for(lambda: world.get() == (0.3, 0.3), step=drive(base, clock, 1.0, 1.0))
        hist = list(world.history)
        assert_ramp(hist, 0.3, 2.0 / 50)
        assert len([h for h in hist if 0 < h[0] < 0.3]) >= 5  # it ramped, not jumped
        # wheel speeds come back: requested velocities 41/42 -> rad/s
        def requested_back():
            ws = base.wheel_speeds()
            return ws is not None and ws.left == pytest.approx(0.3 / 0.03) and ws.right == pytest.approx(10.0)
        assert wait_for(requested_back)
        info = base.info()
        assert info["oi_mode"] == "safe" and info["battery_fraction"] == pytest.approx(0.8)
        base.stop()
        assert wait_for(lambda: world.get() == (0.0, 0.0))
    finally:
        base.close()
    base.close()  # idempotent
    assert wait_for(lambda: emu.mode == PASSIVE)
    assert world.get() == (0.0, 0.0) and emu.requested == (0, 0)


def test_create_turns_the_right_way_and_close_zeroes(create_rig):
    world, emu = create_rig
    clock = FakeClock()
    base = open_device("base", f"create://{emu.port}?accel=5&mode=full", robot_model=MODEL, clock=clock)
    assert emu.mode == FULL
    assert wait_for(lambda: world.get()[1] > 0.05, step=drive(base, clock, -0.5, 0.5))
    v_l, v_r = world.get()
    assert v_l < 0 < v_r and v_l == pytest.approx(-v_r, abs=0.0011)
    base.close()
    assert world.get() == (0.0, 0.0) and wait_for(lambda: emu.mode == PASSIVE)


def test_create_non_finite_torque_dropped_counted_and_stops(create_rig):
    world, emu = create_rig
    clock = FakeClock()
    with open_device("base", f"create://{emu.port}?accel=5", robot_model=MODEL, clock=clock) as base:
        assert wait_for(lambda: world.get()[0] > 0.05, step=drive(base, clock, 1.0, 1.0))
        base.command(math.nan, 1.0)
        assert base.info()["rejected_commands"] == 1
        assert wait_for(lambda: world.get() == (0.0, 0.0))


def test_create_encoder_mode_reports_measured_speeds(create_rig):
    world, emu = create_rig
    clock = FakeClock()
    with open_device("base", f"create://{emu.port}?accel=5&v_max=0.2&wheels=encoders",
                     robot_model=MODEL, clock=clock) as base:
        assert wait_for(lambda: world.get() == (0.2, 0.2), step=drive(base, clock, 1.0, 1.0))

        def settled():
            ws = base.wheel_speeds()
            return ws is not None and abs(ws.left * 0.03 - 0.2) < 0.03 and abs(ws.right * 0.03 - 0.2) < 0.03
        assert wait_for(settled, step=drive(base, clock, 1.0, 1.0))


def test_create_garbage_on_the_line_is_counted_and_frames_continue(create_rig):
    world, emu = create_rig
    with open_device("base", f"create://{emu.port}", robot_model=MODEL, clock=FakeClock()) as base:
        emu.inject(b"\x13\x11" + bytes(range(40)) + b"\xff\x13")
        frames = base.info()["frames"]
        assert wait_for(lambda: base.parser.errors > 0 and base.info()["frames"] > frames + 3)


def test_create_emulator_mode_state_machine(create_rig):
    world, emu = create_rig
    with serial.Serial(emu.port, 57600, timeout=0.1) as port:
        port.write(bytes([131]) + drive_direct(0.1, 0.1))  # Off: Safe and Drive ignored
        port.write(bytes([128]) + drive_direct(0.1, 0.1))  # Passive: Drive ignored
        port.write(bytes([142, 35]))                        # query the mode
        assert port.read(1) == bytes([PASSIVE])
        assert emu.drive_commands == 0 and world.history == [] and emu.ignored_commands == 3
        port.write(bytes([131]) + drive_direct(0.1, -0.2) + bytes([142, 35]))
        assert port.read(1) == bytes([SAFE])
        assert world.get() == (0.1, -0.2) and emu.requested == (100, -200)
        port.write(bytes([128, 142, 35]))                   # back to Passive stops the wheels
        assert port.read(1) == bytes([PASSIVE]) and world.get() == (0.0, 0.0)
    assert emu.mode != OFF


def test_create_missing_device():
    with pytest.raises(DeviceInitError, match="does-not-exist-qbot"):
        open_device("base", "create:///dev/does-not-exist-qbot", robot_model=MODEL)


def test_create_wrong_baud(create_rig):
    world, emu = create_rig
    with pytest.raises(DeviceInitError, match=r"create://.*no answer.*19200 baud"):
        open_device("base", f"create://{emu.port}?baud=19200&timeout=0.3", robot_model=MODEL)
    assert emu.counters["ignored_bytes"] > 0 and emu.frames_sent == 0


# ---- Kobuki against its emulator -----------------------------------------------------------

@pytest.fixture
def kobuki_rig():
    world = World()
    with KobukiEmulator(world.set, world.get, encoders=(65000, 500)) as emu:
        yield world, emu


def test_kobuki_forward_clamped_rate_limited_speeds_back_and_stops(kobuki_rig):
    world, emu = kobuki_rig
    clock = FakeClock()
    base = open_device("base", f"kobuki://{emu.port}?accel=2&v_max=0.3", robot_model=MODEL, clock=clock)
    try:
        assert wait_for(lambda: world.get() == (0.3, 0.3), step=drive(base, clock, 1.0, 1.0))
        hist = list(world.history)
        assert_ramp(hist, 0.3, 2.0 / 50)
        assert len([h for h in hist if 0 < h[0] < 0.3]) >= 5
        assert emu.last_control[1] == 0  # straight: radius 0
        # encoder speeds come back through the uint16 wrap of the left encoder (65000 + 3517/s)
        samples = []

        def enough():
            ws = base.wheel_speeds()
            if ws is not None:
                samples.append(ws)
            return len(samples) >= 15
        assert wait_for(enough, step=drive(base, clock, 1.0, 1.0))
        assert emu._enc[0] > 65536  # the wrap happened while we sampled
        late = samples[-5:]
        for ws in samples:
            assert -1.0 < ws.left * 0.03 < 0.45 and -1.0 < ws.right * 0.03 < 0.45
        assert all(abs(ws.left * 0.03 - 0.3) < 0.03 and abs(ws.right * 0.03 - 0.3) < 0.03 for ws in late)
        info = base.info()
        assert info["battery_v"] == pytest.approx(16.2) and info["feedback_rate_hz"] > 10
        base.stop()
        assert wait_for(lambda: world.get() == (0.0, 0.0))
    finally:
        base.close()
    base.close()
    assert world.get() == (0.0, 0.0) and emu.last_control == (0, 0)


def test_kobuki_pure_rotation_and_nan(kobuki_rig):
    world, emu = kobuki_rig
    clock = FakeClock()
    with open_device("base", f"kobuki://{emu.port}?accel=5", robot_model=MODEL, clock=clock) as base:
        assert wait_for(lambda: world.get()[1] > 0.05, step=drive(base, clock, -0.5, 0.5))
        v_l, v_r = world.get()
        assert v_l < 0 < v_r and emu.last_control[1] == 1
        base.command(1.0, math.inf)
        assert base.info()["rejected_commands"] == 1
        assert wait_for(lambda: world.get() == (0.0, 0.0))
    assert world.get() == (0.0, 0.0)


def test_kobuki_garbage_counted(kobuki_rig):
    world, emu = kobuki_rig
    with open_device("base", f"kobuki://{emu.port}", robot_model=MODEL, clock=FakeClock()) as base:
        emu.inject(b"\xaa\x55\x11" + bytes(range(30)))
        n = base.info()["packets"]
        assert wait_for(lambda: base.parser.errors > 0 and base.info()["packets"] > n + 3)


def test_kobuki_missing_device():
    with pytest.raises(DeviceInitError, match="does-not-exist-qbot"):
        open_device("base", "kobuki:///dev/does-not-exist-qbot", robot_model=MODEL)


def test_kobuki_wrong_baud(kobuki_rig):
    world, emu = kobuki_rig
    with pytest.raises(DeviceInitError, match=r"kobuki://.*no answer.*57600 baud"):
        open_device("base", f"kobuki://{emu.port}?baud=57600&timeout=0.3", robot_model=MODEL)
    assert emu.packets_sent == 0 and emu.controls == 0
