"""UdpRadio on loopback only: multicast with TTL 0 on 127.0.0.1, or unicast between 127.0.0.1 ports."""

from __future__ import annotations

import hashlib
import socket
import threading
import time

import pytest

from drivers.udp_radio import UdpRadio
from qbot_runtime.device_url import open_device, parse_url
from qbot_runtime.errors import DeviceInitError, DeviceIOError, PacketError
from qbot_runtime.comm.mavlink_codec import MavlinkCodec, load_dialect
from qbot_runtime.comm.neighbour_table import NeighbourTable
from qbot_runtime.comm.packets import StateMessage
from qbot_runtime.ports import Radio, RadioMeta

KEY = hashlib.sha256(b"udp radio test key").digest()
WAIT = 10.0  # generous deadline for datagrams to arrive on a loaded machine


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def group():
    """A multicast URL of its own (group derived from a free port), loopback only, TTL 0."""
    port = free_port()
    return f"udp://239.255.{port >> 8}.{port & 0xFF}:{port}?ttl=0&iface=127.0.0.1"


def collect(radio: Radio, count: int, deadline: float = WAIT) -> list[tuple[bytes, RadioMeta]]:
    """Poll until ``count`` frames arrived or the deadline passed."""
    got, end = [], time.monotonic() + deadline
    while len(got) < count and time.monotonic() < end:
        got += radio.poll()
        if len(got) < count:
            time.sleep(0.001)
    return got


class Ticks:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        self.t += 1.0
        return self.t


def test_three_endpoints_on_loopback_multicast(group):
    clock = Ticks()
    radios = [open_device("radio", group, clock=clock) for _ in range(3)]
    try:
        assert all(isinstance(r, UdpRadio) and r.multicast and r.max_payload == 84 for r in radios)
        for i, r in enumerate(radios):
            r.send(b"frame from %d" % i)
        for i, r in enumerate(radios):
            got = collect(r, 2)
            assert sorted(data for data, _ in got) == sorted(b"frame from %d" % j for j in range(3) if j != i)
            sources = {meta.source for _, meta in got}
            assert sources == {"%s:%d" % radios[j].address for j in range(3) if j != i}
            assert all(meta.t > 100.0 for _, meta in got)  # times from the clock passed in
            assert r.poll() == []
            assert r.counters.sent == 1 and r.counters.received == 2 and r.counters.dropped == 0
        # the looped-back copy of each radio's own frame was filtered (it may lag the others)
        end = time.monotonic() + WAIT
        while any(r.echoes < 1 for r in radios) and time.monotonic() < end:
            for r in radios:
                assert r.poll() == []
            time.sleep(0.001)
        assert [r.echoes for r in radios] == [1, 1, 1]
    finally:
        for r in radios:
            r.close()


def test_signed_state_packets_over_multicast_fill_neighbour_tables(group, tmp_path):
    dialect = load_dialect(cache_dir=tmp_path)
    ids = (1, 2, 3)
    codecs = {i: MavlinkCodec(i, key=KEY, dialect=dialect) for i in ids}
    tables = {i: NeighbourTable(timeout_s=5.0) for i in ids}
    radios = {i: UdpRadio.from_url(parse_url(group)) for i in ids}
    try:
        for seq in range(3):
            for i in ids:
                if (i, seq) == (2, 1):
                    continue  # robot 2 "loses" its second packet
                msg = StateMessage(i, seq * 0.1, (float(i), 0.0), (0.1, 0.0), (5.0, 5.0), seq, seq)
                radios[i].send(codecs[i].encode(msg))
        for i in ids:
            frames = collect(radios[i], 5 if i != 2 else 6)
            for data, meta in frames:
                msg = codecs[i].decode(data)
                assert msg.sender != i
                tables[i].update(msg, meta.t)
            others = [j for j in ids if j != i]
            assert tables[i].senders() == others
            for j in others:
                entry = tables[i].get(j)
                assert entry.msg.seq == 2 and entry.msg.position == (float(j), 0.0)
                assert entry.lost == (1 if j == 2 else 0)
            assert codecs[i].counters.dropped == 0
    finally:
        for r in radios.values():
            r.close()


def test_unicast_peers_mode():
    ports = [free_port() for _ in range(3)]
    urls = [f"udp://127.0.0.1:{p}?peers=" + ",".join(f"127.0.0.1:{q}" for q in ports) for p in ports]
    radios = [open_device("radio", u) for u in urls]  # every radio lists itself too
    try:
        assert not radios[0].multicast and len(radios[0].destinations) == 3
        radios[0].send(b"hello")
        for r in radios[1:]:
            (data, meta), = collect(r, 1)
            assert data == b"hello" and meta.source == f"127.0.0.1:{ports[0]}"
        end = time.monotonic() + WAIT
        while radios[0].echoes == 0 and time.monotonic() < end:
            assert radios[0].poll() == []
            time.sleep(0.001)
        assert radios[0].echoes == 1 and radios[0].counters.received == 0
    finally:
        for r in radios:
            r.close()


def test_poll_never_blocks_and_send_never_raises_os_errors(group):
    with open_device("radio", group) as radio:
        assert radio._rx.getblocking() is False and radio._tx.getblocking() is False
        result = []
        worker = threading.Thread(target=lambda: result.append(radio.poll()), daemon=True)
        worker.start()
        worker.join(WAIT)
        assert not worker.is_alive() and result == [[]]  # returned with nothing queued
        # a real OS error on the transmit socket: the frame is dropped and counted, not raised
        radio._tx.close()
        radio.send(b"x")
        assert radio.counters.dropped == 1 and radio.counters.sent == 0
        assert radio.counters.errors == {"EBADF": 1}


def test_oversize_refused_and_dropped(group):
    big_url = group + "&max_payload=100"
    with open_device("radio", group) as small, open_device("radio", big_url) as big:
        assert small.max_payload == 84 and big.max_payload == 100
        with pytest.raises(PacketError, match="85 bytes exceeds max_payload 84"):
            small.send(bytes(85))
        with pytest.raises(PacketError):
            small.send(b"")
        with pytest.raises(PacketError):
            small.send("text")
        assert small.counters.sent == 0 and small.counters.dropped == 0
        small.send(bytes(84))
        big.send(bytes(90))  # fine for big, too long for small: dropped and counted there
        big.send(b"after")
        # loopback keeps one sender's order: when "after" is in, the 90-byte frame was handled
        assert [d for d, _ in collect(small, 1)] == [b"after"]
        assert small.counters.errors == {"oversize": 1}
        assert [d for d, _ in collect(big, 1)] == [bytes(84)]


def test_close_is_idempotent_and_final(group):
    radio = open_device("radio", group)
    with radio:
        pass
    radio.close()
    assert radio.poll() == []
    with pytest.raises(DeviceIOError):
        radio.send(b"x")


@pytest.mark.parametrize("url, match", [
    ("udp://239.255.42.100", "host:port"),
    ("udp://239.255.42.100:15500?ttl=abc", "ttl"),
    ("udp://239.255.42.100:15500?ttl=256", "ttl"),
    ("udp://239.255.42.100:15500?iface=lo", "iface"),
    ("udp://239.255.42.100:15500?iface=239.1.1.1", "iface"),
    ("udp://239.255.42.100:15500?max_payload=0", "max_payload"),
    ("udp://239.255.42.100:15500?max_payload=70000", "max_payload"),
    ("udp://239.255.42.100:15500?rcvbuf=-1", "rcvbuf"),
    ("udp://239.255.42.100:15500?max_batch=0", "max_batch"),
    ("udp://239.255.42.100:15500?bogus=1", "unknown option"),
    ("udp://239.255.42.100:15500?peers=127.0.0.1:1", "unknown option"),
    ("udp://localhost:15500?peers=127.0.0.1:15501", "IPv4"),
    ("udp://127.0.0.1:15500", "peers="),
    ("udp://127.0.0.1:15500?peers=", "empty"),
    ("udp://127.0.0.1:15500?peers=127.0.0.1", "IPv4:port"),
    ("udp://127.0.0.1:15500?peers=127.0.0.1:0", "IPv4:port"),
    ("udp://127.0.0.1:15500?peers=255.255.255.255:15501", "unicast"),
    ("udp://127.0.0.1:15500?peers=239.1.1.1:15501", "unicast"),
    ("udp://0.0.0.0:15500?peers=127.0.0.1:15501", "own address"),
    ("udp://127.0.0.1:15500/path?peers=127.0.0.1:15501", "path"),
])
def test_bad_urls_and_options(url, match):
    with pytest.raises(DeviceInitError, match=match):
        open_device("radio", url)


def test_bind_failure_is_a_device_init_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        with pytest.raises(DeviceInitError, match="cannot open"):
            open_device("radio", f"udp://127.0.0.1:{port}?peers=127.0.0.1:{port + 1 if port < 65535 else 1}")
    with pytest.raises(DeviceInitError, match="cannot open"):  # not a local interface address
        UdpRadio("239.255.42.101", free_port(), iface="192.0.2.1")


# -- floods (issue 9, item 3) ------------------------------------------------------------------
@pytest.fixture
def pair():
    """A unicast radio and its one peer, a plain socket at the peer's address."""
    port, peer_port = free_port(), free_port()
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", peer_port))
    radio = open_device("radio", f"udp://127.0.0.1:{port}?peers=127.0.0.1:{peer_port}")
    yield radio, peer
    radio.close()
    peer.close()


def _sent_in_order(peer, radio, n, start=0):
    for i in range(start, start + n):
        peer.sendto(b"frame %04d" % i, radio.address)


def test_poll_reads_at_most_its_limit_and_leaves_the_rest_queued(pair):
    radio, peer = pair
    _sent_in_order(peer, radio, 10)
    got = []
    end = time.monotonic() + WAIT
    while not got and time.monotonic() < end:
        got = radio.poll(limit=3)
    assert [d for d, _ in got] == [b"frame 0000", b"frame 0001", b"frame 0002"]
    assert radio.counters.received == 3
    rest = collect(radio, 7)
    assert [d for d, _ in rest] == [b"frame %04d" % i for i in range(3, 10)]
    assert radio.poll(limit=0) == []


def test_a_flood_is_dropped_by_the_kernel_and_counted(pair):
    radio, peer = pair
    rcvbuf = radio._rx.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    assert 32768 <= rcvbuf <= 2 * 32768  # the small default (Linux doubles what is asked)
    n = 3000  # far more than the queue holds, sent before anything is read
    _sent_in_order(peer, radio, n)
    got = []
    while True:  # read everything the kernel kept
        batch = radio.poll()
        if not batch:
            break
        got += batch
    kept = len(got)
    assert 0 < kept < n and [d for d, _ in got] == [b"frame %04d" % i for i in range(kept)]
    # the kernel's count rides on the datagrams queued after the drops: send one more
    _sent_in_order(peer, radio, 1, start=n)
    (last, _), = collect(radio, 1)
    assert last == b"frame %04d" % n
    assert radio.kernel_drops == n - kept and radio.counters.errors["kernel_drops"] == n - kept
    assert radio.counters.received == kept + 1


def test_unicast_drops_datagrams_from_anyone_but_its_peers(pair):
    radio, peer = pair
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
        stranger.bind(("127.0.0.1", 0))
        for _ in range(5):
            stranger.sendto(b"not a peer", radio.address)
        peer.sendto(b"from the peer", radio.address)
        got = collect(radio, 1)
    assert [d for d, _ in got] == [b"from the peer"]
    assert radio.counters.errors["not_a_peer"] == 5 and radio.counters.received == 1
