"""MAVLink 2 state packets: dialect generation, signing, drop reasons, fuzzing, neighbour table."""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import struct
import subprocess
import sys
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from qbot_runtime.errors import ConfigError, PacketError
from qbot_runtime.comm.mavlink_codec import (
    DIALECT_XML, MSG_ID, SIGNING_EPOCH, BadSignature, ConflictingSender, MalformedPacket, MavlinkCodec,
    OwnIdPacket, ReplayedPacket, StalePacket, UnknownSender, UnsignedPacket, default_cache_dir, load_dialect,
    load_key,
)
from qbot_runtime.comm.neighbour_table import NeighbourTable
from qbot_runtime.comm.packets import StateMessage

KEY = hashlib.sha256(b"qbot lab key").digest()
OTHER_KEY = hashlib.sha256(b"not the lab key").digest()
T0 = 1_750_000_000.0  # a wall-clock time in 2025


class Wall:
    """A settable wall clock (Unix seconds) for signing timestamps."""

    def __init__(self, t: float = T0):
        self.t = t

    def __call__(self) -> float:
        return self.t


@pytest.fixture(scope="module")
def dialect(tmp_path_factory):
    return load_dialect(cache_dir=tmp_path_factory.mktemp("mavgen"))


def codec(dialect, sysid=1, key=KEY, wall=None, **kw):
    return MavlinkCodec(sysid, key=key, clock=wall or Wall(), dialect=dialect, **kw)


def state(sender=1, seq=0, events=7, t=12.345, pos=(1.5, -2.25), vel=(0.3, -0.2), est=(10.0, 11.0)):
    return StateMessage(sender, t, pos, vel, est, events, seq)


def f32(v):
    return float(np.float32(v))


# -- the dialect and the wire format ---------------------------------------------------------
def test_round_trip_signed_and_unsigned(dialect):
    for key in (KEY, None):
        tx, rx = codec(dialect, 3, key), codec(dialect, 4, key)
        msg = state(sender=3, seq=201, events=300, t=4_294_967.5, pos=(12.3456, -7.25),
                    vel=(0.1234, -2.9996), est=(29.9, 0.01))
        out = rx.decode(tx.encode(msg))
        assert out.sender == 3 and out.seq == 201
        assert out.events == 300 % 256
        assert out.time == pytest.approx(4_294_967.5 % 4_294_967.296)  # ms mod 2^32
        assert out.position == (f32(12.3456), f32(-7.25))
        assert out.estimate == (f32(29.9), f32(0.01))
        assert out.velocity == (0.123, -3.0)  # 1 mm/s resolution
        assert rx.counters.accepted == 1 and rx.counters.dropped == 0
        assert tx.counters.encoded == 1


def test_sizes_fit_one_zigbee_broadcast(dialect):
    signed, unsigned = codec(dialect), codec(dialect, key=None)
    # 25 bytes of the first dialect, then the extension uint16 spread
    assert signed.payload_size == unsigned.payload_size == 27
    wide = dataclasses.replace(state(), spread=12.345)  # 12345 mm: both bytes non-zero
    assert len(unsigned.encode(wide)) == unsigned.size == 39
    assert len(signed.encode(wide)) == signed.size == 52
    assert signed.size <= 84
    # without a spread the extension is zero and cut: the frame of the first dialect
    assert len(unsigned.encode(state())) == 37 and len(signed.encode(state())) == 50
    # MAVLink 2 cuts trailing zero bytes: events (the last byte on the wire) = 0
    short = signed.encode(state(events=256))
    assert len(short) == 49 and short[1] == 24
    assert codec(dialect, 2).decode(short).events == 0
    assert len(unsigned.encode(state(events=0))) == 36


@pytest.mark.parametrize("spread,sent", [(None, None), (0.1234, 0.123), (0.0, 0.001), (1e-9, 0.001),
                                          (70.0, 65.535), (float("nan"), None)])
def test_spread_round_trip_saturates_and_zero_means_not_sent(dialect, spread, sent):
    msg = dataclasses.replace(state(), spread=spread)
    out = codec(dialect, 2).decode(codec(dialect).encode(msg))
    assert out.spread == sent


def test_wire_layout_by_hand(dialect):
    """Header, field order, CRC_EXTRA and signature recomputed from the MAVLink 2 spec."""
    from pymavlink.generator.mavcrc import x25crc

    wall = Wall(T0)
    frame = codec(dialect, 9, wall=wall).encode(
        state(sender=9, seq=77, events=5, t=1.0, pos=(1.0, 2.0), vel=(-0.5, 0.25), est=(3.0, 4.0)))
    assert frame[0] == 0xFD and frame[1] == 25 and frame[2] == 0x01 and frame[3] == 0
    assert frame[4] == 77 and frame[5] == 9 and frame[6] == 1
    assert int.from_bytes(frame[7:10], "little") == MSG_ID == 42100
    assert frame[10:35] == struct.pack("<IffffhhB", 1000, 1.0, 2.0, 3.0, 4.0, -500, 250, 5)
    # CRC_EXTRA: X.25 of "QBOT_STATE " and "type name " of each field in wire order
    crc = x25crc()
    crc.accumulate_str("QBOT_STATE ")
    for typ, name in (("uint32_t", "time_boot_ms"), ("float", "x"), ("float", "y"), ("float", "px"),
                      ("float", "py"), ("int16_t", "vx"), ("int16_t", "vy"), ("uint8_t", "events")):
        crc.accumulate_str(typ + " ")
        crc.accumulate_str(name + " ")
    extra = (crc.crc & 0xFF) ^ (crc.crc >> 8)
    check = x25crc(frame[1:35])
    check.accumulate(bytes([extra]))
    assert frame[35:37] == check.crc.to_bytes(2, "little")
    # signature: link id, 48-bit timestamp in 10 us since 2015, SHA-256 truncated to 48 bits
    assert frame[37] == 0
    assert int.from_bytes(frame[38:44], "little") == int((T0 - SIGNING_EPOCH) * 1e5)
    assert frame[44:50] == hashlib.sha256(KEY + frame[:44]).digest()[:6]


def test_pymavlink_reads_our_frames_and_we_read_pymavlink_frames(dialect):
    frame = codec(dialect, 5, link_id=3).encode(state(sender=5, seq=9))
    mav = dialect.MAVLink(None)
    mav.signing.secret_key = KEY
    (m,) = mav.parse_buffer(frame)
    assert m.get_type() == "QBOT_STATE" and m._signed and m._link_id == 3
    assert (m.get_srcSystem(), m.get_seq(), m.x, m.vx, m.events) == (5, 9, 1.5, 300, 7)

    sender = dialect.MAVLink(None, srcSystem=6, srcComponent=1)
    sender.signing.secret_key, sender.signing.sign_outgoing = KEY, True
    sender.signing.timestamp = int((T0 - SIGNING_EPOCH) * 1e5)
    sender.seq = 4
    raw = dialect.MAVLink_qbot_state_message(2500, 1.0, 2.0, -10, 20, 3.0, 4.0, 1).pack(sender)
    out = codec(dialect, 1).decode(raw)
    assert out == StateMessage(6, 2.5, (1.0, 2.0), (-0.01, 0.02), (3.0, 4.0), 1, 4)


def test_signing_timestamps_strictly_increase(dialect):
    wall = Wall(T0)
    tx = codec(dialect, wall=wall)

    def stamp(frame):
        return int.from_bytes(frame[-12:-6], "little")

    a = stamp(tx.encode(state(seq=0)))
    b = stamp(tx.encode(state(seq=1)))  # the clock did not move
    wall.t -= 30.0  # ... or went back
    c = stamp(tx.encode(state(seq=2)))
    wall.t += 60.0
    d = stamp(tx.encode(state(seq=3)))
    assert a == int((T0 - SIGNING_EPOCH) * 1e5)
    assert a < b < c < d and d == int((T0 + 30.0 - SIGNING_EPOCH) * 1e5)


def test_encode_refuses_bad_states(dialect):
    tx = codec(dialect, 2)
    for bad in (state(sender=2, pos=(math.nan, 0.0)), state(sender=2, est=(0.0, math.inf)),
                state(sender=2, vel=(40.0, 0.0)), state(sender=2, pos=(1e39, 0.0)),
                state(sender=2, t=math.inf), state(sender=3)):
        with pytest.raises(PacketError):
            tx.encode(bad)
    assert tx.counters.encoded == 0
    with pytest.raises(ConfigError):
        MavlinkCodec(0, dialect=dialect)
    with pytest.raises(ConfigError, match="32 bytes"):
        MavlinkCodec(1, key=b"short", dialect=dialect)


# -- drop reasons ------------------------------------------------------------------------------
def test_wrong_key_unsigned_and_replay_are_dropped_and_counted(dialect):
    rx = codec(dialect, 1)
    forged = codec(dialect, 2, key=OTHER_KEY).encode(state(sender=2))
    with pytest.raises(BadSignature):
        rx.decode(forged)
    unsigned = codec(dialect, 2, key=None).encode(state(sender=2))
    with pytest.raises(UnsignedPacket):
        rx.decode(unsigned)
    good = codec(dialect, 2).encode(state(sender=2))
    assert rx.decode(good).sender == 2
    with pytest.raises(ReplayedPacket):
        rx.decode(good)
    c = rx.counters
    assert (c.accepted, c.bad_signature, c.unsigned, c.replayed, c.malformed) == (1, 1, 1, 1, 0)
    assert c.dropped == 3 and c.as_dict()["dropped"] == 3
    assert all(isinstance(e, PacketError) for e in (BadSignature(), UnsignedPacket(), ReplayedPacket()))


def test_allow_unsigned_and_keyless_codec(dialect):
    unsigned = codec(dialect, 2, key=None).encode(state(sender=2))
    lenient = codec(dialect, 1, allow_unsigned=True)
    assert lenient.decode(unsigned).sender == 2
    assert lenient.counters.unsigned_accepted == 1
    with pytest.raises(BadSignature):  # signed frames are still checked
        lenient.decode(codec(dialect, 2, key=OTHER_KEY).encode(state(sender=2)))
    keyless = codec(dialect, 1, key=None)
    assert keyless.decode(codec(dialect, 2, key=OTHER_KEY).encode(state(sender=2))).sender == 2


def test_far_future_forgery_does_not_lock_out_the_real_sender(dialect):
    wall = Wall(T0)
    real = codec(dialect, 2, wall=wall)
    rx = codec(dialect, 1, wall=Wall(T0))
    assert rx.decode(real.encode(state(sender=2, seq=0))).seq == 0
    far = T0 + 10 * 365 * 86400.0
    # 1. a real frame with its timestamp moved ten years ahead (signature left as it was)
    frame = bytearray(real.encode(state(sender=2, seq=1)))
    frame[-12:-6] = int((far - SIGNING_EPOCH) * 1e5).to_bytes(6, "little")
    with pytest.raises(BadSignature):
        rx.decode(bytes(frame))
    # 2. a frame signed with the wrong key, same system/component/link, far-future clock
    attacker = codec(dialect, 2, key=OTHER_KEY, wall=Wall(far))
    with pytest.raises(BadSignature):
        rx.decode(attacker.encode(state(sender=2, seq=2)))
    # the real sender, one millisecond later, is still heard
    wall.t += 0.001
    assert rx.decode(real.encode(state(sender=2, seq=3))).seq == 3
    assert rx.counters.bad_signature == 2 and rx.counters.replayed == 0
    # control: a *genuine* far-future frame does move the stream, so the check above could fail
    assert rx.decode(codec(dialect, 2, wall=Wall(far)).encode(state(sender=2, seq=4))).seq == 4
    wall.t += 0.001
    with pytest.raises(ReplayedPacket):
        rx.decode(real.encode(state(sender=2, seq=5)))


def test_streams_and_new_stream_window(dialect):
    rx = codec(dialect, 1, wall=Wall(T0))
    # streams are (system, component, link): the same timestamp on another link is new
    a = codec(dialect, 2, wall=Wall(T0), link_id=0).encode(state(sender=2))
    b = codec(dialect, 2, wall=Wall(T0), link_id=1).encode(state(sender=2))
    c = codec(dialect, 3, wall=Wall(T0)).encode(state(sender=3))
    assert [rx.decode(f).sender for f in (a, b, c)] == [2, 2, 3]
    # a new stream may start at most 60 s behind the local time (for a receiver that has
    # been running longer than that), and never before the receiver started
    early = codec(dialect, 1, wall=Wall(T0), start=T0 - 300.0)
    old = codec(dialect, 4, wall=Wall(T0 - 120.0)).encode(state(sender=4))
    with pytest.raises(ReplayedPacket, match="old timestamp"):
        early.decode(old)
    assert early.decode(codec(dialect, 4, wall=Wall(T0 - 30.0)).encode(state(sender=4))).sender == 4
    with pytest.raises(ReplayedPacket, match="before this receiver"):
        rx.decode(codec(dialect, 4, wall=Wall(T0 - 30.0)).encode(state(sender=4)))
    assert codec(dialect, 1, wall=Wall(T0), new_stream_window_s=None).decode(old).sender == 4


# -- freshness, own id, two senders with one id (issue 9, items 4 and 5) ------------------------
def test_a_capture_replayed_to_a_robot_started_after_it_is_refused(dialect):
    """Robot 2's frames recorded over 1 s and sent again 1.5 to 14 s later, after robot 2
    exited, to a robot 1 started after the recording: none is taken as a neighbour."""
    wall = Wall(T0)
    robot2 = codec(dialect, 2, wall=wall)
    capture = []
    for i in range(100):
        wall.t = T0 + i * 0.01
        capture.append(robot2.encode(state(sender=2, seq=i)))
    for delay in (1.5, 4.0, 14.0):
        rx = codec(dialect, 1, wall=Wall(T0 + 1.0 + delay))  # started after the capture
        for frame in capture:
            with pytest.raises(ReplayedPacket, match="before this receiver"):
                rx.decode(frame, "0013A20040000099")
        assert rx.counters.accepted == 0 and rx.counters.replayed == len(capture)
    # control: the same frames reach a receiver that was already running when they were sent
    live = codec(dialect, 1, wall=Wall(T0 + 0.5), start=T0 - 1.0)
    assert [live.decode(f).seq for f in capture[:3]] == [0, 1, 2]


def test_max_age_refuses_old_and_future_frames_and_costs_no_bytes(dialect):
    wall = Wall(T0)
    tx = codec(dialect, 2, wall=wall, max_age_s=0.5)
    rx_wall = Wall(T0)
    rx = codec(dialect, 1, wall=rx_wall, max_age_s=0.5, start=T0 - 10.0)
    frames = [tx.encode(state(sender=2, seq=i)) for i in range(4)]
    assert len(frames[0]) == 50  # the rule reads the signing timestamp the frame already has
    rx_wall.t = T0 + 0.4
    assert rx.decode(frames[0]).seq == 0  # 0.4 s old: fresh enough
    rx_wall.t = T0 + 0.6
    with pytest.raises(StalePacket) as info:
        rx.decode(frames[1], "10.0.0.2:15500")
    assert info.value.sender == 2 and info.value.source == "10.0.0.2:15500"
    assert info.value.age == pytest.approx(0.6, abs=1e-4)
    rx_wall.t = T0 - 0.6  # the receiver's clock 0.6 s behind the sender's
    with pytest.raises(StalePacket, match=r"-0\.6"):
        rx.decode(frames[2])
    rx_wall.t = T0
    assert rx.decode(frames[3]).seq == 3
    assert (rx.counters.accepted, rx.counters.stale, rx.counters.replayed) == (2, 2, 0)
    # a stale frame changes nothing: the stream is where the last accepted frame left it
    assert rx.decode(tx.encode(state(sender=2, seq=4))).seq == 4


def test_with_max_age_outgoing_timestamps_follow_the_clock_not_what_was_heard(dialect):
    """A teammate whose clock runs 0.9 s ahead must not drag this robot's timestamps ahead
    (which would take them past max_age for a third robot whose clock is right)."""
    ahead = codec(dialect, 2, wall=Wall(T0 + 0.9), max_age_s=1.0)
    for max_age, expect in ((1.0, T0), (None, T0 + 0.9)):
        me = codec(dialect, 1, wall=Wall(T0), max_age_s=max_age, start=T0 - 1.0)
        me.decode(ahead.encode(state(sender=2)))
        stamp = int.from_bytes(me.encode(state(sender=1))[-12:-6], "little")
        assert stamp == pytest.approx(int((expect - SIGNING_EPOCH) * 1e5), abs=2)


def test_frames_bearing_the_receivers_own_id_never_pass(dialect):
    wall = Wall(T0)
    me = codec(dialect, 1, wall=wall)
    mine = [me.encode(state(sender=1, seq=i)) for i in range(200)]
    rx = codec(dialect, 1, wall=Wall(T0 + 0.001), start=T0 - 1.0)  # a robot with the same id
    for frame in mine:
        with pytest.raises(OwnIdPacket):
            rx.decode(frame, "0013A20040000005")
    assert rx.counters.own_id == 200 and rx.counters.accepted == 0
    rec = rx.conflicts[1]
    assert rec.sources == {"0013A20040000005": 200} and rec.bound == "" and rec.dropped == 200
    assert rx.active_conflicts() == [1]
    # a forged frame with the own id is only a bad signature, and no conflict
    forged = codec(dialect, 1, key=OTHER_KEY).encode(state(sender=1))
    quiet = codec(dialect, 1)
    with pytest.raises(BadSignature):
        quiet.decode(forged, "somewhere")
    assert quiet.conflicts == {} and quiet.counters.own_id == 0
    # without a key (bench mode) the own id is refused all the same
    with pytest.raises(OwnIdPacket):
        codec(dialect, 1, key=None).decode(codec(dialect, 1, key=None).encode(state(sender=1)))


def test_two_senders_with_one_id_the_second_is_dropped_and_recorded(dialect):
    wall = Wall(T0)
    first, second = codec(dialect, 2, wall=wall), codec(dialect, 2, wall=wall)
    rx = codec(dialect, 1, wall=wall, start=T0 - 1.0)
    got, refused = [], []
    for i in range(40):  # interleaved, 5 ms apart, each at its own place
        wall.t = T0 + i * 0.005
        sender, src, pos = (first, "0013A20040000002", (1.0, 1.0)) if i % 2 == 0 else \
            (second, "0013A200400000F2", (1.7, 1.0))
        try:
            got.append(rx.decode(sender.encode(state(sender=2, seq=i, pos=pos)), src))
        except ConflictingSender as exc:
            refused.append((exc.sender, exc.source))
    assert len(got) == 20 and all(m.position == (1.0, 1.0) for m in got)  # no jumping ghost
    assert refused == [(2, "0013A200400000F2")] * 20
    rec = rx.conflicts[2]
    assert rec.bound == "0013A20040000002" and rec.dropped == 20
    assert rec.sources == {"0013A20040000002": 19, "0013A200400000F2": 20}  # counted from the first conflict
    assert rec.first_seen == pytest.approx(T0 + 0.005) and rec.last_seen == pytest.approx(T0 + 0.195)
    assert rx.counters.conflict == 20 and rx.counters.accepted == 20
    # the first sender falls silent for longer than rebind_after_s: the id moves (a restart)
    wall.t += 1.5
    assert rx.decode(second.encode(state(sender=2, seq=99)), "0013A200400000F2").seq == 99
    assert rx.counters.rebinds == 1 and rx.active_conflicts(within_s=1.0) == []
    assert rx.active_conflicts(within_s=5.0) == [2]
    wall.t += 0.01
    with pytest.raises(ConflictingSender):  # and now the old source is the intruder
        rx.decode(first.encode(state(sender=2, seq=100)), "0013A20040000002")


def test_a_second_sender_ahead_in_time_cannot_lock_out_the_first(dialect):
    """The conflict check comes before the stream's timestamp moves: a second sender whose
    clock runs ahead does not make the first one's frames look replayed."""
    wall = Wall(T0)
    first = codec(dialect, 2, wall=wall)
    ahead = codec(dialect, 2, wall=Wall(T0 + 30.0))
    rx = codec(dialect, 1, wall=wall, start=T0 - 1.0)
    assert rx.decode(first.encode(state(sender=2, seq=0)), "a").seq == 0
    with pytest.raises(ConflictingSender):
        rx.decode(ahead.encode(state(sender=2, seq=1)), "b")
    wall.t += 0.01
    assert rx.decode(first.encode(state(sender=2, seq=2)), "a").seq == 2
    assert rx.counters.replayed == 0
    # control: without sources the codec cannot tell them apart, and the stream does move
    blind = codec(dialect, 1, wall=wall, start=T0 - 1.0)
    blind.decode(ahead.encode(state(sender=2, seq=3)))
    wall.t += 0.01
    with pytest.raises(ReplayedPacket):
        blind.decode(first.encode(state(sender=2, seq=4)))


def test_cheap_checks_come_first(dialect):
    """Junk and strangers cost a header check; a forged frame one SHA-256, before the CRC."""
    rx = codec(dialect, 1, team=(1, 2, 3))
    stranger = codec(dialect, 99, key=OTHER_KEY).encode(state(sender=99))
    with pytest.raises(UnknownSender):
        rx.decode(stranger)
    forged = bytearray(codec(dialect, 2, key=OTHER_KEY).encode(state(sender=2)))
    forged[35] ^= 0xFF  # a CRC that is wrong as well
    with pytest.raises(BadSignature):
        rx.decode(bytes(forged))
    c = rx.counters
    assert (c.unknown_sender, c.bad_signature, c.malformed) == (1, 1, 0)
    good = codec(dialect, 3).encode(state(sender=3))
    assert rx.decode(good).sender == 3
    with pytest.raises(ConfigError):
        MavlinkCodec(1, key=KEY, max_age_s=0.0, dialect=dialect)


def _resign(frame: bytes, key=KEY) -> bytes:
    """Recompute the signature after editing a signed frame (what a key holder could do)."""
    return frame[:-6] + hashlib.sha256(key + frame[:-6]).digest()[:6]


def _recrc(dialect, frame: bytes, extra=None) -> bytes:
    from pymavlink.generator.mavcrc import x25crc

    n = frame[1]
    crc = x25crc(frame[1:10 + n])
    crc.accumulate(bytes([dialect.MAVLink_qbot_state_message.crc_extra if extra is None else extra]))
    return frame[:10 + n] + crc.crc.to_bytes(2, "little") + frame[12 + n:]


def test_malformed_frames(dialect):
    rx = codec(dialect, 1, key=None)
    good = codec(dialect, 2, key=None).encode(state(sender=2))
    other_id = bytearray(good)
    other_id[7:10] = (0).to_bytes(3, "little")  # HEARTBEAT's id, CRC made valid for it
    nan = dialect.MAVLink(None, srcSystem=2, srcComponent=1)
    nan_frame = dialect.MAVLink_qbot_state_message(0, math.nan, 0.0, 0, 0, 1.0, 1.0, 1).pack(nan)
    bad_flags = bytearray(good)
    bad_flags[2] = 0x02
    cases = {
        "empty": b"",
        "short": good[:11],
        "MAVLink 1": b"\xfe" + good[1:],
        "flags": _recrc(dialect, bytes(bad_flags)),
        "too long": good + b"\0",
        "truncated": good[:-1],
        "length byte": good[:1] + bytes([good[1] - 1]) + good[2:],
        "CRC": good[:-1] + bytes([good[-1] ^ 0x01]),
        "message id": _recrc(dialect, bytes(other_id), extra=50),
        "NaN": nan_frame,
        "not bytes": None,
    }
    for name, data in cases.items():
        with pytest.raises(MalformedPacket):
            rx.decode(data)
    assert rx.counters.malformed == len(cases) and rx.counters.accepted == 0
    assert rx.decode(good).sender == 2  # and the parser still works


def test_round_trip_keeps_every_field(dialect):
    msg = state(sender=1, pos=(1.0, 2.0), vel=(0.5, 0.25), est=(3.0, 4.0), t=2.0, seq=3)
    assert codec(dialect, 2).decode(codec(dialect, 1).encode(msg)) == msg


# -- fuzzing -----------------------------------------------------------------------------------
FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FUZZ
@given(data=st.binary(max_size=120))
def test_fuzz_random_bytes_only_packet_errors(dialect, data):
    for key in (KEY, None):
        rx = MavlinkCodec(1, key=key, clock=Wall(), dialect=dialect)
        try:
            rx.decode(data)
        except PacketError:
            pass
        assert rx.counters.accepted + rx.counters.dropped == 1


@FUZZ
@given(data=st.data())
def test_fuzz_truncated_and_bit_flipped_signed_frames_are_refused(dialect, data):
    frame = MavlinkCodec(2, key=KEY, clock=Wall(), dialect=dialect).encode(state(sender=2))
    if data.draw(st.booleans(), label="truncate"):
        cut = data.draw(st.integers(0, len(frame) - 1), label="length")
        bad = frame[:cut]
    else:
        bits = data.draw(st.sets(st.integers(0, 8 * len(frame) - 1), min_size=1, max_size=8), label="bits")
        buf = bytearray(frame)
        for b in bits:
            buf[b // 8] ^= 1 << (b % 8)
        bad = bytes(buf)
    rx = MavlinkCodec(1, key=KEY, clock=Wall(), dialect=dialect)
    with pytest.raises(PacketError):
        rx.decode(bad)
    assert rx.counters.dropped == 1
    assert rx.decode(frame).sender == 2  # the intact frame after it is still delivered


@FUZZ
@given(items=st.lists(st.one_of(st.binary(max_size=60), st.none()), max_size=12))
def test_fuzz_good_frames_between_garbage_are_delivered(dialect, items):
    wall = Wall()
    tx = MavlinkCodec(2, key=KEY, clock=wall, dialect=dialect)
    rx = MavlinkCodec(1, key=KEY, clock=wall, dialect=dialect)
    got, sent = [], 0
    for item in items:
        if item is None:  # a good frame
            wall.t += 0.001
            data, sent = tx.encode(state(sender=2, seq=sent)), sent + 1
        else:
            data = item
        try:
            got.append(rx.decode(data).seq)
        except PacketError:
            pass
    assert got == list(range(sent))
    assert rx.counters.dropped == len(items) - sent


# -- key files ---------------------------------------------------------------------------------
def test_load_key_raw_and_hex(tmp_path):
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    hexfile = tmp_path / "hex.key"
    hexfile.write_text(KEY.hex().upper() + "\n")
    assert load_key(raw) == KEY and load_key(hexfile) == KEY


@pytest.mark.parametrize("content", [b"", KEY[:31], KEY + b"x", KEY.hex().encode()[:63]])
def test_load_key_wrong_size_is_one_clear_error(tmp_path, content):
    path = tmp_path / "robot.key"
    path.write_bytes(content)
    with pytest.raises(ConfigError) as err:
        load_key(path)
    assert str(path) in str(err.value) and f"{len(content)} bytes" in str(err.value)


def test_load_key_not_hex_or_missing(tmp_path):
    path = tmp_path / "robot.key"
    path.write_text("z" * 64)
    with pytest.raises(ConfigError, match="not hexadecimal"):
        load_key(path)
    with pytest.raises(ConfigError, match="cannot read"):
        load_key(tmp_path / "absent.key")


# -- generation and the cache ------------------------------------------------------------------
def test_cache_dir_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("QBOT_RUNTIME_CACHE_DIR", str(tmp_path / "c"))
    assert default_cache_dir() == tmp_path / "c"
    monkeypatch.delenv("QBOT_RUNTIME_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir() == tmp_path / "xdg" / "qbot-runtime"


def test_generated_once_into_a_hashed_directory(tmp_path):
    mod = load_dialect(cache_dir=tmp_path)
    (entry,) = [p for p in tmp_path.iterdir()]
    assert entry.name.startswith("mavgen-qbot-") and (entry / "qbot.py").is_file()
    assert "DO NOT EDIT" in (entry / "qbot.py").read_text()
    assert mod.MAVLINK_MSG_ID_QBOT_STATE == MSG_ID
    # a damaged entry is regenerated
    (entry / "qbot.py").write_text("raise RuntimeError('damaged')\n")
    from qbot_runtime.comm import mavlink_codec

    mavlink_codec._load_cached.cache_clear()  # as a new process would
    mod2 = load_dialect(cache_dir=tmp_path)
    assert mod2.MAVLINK_MSG_ID_QBOT_STATE == MSG_ID
    assert "DO NOT EDIT" in (entry / "qbot.py").read_text()


def test_the_compiled_copy_is_loaded_without_compiling_and_a_damaged_one_is_rewritten(tmp_path, monkeypatch):
    from qbot_runtime.comm import mavlink_codec
    from qbot_runtime.comm.station_messages import Command, StationCommand

    mod = load_dialect(cache_dir=tmp_path)
    (entry,) = list(tmp_path.iterdir())
    (copy,) = [p for p in entry.iterdir() if p.suffix == ".code"]
    assert copy.name == f"qbot.{sys.implementation.cache_tag}.code"
    assert [p.name for p in entry.iterdir() if p.name.startswith(".")] == []  # no temporary file left

    def frames(dialect):
        wall = Wall()
        codec = MavlinkCodec(250, key=KEY, clock=wall, component_id=2, station_id=250, team=[1, 2, 3],
                             dialect=dialect)
        return [codec.encode(StationCommand(250, 77, 1, Command.STOP)),
                codec.encode(StationCommand(250, 77, 2, Command.STOP, targets=frozenset({2})))]

    compiled = []
    real_compile = compile

    def counting(*args, **kwargs):
        compiled.append(args[1])
        return real_compile(*args, **kwargs)

    monkeypatch.setattr(mavlink_codec, "compile", counting, raising=False)
    mavlink_codec._load_cached.cache_clear()  # as a new process would
    again = load_dialect(cache_dir=tmp_path)
    assert compiled == [] and again is not mod and again.MAVLINK_MSG_ID_QBOT_STATE == MSG_ID
    assert frames(again) == frames(mod)  # the same bytes, signatures included

    data = bytearray(copy.read_bytes())
    data[-5] ^= 0xFF  # one byte of the code changed: its digest no longer matches
    copy.write_bytes(bytes(data))
    mavlink_codec._load_cached.cache_clear()
    third = load_dialect(cache_dir=tmp_path)
    assert compiled == [str(entry / "qbot.py")] and frames(third) == frames(mod)
    assert copy.read_bytes() != bytes(data)  # written afresh
    mavlink_codec._load_cached.cache_clear()
    load_dialect(cache_dir=tmp_path)
    assert len(compiled) == 1  # and used again


def test_the_pymavlink_version_of_the_cache_key_is_read_without_importlib_metadata(tmp_path, monkeypatch):
    from importlib.metadata import version

    from qbot_runtime.comm import mavlink_codec

    assert mavlink_codec._pymavlink_version() == version("pymavlink")
    site = tmp_path / "site"
    (site / "qbot_fake_pkg").mkdir(parents=True)
    (site / "qbot_fake_pkg" / "__init__.py").write_text("")
    (site / "qbot_fake_pkg-1.2.3.dist-info").mkdir()
    (site / "qbot_fake_pkg-1.2.3.dist-info" / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: qbot_fake_pkg\nVersion: 1.2.3\n\nVersion: 9 (the description)\n")
    monkeypatch.syspath_prepend(str(site))
    assert mavlink_codec._dist_info_version("qbot_fake_pkg") == "1.2.3"
    (site / "qbot_fake_pkg-1.2.4.dist-info").mkdir()  # two installs side by side: not for this reader
    assert mavlink_codec._dist_info_version("qbot_fake_pkg") is None
    assert mavlink_codec._dist_info_version("qbot_no_such_pkg") is None
    load_dialect(cache_dir=tmp_path / "cache")  # generated (pymavlink's mavgen) once, then only loaded
    code = ("import sys; from qbot_runtime.comm.mavlink_codec import MavlinkCodec; MavlinkCodec(1);"
            "print('importlib.metadata' in sys.modules, 'pymavlink' in sys.modules)")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         env={**os.environ, "QBOT_RUNTIME_CACHE_DIR": str(tmp_path / "cache")})
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["False", "False"]


def test_unwritable_cache_falls_back_to_a_private_directory(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    mod = load_dialect(cache_dir=blocker / "cache")
    assert mod.MAVLINK_MSG_ID_QBOT_STATE == MSG_ID


def test_bad_dialect_is_a_config_error(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<mavlink><messages><message id='1'/></messages></mavlink>")
    with pytest.raises(ConfigError, match="mavgen failed"):
        load_dialect(bad, cache_dir=tmp_path / "c")


def test_processes_generating_at_once(tmp_path):
    cache = tmp_path / "shared"
    code = ("import sys; from qbot_runtime.comm.mavlink_codec import MavlinkCodec;"
            "from qbot_runtime.comm.packets import StateMessage as S;"
            "c = MavlinkCodec(1, key=None);"
            "sys.stdout.write(c.encode(S(1, 1.0, (1.0, 2.0), (0.0, 0.0), (3.0, 4.0), 1, 0)).hex())")
    env = {**os.environ, "QBOT_RUNTIME_CACHE_DIR": str(cache)}
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE) for _ in range(4)]
    outs = [p.communicate(timeout=60) for p in procs]
    assert [p.returncode for p in procs] == [0] * 4, [e.decode() for _, e in outs]
    assert len({o for o, _ in outs}) == 1 and outs[0][0]
    (entry,) = list(cache.iterdir())  # one entry, no temporary directories left behind
    assert entry.name.startswith("mavgen-qbot-") and (entry / "qbot.py").is_file()


def test_dialect_file_is_shipped_next_to_the_codec():
    assert DIALECT_XML.is_file() and "QBOT_STATE" in DIALECT_XML.read_text()


# -- neighbour table ---------------------------------------------------------------------------
def test_neighbour_table_counts_loss_with_gaps_and_wraparound():
    table = NeighbourTable(timeout_s=0.0)
    seqs = [250, 251, 253, 255, 0, 4, 4, 2, 5]  # lost: 252, 254, 1 2 3; 4 twice; 2 late
    for i, s in enumerate(seqs):
        entry = table.update(state(sender=7, seq=s), now=float(i))
    assert entry.packets == 9 and entry.lost == 1 + 1 + 3
    assert entry.duplicates == 1 and entry.late == 1
    assert entry.msg.seq == 5 and entry.received == 8.0 and entry.age(10.5) == 2.5
    assert entry.loss_ratio == pytest.approx(5 / (7 + 5))
    assert table.expire(1e9) == [] and 7 in table  # timeout 0: never expires


def test_neighbour_table_takes_a_newer_state_after_a_long_silence():
    """A sender out of earshot for 128+ packets comes back with a seq jump >= 128: not 'late'."""
    table = NeighbourTable(timeout_s=0.0)
    table.update(state(sender=5, seq=10, t=1.0), now=1.0)
    entry = table.update(state(sender=5, seq=10 + 200, t=9.0), now=9.0)  # 199 packets never heard
    assert entry.msg.seq == 210 and entry.resyncs == 1 and entry.late == 0
    entry = table.update(state(sender=5, seq=150, t=5.0), now=9.1)  # a truly late one is still refused
    assert entry.msg.seq == 210 and entry.late == 1


def test_neighbour_table_expiry():
    table = NeighbourTable(timeout_s=0.5)
    table.update(state(sender=2, seq=0), now=0.0)
    table.update(state(sender=3, seq=0), now=0.4)
    assert table.senders() == [2, 3] and table.age(2, 0.45) == pytest.approx(0.45)
    assert table.expire(0.5) == [] and len(table) == 2  # not *longer* than the timeout yet
    assert table.expire(0.6) == [2] and table.senders() == [3] and table.age(2, 0.6) is None
    # a sender back after a silence starts afresh (its sequence gap means nothing)
    entry = table.update(state(sender=3, seq=100), now=2.0)
    assert entry.lost == 0 and entry.packets == 1 and table.expired == 2
    assert [m.sender for m in table.messages()] == [3] and [e.sender for e in table] == [3]
    with pytest.raises(ValueError):
        NeighbourTable(-1.0)


def test_neighbour_table_with_the_codec_reproducible_loss(dialect):
    """Frames lost at random (seeded) show up as the right loss count via the MAVLink seq."""
    rng = np.random.default_rng(12345)
    wall = Wall()
    tx, rx = codec(dialect, 4, wall=wall), codec(dialect, 1, wall=wall)
    table = NeighbourTable(timeout_s=1.0)
    delivered = 0
    for i in range(600):  # more than two wraps of the 8-bit sequence
        wall.t += 0.001
        frame = tx.encode(state(sender=4, seq=i & 0xFF, events=i))
        if i == 0 or i == 599 or rng.random() > 0.2:
            table.update(rx.decode(frame), now=i * 0.01)
            delivered += 1
    entry = table.get(4)
    assert entry.packets == delivered and entry.lost == 600 - delivered


def test_numpy_numbers_and_longer_payloads(dialect):
    msg = StateMessage(1, np.float64(0.5), (np.float32(1.25), np.float64(2.0)), (np.float32(0.5), 0),
                       (np.float32(3.0), 4), np.int64(3), np.uint8(2))
    assert codec(dialect, 2).decode(codec(dialect, 1).encode(msg)) == \
        StateMessage(1, 0.5, (1.25, 2.0), (0.5, 0.0), (3.0, 4.0), 3, 2)
    # a payload with one more byte (an extension field of a newer dialect) is read, extra ignored
    frame = codec(dialect, 1, key=None).encode(dataclasses.replace(state(), spread=12.345))
    assert frame[1] == 27
    longer = frame[:1] + bytes([28]) + frame[2:37] + b"\x2a" + frame[37:]
    out = codec(dialect, 2, key=None).decode(_recrc(dialect, longer))
    assert out == codec(dialect, 2, key=None).decode(frame) and out.spread == 12.345
    # and a frame of the first dialect (25 bytes, no spread) is read with the spread unknown
    old = codec(dialect, 1, key=None).encode(state())
    assert old[1] == 25 and codec(dialect, 2, key=None).decode(old).spread is None
