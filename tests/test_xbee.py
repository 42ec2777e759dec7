"""XBee: the frame codec, its streaming parser under fuzzing, and the driver against the
module emulator over ptys (plus digi-xbee as an independent check of codec and emulator)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from qbot_runtime.comm import xbee_frames as xf
from drivers.xbee import ModuleNotAnswering, PayloadTooLarge, XBeeRadio
from qbot_runtime.device_url import open_device
from qbot_runtime.errors import DeviceInitError, DeviceIOError, DeviceTimeout, PacketError
from sim_backend.emulators.xbee_emulator import XBeeAir, XBeeModuleEmulator

VECTOR = bytes.fromhex("7E 00 19 10 01 00 00 00 00 00 00 FF FF FF FE 00 00 48 65 6C 6C 6F 20 58 42 65 65 21 5A")
SPECIAL = b"\x7e\x7d\x11\x13"
WAIT = 10.0  # generous deadline for bytes to cross a pty on a loaded machine


def wait_for(predicate, timeout: float = WAIT) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.002)
    return predicate()


# ============================================================================ codec

@pytest.mark.parametrize("mode", [1, 2])
def test_known_vector_byte_for_byte(mode):
    raw = xf.build_frame(xf.zigbee_transmit_request(1, b"Hello XBee!"), mode)
    assert raw == VECTOR  # nothing in it needs escaping, so both modes agree
    parser = xf.FrameParser(mode)
    (fd,) = parser.feed(VECTOR)
    frame = xf.decode(fd)
    assert isinstance(frame, xf.TransmitRequest)
    assert (frame.frame_type, frame.frame_id, frame.dest64, frame.dest16, frame.radius, frame.options) == \
        (0x10, 1, 0xFFFF, 0xFFFE, 0, 0)
    assert frame.is_broadcast and frame.data == b"Hello XBee!"
    assert xf.checksum(fd) == 0x5A


def test_mode2_escapes_the_four_special_bytes():
    fd = xf.zigbee_transmit_request(1, SPECIAL)
    # sum = 0x10+0x01+0xFF+0xFF+0xFF+0xFE+0x7E+0x7D+0x11+0x13 = 0x52B -> checksum 0xFF-0x2B = 0xD4
    head = "7E 00 12 10 01 00 00 00 00 00 00 FF FF FF FE 00 00"
    assert xf.build_frame(fd, 2) == bytes.fromhex(head + " 7D 5E 7D 5D 7D 31 7D 33 D4")
    assert xf.build_frame(fd, 1) == bytes.fromhex(head + " 7E 7D 11 13 D4")
    for mode in (1, 2):
        assert xf.FrameParser(mode).feed(xf.build_frame(fd, mode)) == [fd]


def test_mode2_escapes_length_and_checksum_too():
    fd = xf.at_response(1, "NI", 0, b"x" * 12)  # 0x11 bytes of frame data
    assert len(fd) == 0x11
    raw = xf.build_frame(fd, 2)
    assert raw[:4] == b"\x7e\x00\x7d\x31"
    assert xf.unescape(raw[1:]) == b"\x00\x11" + fd + bytes((xf.checksum(fd),))
    assert xf.FrameParser(2).feed(raw) == [fd]
    # a checksum that is itself special: pick a value making the checksum 0x7E
    base = xf.at_response(1, "NI", 0, b"")
    pad = (0xFF - 0x7E - sum(base)) & 0xFF
    fd2 = base + bytes((pad,))
    assert xf.checksum(fd2) == 0x7E
    raw2 = xf.build_frame(fd2, 2)
    assert raw2.endswith(b"\x7d\x5e") and xf.FrameParser(2).feed(raw2) == [fd2]


def test_decode_every_frame_type():
    a64, a16 = 0x0013A20040A1B2C3, 0x1234
    assert xf.decode(xf.at_command(7, "NP")) == xf.ATCommand(7, "NP", b"", False)
    assert xf.decode(xf.at_command(7, "NI", b"ab", queued=True)) == xf.ATCommand(7, "NI", b"ab", True)
    assert xf.decode(xf.at_response(3, "SH", 0, b"\x00\x13\xa2\x00")) == xf.ATResponse(3, "SH", 0, b"\x00\x13\xa2\x00")
    assert xf.decode(xf.zigbee_transmit_status(9, 0x32)) == xf.TransmitStatus(0x8B, 9, 0x32, 0xFFFD, 0, 0)
    assert xf.decode(xf.tx_status_802(9, 2)) == xf.TransmitStatus(0x89, 9, 2)
    assert xf.decode(xf.zigbee_receive_packet(a64, a16, b"hi")) == xf.ReceivePacket(0x90, a64, a16, 2, b"hi")
    assert xf.decode(xf.rx64_packet(a64, 48, b"hi")) == xf.ReceivePacket(0x80, a64, None, 2, b"hi", -48.0)
    assert xf.decode(xf.rx16_packet(a16, 60, b"hi")) == xf.ReceivePacket(0x81, None, a16, 2, b"hi", -60.0)
    t16 = xf.decode(xf.tx16_request(4, b"z"))
    assert (t16.frame_type, t16.dest16, t16.data, t16.is_broadcast) == (0x01, 0xFFFF, b"z", True)
    t64 = xf.decode(xf.tx64_request(4, b"z", dest64=a64))
    assert (t64.frame_type, t64.dest64, t64.is_broadcast) == (0x00, a64, False)
    assert xf.decode(b"\x8a\x06") == xf.UnknownFrame(0x8A, b"\x06")
    for short in (b"", b"\x90\x00", b"\x88\x01", b"\x10\x01\x00", b"\x81\x00\x01"):
        with pytest.raises(xf.FrameError):
            xf.decode(short)
    assert issubclass(xf.FrameError, PacketError)


def _digi():
    from digi.xbee.models.address import XBee16BitAddress, XBee64BitAddress
    from digi.xbee.models.status import ATCommandStatus, TransmitStatus
    from digi.xbee.packets import common, raw
    return XBee16BitAddress, XBee64BitAddress, ATCommandStatus, TransmitStatus, common, raw


@settings(max_examples=40, deadline=None)
@given(payload=st.binary(max_size=84), frame_id=st.integers(1, 255), mode=st.sampled_from([1, 2]),
       a64=st.integers(0, 2**64 - 1), a16=st.integers(0, 0xFFFF), rssi=st.integers(0, 255))
def test_codec_agrees_with_digi_xbee(payload, frame_id, mode, a64, a16, rssi):
    """digi-xbee builds the same bytes, escaped or not, for every frame type we use."""
    A16, A64, ATS, TS, common, raw = _digi()
    esc = mode == 2
    b64, b16 = A64.from_hex_string(f"{a64:016X}"), A16.from_hex_string(f"{a16:04X}")
    pairs = [
        (common.TransmitPacket(frame_id, A64.BROADCAST_ADDRESS, A16.UNKNOWN_ADDRESS, 0, 0, rf_data=payload),
         xf.zigbee_transmit_request(frame_id, payload)),
        (common.ReceivePacket(b64, b16, 2, rf_data=payload), xf.zigbee_receive_packet(a64, a16, payload, 2)),
        (common.TransmitStatusPacket(frame_id, b16, 0, TS.SUCCESS), xf.zigbee_transmit_status(frame_id, 0, a16)),
        (common.ATCommPacket(frame_id, "NP"), xf.at_command(frame_id, "NP")),
        (common.ATCommResponsePacket(frame_id, "NI", ATS.OK, payload), xf.at_response(frame_id, "NI", 0, payload)),
        (raw.TX16Packet(frame_id, A16.BROADCAST_ADDRESS, 0, payload), xf.tx16_request(frame_id, payload)),
        (raw.TX64Packet(frame_id, b64, 0, payload), xf.tx64_request(frame_id, payload, dest64=a64)),
        (raw.TXStatusPacket(frame_id, TS.CCA_FAILURE), xf.tx_status_802(frame_id, 2)),
        (raw.RX64Packet(b64, rssi, 2, payload), xf.rx64_packet(a64, rssi, payload)),
        (raw.RX16Packet(b16, rssi, 2, payload), xf.rx16_packet(a16, rssi, payload)),
    ]
    for digi_packet, ours in pairs:
        assert bytes(digi_packet.output(escaped=esc)) == xf.build_frame(ours, mode)


# ============================================================================ parser fuzzing

frame_data_st = st.builds(lambda fid, data: xf.zigbee_transmit_request(fid, data),
                          st.integers(0, 255), st.binary(max_size=40))


def _feed_chunked(parser: xf.FrameParser, stream: bytes, cuts: list[int]) -> list[bytes]:
    out, pos = [], 0
    for cut in sorted(set(c % (len(stream) + 1) for c in cuts)) + [len(stream)]:
        out += parser.feed(stream[pos:cut])
        pos = max(pos, cut)
    return out


def _is_subsequence(needles: list, hay: list) -> bool:
    it = iter(hay)
    return all(any(n == h for h in it) for n in needles)


@pytest.mark.parametrize("mode", [1, 2])
@settings(max_examples=150, deadline=None)
@given(stream=st.binary(max_size=600), cuts=st.lists(st.integers(0, 600), max_size=12))
def test_random_bytes_never_raise_and_chunking_does_not_matter(mode, stream, cuts):
    whole = xf.FrameParser(mode)
    out = whole.feed(stream)
    parts = xf.FrameParser(mode)
    assert _feed_chunked(parts, stream, cuts) == out
    assert whole.counters == parts.counters
    assert whole.counters.frames == len(out)
    for fd in out:  # whatever comes out is a checked frame that was really in the stream
        assert 0 < len(fd) <= whole.max_length
        if mode == 1:
            assert xf.build_frame(fd, 1) in stream
        try:
            xf.decode(fd)  # decodes, or raises only the typed error
        except xf.FrameError:
            pass


@pytest.mark.parametrize("mode", [1, 2])
@settings(max_examples=150, deadline=None)
@given(frames=st.lists(frame_data_st, min_size=1, max_size=6), data=st.data(),
       cuts=st.lists(st.integers(0, 2000), max_size=10))
def test_good_frames_survive_junk_between_them(mode, frames, data, cuts):
    # API mode 1 cannot tell a 0x7E in junk from a delimiter, so its junk has none.
    junk_st = st.binary(max_size=20)
    if mode == 1:
        junk_st = junk_st.map(lambda b: b.replace(b"\x7e", b"\x00"))
    junks = [data.draw(junk_st) for _ in range(len(frames) + 1)]
    stream = junks[0] + b"".join(xf.build_frame(fd, mode) + j for fd, j in zip(frames, junks[1:]))
    parser = xf.FrameParser(mode)
    out = _feed_chunked(parser, stream, cuts)
    c = parser.counters
    if mode == 1:
        assert out == frames
        assert c.junk_bytes == sum(map(len, junks)) and c.errors == 0
    else:
        assert _is_subsequence(frames, out)  # junk may itself hold a valid frame
        assert len(out) - len(frames) <= sum(j.count(0x7E) for j in junks)
        if any(junks):
            assert c.junk_bytes + c.errors > 0
    assert c.frames == len(out)


@pytest.mark.parametrize("mode", [1, 2])
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frames=st.lists(frame_data_st, min_size=3, max_size=6), data=st.data(),
       cuts=st.lists(st.integers(0, 2000), max_size=10))
def test_bit_flips_and_truncation_are_counted_and_neighbours_delivered(mode, frames, data, cuts):
    # a damaged frame at the very end just looks incomplete until the next bytes arrive
    k = data.draw(st.integers(0, len(frames) - 2), label="damaged frame")
    wire = [xf.build_frame(fd, mode) for fd in frames]
    bad = bytearray(wire[k])
    if data.draw(st.booleans(), label="truncate"):
        bad = bad[:data.draw(st.integers(1, len(bad) - 1), label="keep")]
    else:
        for _ in range(data.draw(st.integers(1, 3), label="flips")):
            i = data.draw(st.integers(0, len(bad) - 1))
            bad[i] ^= 1 << data.draw(st.integers(0, 7))
    if bytes(bad) == wire[k]:
        return  # two flips undid each other: nothing damaged
    parser = xf.FrameParser(mode, max_length=64)
    # API mode 1 resynchronises after a quiet gap longer than one maximal frame
    gap = bytes(parser.max_length + 4) if mode == 1 else b""
    stream = b"".join(wire[:k]) + bytes(bad) + gap + b"".join(wire[k + 1:])
    out = _feed_chunked(parser, stream, cuts)
    c = parser.counters
    others = frames[:k] + frames[k + 1:]
    assert out[:k] == frames[:k]
    assert _is_subsequence(others, out)
    extra = len(out) - len(others)
    assert c.errors + c.junk_bytes > 0 or extra > 0
    assert c.frames == len(out)


def test_build_frame_rejects_bad_arguments():
    with pytest.raises(xf.FrameError):
        xf.build_frame(b"", 2)
    with pytest.raises(ValueError):
        xf.build_frame(b"\x10", 3)
    with pytest.raises(xf.FrameError):
        xf.unescape(b"\x00\x7d")


# ============================================================================ driver vs emulator

A1, A2, A3, A4 = (0x0013A20040000001, 0x0013A20040000002, 0x0013A20040000003, 0x0013A20040000004)


@pytest.fixture
def lab():
    """Factory for an air, modules and radios; everything is closed at teardown."""
    opened = []

    class Lab:
        def air(self, seed=0, **kw):
            air = XBeeAir(np.random.default_rng(seed), **kw)
            opened.append(air)
            return air

        def module(self, air, xy, address64, **kw):
            m = XBeeModuleEmulator(air, lambda: xy, address64, **kw).start()
            opened.append(m)
            return m

        def radio(self, module_or_port, query="", **context):
            port = getattr(module_or_port, "port", module_or_port)
            r = open_device("radio", f"xbee://{port}{'?' + query if query else ''}", **context)
            opened.append(r)
            return r

    yield Lab()
    for thing in reversed(opened):
        thing.close()


def _collect(radio, n, timeout=WAIT):
    got = []
    wait_for(lambda: got.extend(radio.poll()) or len(got) >= n, timeout)
    return got


def test_open_and_info(lab):
    air = lab.air()
    m = lab.module(air, (0.0, 0.0), 0x0013A20040A1B2C3, node_id="qbot7")
    r = lab.radio(m, "baud=115200&mode=api2&protocol=zigbee")
    assert isinstance(r, XBeeRadio)
    info = r.info()
    assert info["firmware"] == "4060" and info["hardware"] == "2E41"
    assert info["address64"] == "0013A20040A1B2C3" and info["node_id"] == "qbot7"
    assert info["api_mode"] == 2 and info["max_payload"] == 84 == r.max_payload
    assert info["max_payload_from_module"] is True and info["port"] == m.port
    assert m.counters.at_commands >= 8  # AP VR HV SH SL NP NI MY
    assert r.at_command("CH") == b"\x0c"
    with pytest.raises(DeviceIOError, match="status 2"):
        r.at_command("ZZ")


def test_three_modules_exchange_broadcasts(lab):
    air = lab.air()
    mods = [lab.module(air, xy, a, node_id=f"q{i}") for i, (xy, a) in
            enumerate([((0.0, 0.0), A1), ((3.0, 0.0), A2), ((0.0, 3.0), A3)])]
    radios = [lab.radio(m) for m in mods]
    for i, r in enumerate(radios):
        for j in range(3):
            r.send(bytes([i, j]) + SPECIAL)  # special bytes cross the escaped link intact
    for i, r in enumerate(radios):
        got = _collect(r, 6)
        assert len(got) == 6
        expect = {(bytes([s, j]) + SPECIAL, f"{a:016X}") for s, a in enumerate((A1, A2, A3)) if s != i
                  for j in range(3)}
        assert {(p, meta.source) for p, meta in got} == expect
        assert all(meta.rssi is None for _, meta in got)
    for r in radios:
        assert wait_for(lambda r=r: r.counters.tx_ok == 3)
        assert r.counters.sent == 3 and r.counters.queued == 3 and r.counters.tx_failures == 0
        assert r.counters.received == 6 and r.counters.bad_checksum == 0 and r.counters.dropped == 0
    assert air.frames_on_air == 9


def test_out_of_range_module_hears_nothing(lab):
    air = lab.air(range_m=5.0)
    a = lab.module(air, (0.0, 0.0), A1)
    b = lab.module(air, (4.0, 0.0), A2)
    far = lab.module(air, (5.0, 0.0), A3)  # exactly at the range: out
    ra, rb, rfar = lab.radio(a), lab.radio(b), lab.radio(far)
    ra.send(b"one")
    ra.send(b"two")
    got = _collect(rb, 2)
    assert [p for p, _ in got] == [b"one", b"two"]
    # b heard the second frame, so the air has already decided about the first for everyone
    assert far.counters.rx_delivered == 0 and air.copies_delivered == 2
    assert rfar.poll() == [] and rfar.counters.received == 0
    rfar.send(b"back")
    assert wait_for(lambda: rfar.counters.tx_ok == 1)  # broadcast status: sent, heard by nobody
    assert a.counters.rx_delivered == 0 and b.counters.rx_delivered == 2


def test_oversize_payload_refused_with_typed_error(lab):
    air = lab.air()
    a, b = lab.module(air, (0.0, 0.0), A1), lab.module(air, (1.0, 0.0), A2)
    ra, rb = lab.radio(a), lab.radio(b)
    with pytest.raises(PayloadTooLarge) as err:
        ra.send(b"x" * 85)
    assert isinstance(err.value, PacketError)
    assert a.port in str(err.value) and "85" in str(err.value) and "84" in str(err.value)
    assert (err.value.size, err.value.limit) == (85, 84)
    assert ra.counters.queued == 0
    ra.send(b"y" * 84)
    assert [p for p, _ in _collect(rb, 1)] == [b"y" * 84]


def test_air_queue_overflow_gives_failure_status(lab):
    # a slow air (10 kb/s: 92 ms per 84-byte frame) and two buffers: a burst must overflow
    air = lab.air(air_rate_bps=10_000, queue_limit=2)
    a, b = lab.module(air, (0.0, 0.0), A1), lab.module(air, (1.0, 0.0), A2)
    ra, rb = lab.radio(a), lab.radio(b)
    n = 12
    for i in range(n):
        ra.send(bytes([i]) * 84)
    c = ra.counters
    assert wait_for(lambda: c.tx_ok + c.tx_failures == n)
    assert c.tx_ok >= 1 and c.tx_failed.get(xf.TX_RESOURCE_ERROR, 0) >= 1
    assert set(c.tx_failed) == {xf.TX_RESOURCE_ERROR} and c.dropped == c.tx_failures
    assert c.errors["tx_failed"] == c.tx_failures
    got = _collect(rb, c.tx_ok)
    assert len(got) == c.tx_ok == a.counters.tx_ok and a.counters.tx_failed == c.tx_failures
    assert [p[0] for p, _ in got] == sorted(p[0] for p, _ in got)  # frames leave the air in order


def test_802_15_4_with_rssi(lab):
    air = lab.air()
    a = lab.module(air, (0.0, 0.0), A1, protocol="802.15.4")  # MY=0xFFFE: receivers get 0x80
    b = lab.module(air, (2.0, 0.0), A2, protocol="802.15.4", address16=0x1234)  # 0x81
    zb = lab.module(air, (1.0, 0.0), A3)  # a Zigbee module does not hear 802.15.4
    ra = lab.radio(a, "protocol=802.15.4")
    rb = lab.radio(b, "protocol=802.15.4&mode=api2")
    rz = lab.radio(zb)
    assert ra.max_payload == 100 and ra.info()["firmware"] == "2003" and rb.info()["address16"] == "1234"
    ra.send(b"from a")
    rb.send(b"from b")
    (pb, mb), = _collect(rb, 1)
    (pa, ma), = _collect(ra, 1)
    # log-distance model at 2 m: -40 - 25 log10(2) = -47.5 dBm, reported as the byte 48
    assert (pb, mb.source, mb.rssi) == (b"from a", f"{A1:016X}", -48.0)
    assert (pa, ma.source, ma.rssi) == (b"from b", "1234", -48.0)
    assert wait_for(lambda: ra.counters.tx_ok == 1 and rb.counters.tx_ok == 1)
    assert zb.counters.rx_delivered == 0 and rz.poll() == []


def test_api_mode_1(lab):
    air = lab.air()
    a = lab.module(air, (0.0, 0.0), A1, api_mode=1)
    b = lab.module(air, (1.0, 0.0), A2, api_mode=1)
    ra, rb = lab.radio(a, "mode=api1"), lab.radio(b, "mode=api1")
    assert ra.info()["api_mode"] == 1
    ra.send(SPECIAL * 3)  # unescaped 0x7E inside the data in mode 1
    rb.send(b"\x7e")
    assert [p for p, _ in _collect(rb, 1)] == [SPECIAL * 3]
    assert [p for p, _ in _collect(ra, 1)] == [b"\x7e"]
    assert wait_for(lambda: ra.counters.tx_ok == 1 and rb.counters.tx_ok == 1)
    assert ra.counters.bad_checksum == rb.counters.bad_checksum == 0


def test_api_mode_mismatch_is_refused(lab):
    air = lab.air()
    m = lab.module(air, (0.0, 0.0), A1, api_mode=1)
    with pytest.raises(DeviceInitError, match="API mode 1"):
        lab.radio(m, "mode=api2")


def test_bad_bytes_on_the_line_are_counted_and_good_frames_kept(lab):
    air = lab.air()
    m = lab.module(air, (0.0, 0.0), A1)
    r = lab.radio(m)
    good = xf.build_frame(xf.zigbee_receive_packet(A2, 0x0002, b"good"), 2)
    corrupt = bytearray(xf.build_frame(xf.zigbee_receive_packet(A2, 0x0002, b"evil"), 2))
    corrupt[-1] ^= 0xFF
    status = xf.build_frame(xf.zigbee_transmit_status(200, xf.TX_NETWORK_ACK_FAILURE), 2)
    assert m.inject_serial(b"\x00\xffjunk" + bytes(corrupt) + good + good[:9] + good + status
                           + xf.build_frame(b"\x8a\x00", 2) + xf.build_frame(b"\x90\x01", 2))
    got = _collect(r, 2)
    assert [(p, meta.source) for p, meta in got] == [(b"good", f"{A2:016X}")] * 2
    c = r.counters
    assert wait_for(lambda: c.malformed == 1)
    assert c.bad_checksum == 1 and c.truncated == 1 and c.junk_bytes == 6
    assert c.tx_failed == {xf.TX_NETWORK_ACK_FAILURE: 1} and c.other_frames == 1
    assert c.errors["bad_checksum"] == 1 and c.errors["malformed"] == 1


def test_loss_is_reproducible_from_the_generator(lab):
    def run(seed):
        air = lab.air(seed=seed, loss=0.5, queue_limit=64)
        a, b = lab.module(air, (0.0, 0.0), A1), lab.module(air, (1.0, 0.0), A2)
        ra, rb = lab.radio(a), lab.radio(b)
        for i in range(20):
            ra.send(bytes([i]))
        assert wait_for(lambda: ra.counters.tx_ok == 20)  # every copy has been decided
        got = _collect(rb, 20 - air.copies_lost)
        assert len(got) == 20 - air.copies_lost == air.copies_delivered
        return [p for p, _ in got]

    first, second = run(7), run(7)
    assert first == second and 0 < len(first) < 20


def test_close_is_idempotent_and_joins_threads(lab):
    air = lab.air()
    m = lab.module(air, (0.0, 0.0), A1)
    r = XBeeRadio(m.port)
    threads = [r._reader, r._writer]
    assert all(t.is_alive() and t.daemon for t in threads)
    with r:
        r.send(b"bye")
    assert not any(t.is_alive() for t in threads)
    r.close()
    with pytest.raises(DeviceIOError, match="closed"):
        r.send(b"again")
    with pytest.raises(DeviceIOError, match="closed"):
        r.poll()
    assert r.counters.sent == 1  # close() drained the queue
    m.close()
    m.close()


def test_send_does_not_wait_when_the_line_is_stuck(lab):
    air = lab.air()
    m = lab.module(air, (0.0, 0.0), A1)
    r = lab.radio(m, "tx_queue=400")  # 40 kB queued: more than the pty buffers
    m.stall_serial()  # nothing reads the line: the pty fills and the writer blocks
    n = 2000
    for i in range(n):
        r.send(bytes([i & 0xFF]) * 84)  # returns at once even though nothing can be written
    c = r.counters
    assert c.queue_full > 0 and c.queued + c.queue_full == n
    assert wait_for(lambda: c.write_timeouts >= 1)  # the writer really was blocked on the line
    before = c.queue_full
    for _ in range(500):  # more than the queue holds: send() keeps returning, and drops
        r.send(b"late")
    assert c.queue_full > before and c.queued + c.queue_full == n + 500
    assert c.dropped >= c.queue_full + c.write_timeouts and c.errors["queue_full"] == c.queue_full
    assert r.poll() == []
    m.stall_serial(False)
    assert wait_for(lambda: c.tx_ok >= 1)  # the line flows again


def test_vanished_device_raises_typed_io_error(lab):
    air = lab.air()
    m = lab.module(air, (0.0, 0.0), A1)
    r = lab.radio(m)
    m.close()  # the pty goes away, as a USB adapter pulled out

    def failed():
        try:
            r.poll()
        except DeviceIOError:
            return True
        return False

    assert wait_for(failed)
    with pytest.raises(DeviceIOError, match=m.port):
        r.send(b"x")
    r.close()
    assert not r._reader.is_alive() and not r._writer.is_alive()


# ============================================================================ bad input

def test_missing_device(tmp_path):
    path = tmp_path / "ttyUSB9"
    with pytest.raises(DeviceInitError, match=str(path)):
        open_device("radio", f"xbee://{path}")


def test_wrong_baud_rate_does_not_answer(lab):
    air = lab.air()
    m = lab.module(air, (0.0, 0.0), A1, baud=9600)
    with pytest.raises(ModuleNotAnswering) as err:
        lab.radio(m, "baud=115200&open_timeout=1.0")
    assert isinstance(err.value, DeviceInitError) and isinstance(err.value, DeviceTimeout)
    assert m.port in str(err.value) and "did not answer" in str(err.value)
    assert m.counters.wrong_baud_bytes > 0 and m.counters.at_commands == 0
    r = lab.radio(m, "baud=9600")  # the right rate opens the same module
    assert r.info()["address64"] == f"{A1:016X}"


def test_a_module_slower_than_the_resends_opens_on_its_first_answers(lab):
    """A module that answers 0.6 s late (one still starting up, a slow adapter): the queries are
    sent again meanwhile (the first resend comes after the line's round trip, 83 ms at 115200
    baud), and the answers to the first copies, arriving after both resends, still count."""
    air = lab.air()
    m = lab.module(air, (0.0, 0.0), A1, node_id="slow", response_delay=0.6)
    r = lab.radio(m, "open_timeout=1.5")
    info = r.info()
    assert info["address64"] == f"{A1:016X}" and info["node_id"] == "slow" and info["api_mode"] == 2
    assert info["max_payload_from_module"] is True and r.max_payload == 84
    assert m.counters.at_commands == 3 * 8  # each query sent, then twice again while unanswered
    r.send(b"after a slow open")  # and the radio works


def test_a_slow_line_is_not_taken_for_lost_answers(lab):
    """At 9600 baud the eight queries and their answers take about 0.17 s on the line: the first
    resend waits for that round trip (0.45 s there), so a prompt module gets each query once."""
    air = lab.air()
    m = lab.module(air, (0.0, 0.0), A1, baud=9600)
    r = lab.radio(m, "baud=9600")
    assert r.info()["address64"] == f"{A1:016X}" and r.info()["node_id"] == "qbot1"
    assert m.counters.at_commands == 8


@pytest.mark.parametrize("query, message", [("mode=api3", "mode"), ("protocol=wifi", "protocol"),
                                            ("bogus=1", "unknown option"), ("baud=fast", "baud")])
def test_bad_url_options(query, message):
    with pytest.raises(DeviceInitError, match=message):
        open_device("radio", f"xbee:///dev/ttyUSB0?{query}")


# ============================================================================ digi-xbee against the emulator

def test_digi_xbee_talks_to_the_emulator(lab):
    """Digi's own library opens an emulated module and exchanges broadcasts with our driver."""
    from digi.xbee.devices import RemoteZigBeeDevice, ZigBeeDevice
    from digi.xbee.exception import TransmitException
    from digi.xbee.models.address import XBee64BitAddress
    from digi.xbee.models.protocol import XBeeProtocol
    from digi.xbee.models.status import TransmitStatus

    air = lab.air()
    a = lab.module(air, (0.0, 0.0), A1, node_id="digi")
    b = lab.module(air, (1.0, 0.0), A2)
    rb = lab.radio(b)
    dev = ZigBeeDevice(a.port, 115200)
    dev.open()
    try:
        assert dev.get_protocol() == XBeeProtocol.ZIGBEE
        assert str(dev.get_64bit_addr()) == f"{A1:016X}" and dev.get_node_id() == "digi"
        assert dev.send_data_broadcast(b"from digi").transmit_status == TransmitStatus.SUCCESS
        assert [(p, m.source) for p, m in _collect(rb, 1)] == [(b"from digi", f"{A1:016X}")]
        rb.send(b"to digi")
        msg = dev.read_data(WAIT)
        assert bytes(msg.data) == b"to digi" and str(msg.remote_device.get_64bit_addr()) == f"{A2:016X}"
        # unicast: delivered to the addressed module only, and a missing address fails
        peer = RemoteZigBeeDevice(dev, XBee64BitAddress.from_hex_string(f"{A2:016X}"))
        assert dev.send_data(peer, b"just you").transmit_status == TransmitStatus.SUCCESS
        assert [p for p, _ in _collect(rb, 1)] == [b"just you"]
        ghost = RemoteZigBeeDevice(dev, XBee64BitAddress.from_hex_string("0013A200DEADBEEF"))
        with pytest.raises(TransmitException) as err:
            dev.send_data(ghost, b"anyone?")
        assert err.value.status == TransmitStatus.NETWORK_ACK_FAILURE
    finally:
        dev.close()


def _raw_line(port, baud):
    import serial

    return serial.Serial(port, baudrate=baud, timeout=0.0)


@pytest.mark.parametrize("pace", [True, False])
def test_serial_line_is_paced_at_the_baud_rate(lab, pace):
    """An AT query at 9600 baud: its frame and the answer cross a UART at 10 bits a byte, so
    the answer cannot be back sooner than their bytes take (unpaced: about 1 ms)."""
    air = lab.air()
    m = lab.module(air, (0.0, 0.0), A1, baud=9600, node_id="a-rather-long-node-id", pace_serial=pace)
    line = _raw_line(m.port, 9600)
    try:
        request = xf.build_frame(xf.at_command(1, "NI"), 2)
        parser = xf.FrameParser(2)
        t0 = time.monotonic()
        line.write(request)
        got = []
        wait_for(lambda: got.extend(parser.feed(line.read(256))) or got, 5.0)
        took = time.monotonic() - t0
    finally:
        line.close()
    answer = xf.build_frame(got[0], 2)
    assert xf.decode(got[0]).value == b"a-rather-long-node-id"
    wire_time = (len(request) + len(answer)) * 10 / 9600  # 36 bytes: 37.5 ms
    if pace:
        assert took >= 0.95 * wire_time, (took, wire_time)
    else:
        assert took < 0.5 * wire_time, (took, wire_time)


def test_a_flood_is_held_to_the_uart_rate(lab):
    """Forty 84-byte broadcasts written at once at 115200 baud: the module takes them at
    the UART's 11.5 kB/s (and the air would carry them in 40 x 3.7 ms), so the last
    transmit status cannot come before ~0.38 s."""
    air = lab.air(queue_limit=64)
    a, b = lab.module(air, (0.0, 0.0), A1), lab.module(air, (1.0, 0.0), A2)
    ra, rb = lab.radio(a), lab.radio(b)
    n = 40
    frame_bytes = len(xf.build_frame(xf.zigbee_transmit_request(1, bytes(84)), 2))
    t0 = time.monotonic()
    for i in range(n):
        ra.send(bytes([i]) * 84)
    c = ra.counters
    assert wait_for(lambda: c.tx_ok + c.tx_failures == n)
    took = time.monotonic() - t0
    assert c.tx_ok == n
    assert took >= 0.95 * n * frame_bytes * 10 / 115200, took
    got = _collect(rb, n)
    assert [p[0] for p, _ in got] == list(range(n))  # in order, none lost on the way


def test_traffic_beyond_a_slow_line_is_dropped_not_delayed(lab):
    """Two senders flood a receiver whose host line runs at 9600 baud (under 1 kB/s): what
    its serial buffer cannot hold is dropped and counted, and what is delivered is fresh
    (the backlog never exceeds the buffer's line time)."""
    air = lab.air(queue_limit=64)
    rx = lab.module(air, (0.0, 0.0), A1, baud=9600, serial_buffer=600)
    senders = [lab.module(air, (1.0, 0.0), A2), lab.module(air, (0.0, 1.0), A3)]
    radios = [lab.radio(m) for m in senders]
    r_rx = lab.radio(rx, "baud=9600")
    n = 20
    for i in range(n):
        for k, r in enumerate(radios):
            r.send(bytes([k, i]) * 42)
    assert wait_for(lambda: all(r.counters.tx_ok == n for r in radios))
    t_sent = time.monotonic()
    c = rx.counters
    assert wait_for(lambda: c.rx_delivered + c.write_overflow == 2 * n)
    got = _collect(r_rx, c.rx_delivered)
    drained = time.monotonic() - t_sent
    assert c.write_overflow > 0 and len(got) == c.rx_delivered
    assert drained < 600 * 10 / 9600 + 1.0, drained  # at most a buffer's worth was queued


# ============================================================================ floods (issue 9)

def test_poll_limit_and_a_bounded_receive_queue(lab):
    """Frames nobody polls: the queue keeps the newest rx_queue of them and counts the rest;
    poll(limit) hands out the oldest of those and leaves the others queued."""
    air = lab.air(queue_limit=64)
    a, b = lab.module(air, (0.0, 0.0), A1), lab.module(air, (1.0, 0.0), A2)
    ra, rb = lab.radio(a), lab.radio(b, "rx_queue=8")
    for i in range(20):
        ra.send(bytes([i]) * 10)
    assert wait_for(lambda: rb.counters.received == 20)
    assert rb.counters.rx_overflow == 12 and rb.counters.errors["rx_overflow"] == 12
    assert [p[0] for p, _ in rb.poll(limit=3)] == [12, 13, 14]
    assert [p[0] for p, _ in rb.poll()] == [15, 16, 17, 18, 19]
    assert rb.poll(limit=5) == []


def test_a_flood_on_the_serial_line_stays_bounded_and_counted(lab):
    """Thousands of receive frames (and junk) written onto the robot's line faster than any
    air or UART could carry them: the queue never holds more than rx_queue, every frame is
    counted, and a neighbour's frames sent after the flood are among those kept."""
    air = lab.air(queue_limit=64)
    rx_mod, neighbour = lab.module(air, (0.0, 0.0), A1), lab.module(air, (1.0, 0.0), A2)
    r = lab.radio(rx_mod, "rx_queue=32")
    rn = lab.radio(neighbour)
    rng = np.random.default_rng(9)
    flood_frame = xf.build_frame(xf.zigbee_receive_packet(A4, 0x0004, rng.bytes(50)), 2)
    chunk = (flood_frame + rng.bytes(7).replace(b"\x7e", b"\x00").replace(b"\x7d", b"\x00")) * 50
    n_chunks = 40
    for _ in range(n_chunks):
        assert wait_for(lambda: rx_mod.inject_serial(chunk), 5.0)
    longest = 0
    assert wait_for(lambda: r.counters.received >= 50 * n_chunks)
    for i in range(5):
        rn.send(b"neighbour %d" % i)
    got = []

    def drained():
        nonlocal longest
        longest = max(longest, len(r._rx))
        got.extend(r.poll(limit=16))
        return sum(p.startswith(b"neighbour") for p, _ in got) == 5
    assert wait_for(drained)
    c = r.counters
    assert longest <= 32
    # every frame is accounted for: handed out, still queued, or dropped and counted (a chunk
    # the pty took only in part is written again, so the flood may hold a few more frames)
    assert c.received >= 50 * n_chunks + 5 and c.rx_overflow == c.received - len(got) - len(r._rx)
    assert c.rx_overflow >= 50 * n_chunks - 32 and c.junk_bytes >= 7 * 50 * n_chunks
    assert [p for p, meta in got if meta.source == f"{A2:016X}"] == [b"neighbour %d" % i for i in range(5)]
