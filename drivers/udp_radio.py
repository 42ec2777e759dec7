"""A broadcast radio over UDP: IPv4 multicast, or unicast to a fixed list of peers.

Wire format
-----------
Each :meth:`UdpRadio.send` is one UDP datagram whose payload is the frame exactly as given
(a MAVLink 2 state packet in practice, see :mod:`qbot_runtime.comm.mavlink_codec`); nothing is
added, so a capture can be read by MAVLink tools. Frames longer than ``max_payload``
(84 bytes by default, one unfragmented Zigbee broadcast, so the UDP radio carries what an
XBee could) are refused with :class:`~qbot_runtime.errors.PacketError` on send and dropped
(counted as ``errors["oversize"]``) on receive.

URLs
----
Multicast (the default way, any number of robots and processes, one host or a LAN)::

    udp://239.255.42.100:15500?ttl=0&iface=127.0.0.1&max_payload=84

``host:port`` is the group and UDP port. Options: ``ttl`` (0..255, default 0: datagrams
never leave this host; set 1 for a LAN), ``iface`` (IPv4 address of the local interface
used for ``IP_MULTICAST_IF`` and for the group membership, default 0.0.0.0 = the kernel's
choice), ``max_payload`` (1..65507, default 84), ``rcvbuf`` (socket receive buffer, bytes,
default 32768: see Floods), ``max_batch`` (datagrams one poll reads at most, default 64).
The receive socket is bound to ``group:port`` with ``SO_REUSEADDR``/``SO_REUSEPORT`` so
several processes on one host share the group; ``IP_MULTICAST_LOOP`` stays on for them.

Unicast, when multicast is not available::

    udp://127.0.0.1:15500?peers=127.0.0.1:15501,127.0.0.1:15502

``host:port`` is this robot's own address (a specific IPv4 address, not 0.0.0.0) and every
frame is sent once to each peer. No broadcast address is ever used (``SO_BROADCAST`` is not
set, so the kernel refuses one). A peer sends from its own ``host:port`` (one socket sends
and receives), so a datagram from an address that is not a peer is dropped as soon as it is
read (counted as ``errors["not_a_peer"]``).

Own frames
----------
Multicast loops each frame back to the sender. They are filtered here, by source address:
frames are sent from a separate socket bound to ``iface:<ephemeral port>``, and a received
datagram whose source is exactly that address is the radio's own (counted in
:attr:`UdpRadio.echoes`). With ``iface`` 0.0.0.0 the source IP is not known in advance, so
a datagram from the same port that equals one of the last 64 frames sent is taken as own.
In unicast mode the socket's own ``host:port`` is filtered (if it is listed as a peer).
A higher layer may still drop frames carrying its own MAVLink system id.

Timing
------
Both sockets are non-blocking. :meth:`send` never waits: a frame the kernel cannot take at
once (``EAGAIN``) or cannot route is dropped and counted in ``counters.dropped`` and
``counters.errors``. :meth:`poll` reads what is queued, at most ``limit`` datagrams (the
caller's budget, see :class:`~qbot_runtime.runtime.node.RobotNode`) and at most ``max_batch``, and
returns at once; no thread is needed. Receive times come from the clock passed to
:meth:`from_url` / the constructor (``time.monotonic`` by default).

Floods
------
Whatever the sender does, one poll costs at most ``limit`` reads (about 1 us each). What is
not read waits in the kernel's receive queue; its small default size (``rcvbuf`` 32768
bytes, which the kernel doubles: about 78 datagrams of this size) makes the kernel drop the
excess of a flood before anything of this process sees it, and keeps what is read fresh.
Where the kernel offers ``SO_RXQ_OVFL`` (Linux) those drops are counted too:
:attr:`UdpRadio.kernel_drops` and ``errors["kernel_drops"]`` (the count the kernel attached
to the last datagram read, so it lags by the datagrams still queued).
"""

from __future__ import annotations

import collections
import errno
import hashlib
import ipaddress
import socket
import struct
import sys
import time
from typing import Callable

from qbot_runtime.device_url import DeviceURL
from qbot_runtime.errors import DeviceInitError, DeviceIOError, PacketError
from qbot_runtime.ports import Clock, Radio, RadioCounters, RadioMeta

_UDP_MAX = 65507
_OPTIONS_MC = {"ttl", "iface", "max_payload", "rcvbuf", "max_batch"}
_OPTIONS_UC = {"peers", "max_payload", "rcvbuf", "max_batch"}
_RECENT = 64
DEFAULT_RCVBUF = 32768
DEFAULT_MAX_BATCH = 64
#: the kernel's drop count on received datagrams (Linux; Python has no constant for it)
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40 if sys.platform.startswith("linux") else None)
_DROPS = struct.Struct("=I")


def _ipv4(text: str, what: str, url: str) -> ipaddress.IPv4Address:
    try:
        return ipaddress.IPv4Address(text)
    except ValueError:
        raise DeviceInitError(f"{url}: {what} {text!r} is not an IPv4 address") from None


def _endpoint(text: str, url: str) -> tuple[str, int]:
    host, sep, port = text.strip().rpartition(":")
    if not sep or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise DeviceInitError(f"{url}: peer {text!r} is not IPv4:port")
    addr = _ipv4(host, "peer", url)
    if addr.is_multicast or addr.is_unspecified or addr == ipaddress.IPv4Address("255.255.255.255"):
        raise DeviceInitError(f"{url}: peer {text!r} must be a unicast address")
    return str(addr), int(port)


def _time_source(clock) -> Callable[[], float]:
    if clock is None:
        return time.monotonic
    if isinstance(clock, Clock):
        return clock.now
    if callable(clock):
        return clock
    raise DeviceInitError(f"clock must be a Clock or a callable, not {type(clock).__name__}")


class UdpRadio(Radio):
    """The :class:`~qbot_runtime.ports.Radio` port over UDP (see the module docstring).

    Parameters
    ----------
    host : str
        Multicast group, or (unicast mode) this radio's own IPv4 address.
    port : int
        UDP port (group port, or own port in unicast mode).
    ttl : int
        Multicast TTL, 0..255 (0 keeps traffic on this host).
    iface : str
        Local interface address for multicast, "0.0.0.0" for the kernel's choice.
    peers : list of (str, int), optional
        Unicast mode: where every frame goes. Required when ``host`` is not multicast.
    max_payload : int
        Largest frame, bytes (84).
    rcvbuf : int
        ``SO_RCVBUF`` of the receive socket (32768; the kernel doubles it).
    max_batch : int
        Datagrams one :meth:`poll` reads at most (64).
    clock : Clock or callable, optional
        Time source for :class:`~qbot_runtime.ports.RadioMeta` ``t``.

    Attributes
    ----------
    counters : RadioCounters
        ``sent`` / ``received`` frames, ``dropped`` frames not sent, ``errors`` by reason
        (``EAGAIN`` and other errno names on send; ``oversize``, ``not_a_peer``,
        ``kernel_drops``, errno names on receive).
    echoes : int
        Own frames looped back and filtered.
    kernel_drops : int or None
        Datagrams the kernel dropped because the receive queue was full (``SO_RXQ_OVFL``);
        None where the kernel does not tell.
    """

    def __init__(self, host: str, port: int, *, ttl: int = 0, iface: str = "0.0.0.0",
                 peers=None, max_payload: int = 84, rcvbuf: int = DEFAULT_RCVBUF,
                 max_batch: int = DEFAULT_MAX_BATCH, clock=None):
        url = f"udp://{host}:{port}"
        addr = _ipv4(host, "host", url)
        if not isinstance(port, int) or not 1 <= port <= 65535:
            raise DeviceInitError(f"{url}: port must be 1..65535")
        if not isinstance(max_payload, int) or not 1 <= max_payload <= _UDP_MAX:
            raise DeviceInitError(f"{url}: max_payload={max_payload!r} outside 1..{_UDP_MAX}")
        if rcvbuf is not None and (not isinstance(rcvbuf, int) or rcvbuf <= 0):
            raise DeviceInitError(f"{url}: rcvbuf={rcvbuf!r} must be a positive integer")
        if not isinstance(max_batch, int) or max_batch < 1:
            raise DeviceInitError(f"{url}: max_batch={max_batch!r} must be a positive integer")
        self.multicast = addr.is_multicast
        if self.multicast:
            if peers:
                raise DeviceInitError(f"{url}: peers= is for unicast mode, {host} is a multicast group")
            if not isinstance(ttl, int) or not 0 <= ttl <= 255:
                raise DeviceInitError(f"{url}: ttl={ttl!r} outside 0..255")
            if_addr = _ipv4(iface, "iface", url)
            if if_addr.is_multicast:
                raise DeviceInitError(f"{url}: iface {iface} must be a local interface address")
        else:
            if addr.is_unspecified or str(addr) == "255.255.255.255":
                raise DeviceInitError(f"{url}: unicast mode needs this radio's own address, not {host}")
            if not peers:
                raise DeviceInitError(f"{url}: {host} is not a multicast group; give peers=ip:port,...")
        self.host, self.port, self.ttl, self.iface = str(addr), port, ttl, iface
        self._max_payload = max_payload
        self.max_batch = max_batch
        self._now = _time_source(clock)
        self.counters = RadioCounters()
        self.echoes = 0
        self.kernel_drops: int | None = None
        self._cmsg = 0  # ancillary buffer size for the drop count; 0 = recvfrom
        self._sources: dict = {}  # (ip, port) -> "ip:port", so a flood does not format strings
        self._recent = collections.deque(maxlen=_RECENT)
        self._closed = False
        self._rx = self._tx = None
        try:
            if self.multicast:
                self._open_multicast(rcvbuf)
                self.destinations = [(self.host, port)]
            else:
                self._open_unicast(rcvbuf)
                self.destinations = [_endpoint(f"{h}:{p}", url) for h, p in peers]
        except OSError as exc:
            self.close()
            raise DeviceInitError(f"{url}: cannot open the UDP radio: {exc.strerror or exc}") from None
        except DeviceInitError:
            self.close()
            raise
        self._own = self._tx.getsockname()
        self._peers = None if self.multicast else frozenset(self.destinations)
        if SO_RXQ_OVFL is not None:
            try:
                self._rx.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
                self._cmsg = socket.CMSG_SPACE(_DROPS.size)
                self.kernel_drops = 0
            except OSError:
                pass

    # -- opening ----------------------------------------------------------------------------
    def _open_multicast(self, rcvbuf):
        rx = self._rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if hasattr(socket, "SO_REUSEPORT"):
            rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        if rcvbuf:
            rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        rx.bind((self.host, self.port))  # only this group's datagrams on this port
        mreq = socket.inet_aton(self.host) + socket.inet_aton(self.iface)
        rx.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        rx.setblocking(False)
        tx = self._tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        tx.bind((self.iface, 0))
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(self.iface))
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, self.ttl)
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        tx.setblocking(False)

    def _open_unicast(self, rcvbuf):
        sock = self._rx = self._tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        if rcvbuf:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        sock.bind((self.host, self.port))
        sock.setblocking(False)

    @classmethod
    def from_url(cls, url: DeviceURL, clock=None, **_context) -> "UdpRadio":
        """Open the radio named by ``udp://host:port?options`` (see the module docstring)."""
        if url.scheme != "udp":
            raise DeviceInitError(f"{url.text}: not a udp:// URL")
        if not url.host or url.port is None:
            raise DeviceInitError(f"{url.text}: give host:port (multicast group or own address)")
        if url.path not in ("", "/"):
            raise DeviceInitError(f"{url.text}: unexpected path {url.path!r}")
        multicast = _ipv4(url.host, "host", url.text).is_multicast
        allowed = _OPTIONS_MC if multicast else _OPTIONS_UC
        unknown = sorted(set(url.options) - allowed)
        if unknown:
            raise DeviceInitError(f"{url.text}: unknown option(s) {', '.join(unknown)} "
                                  f"(known: {', '.join(sorted(allowed))})")
        peers = None
        if "peers" in url.options:
            peers = [_endpoint(p, url.text) for p in url.options["peers"].split(",") if p.strip()]
            if not peers:
                raise DeviceInitError(f"{url.text}: peers= is empty")
        return cls(url.host, url.port, ttl=url.option("ttl", 0, int),
                   iface=url.option("iface", "0.0.0.0"), peers=peers,
                   max_payload=url.option("max_payload", 84, int),
                   rcvbuf=url.option("rcvbuf", DEFAULT_RCVBUF, int),
                   max_batch=url.option("max_batch", DEFAULT_MAX_BATCH, int), clock=clock)

    # -- the port ---------------------------------------------------------------------------
    @property
    def max_payload(self) -> int:
        return self._max_payload

    @property
    def address(self) -> tuple[str, int]:
        """Source address of this radio's frames (what the echo filter matches)."""
        return self._own

    def _count(self, reason: str) -> None:
        self.counters.errors[reason] = self.counters.errors.get(reason, 0) + 1

    def send(self, payload: bytes) -> None:
        """Send one frame to the group (or every peer) without waiting.

        Raises
        ------
        PacketError
            Empty, not bytes, or longer than :attr:`max_payload`.
        DeviceIOError
            The radio is closed.
        """
        if self._closed:
            raise DeviceIOError(f"udp://{self.host}:{self.port}: send on a closed radio")
        try:
            data = bytes(payload)
        except TypeError:
            raise PacketError(f"a frame must be bytes, not {type(payload).__name__}") from None
        if not data:
            raise PacketError("refusing to send an empty frame")
        if len(data) > self._max_payload:
            raise PacketError(f"frame of {len(data)} bytes exceeds max_payload {self._max_payload}")
        ok = 0
        for dest in self.destinations:
            try:
                self._tx.sendto(data, dest)
                ok += 1
            except BlockingIOError:
                self._count("EAGAIN")
            except OSError as exc:
                self._count(errno.errorcode.get(exc.errno, "OSError"))
        if ok:
            self.counters.sent += 1
            if self.multicast:
                self._recent.append(hashlib.blake2b(data, digest_size=8).digest())
        else:
            self.counters.dropped += 1

    def _is_own(self, data: bytes, src) -> bool:
        if src == self._own:
            return True
        if self.multicast and self._own[0] == "0.0.0.0" and src[1] == self._own[1]:
            return hashlib.blake2b(data, digest_size=8).digest() in self._recent
        return False

    def poll(self, limit: int | None = None) -> list[tuple[bytes, RadioMeta]]:
        """Frames queued since the last poll, oldest first, at most ``limit`` (and at most
        :attr:`max_batch`) datagrams read; returns at once. What is not read stays queued in
        the kernel, which drops what does not fit (see Floods in the module docstring)."""
        if self._closed:
            return []
        reads = self.max_batch if limit is None else max(0, min(int(limit), self.max_batch))
        out = []
        t = None
        rx, cmsg, peers, sources = self._rx, self._cmsg, self._peers, self._sources
        size = self._max_payload + 1  # a longer datagram comes out cut to this: oversize
        metas: dict = {}  # one RadioMeta per source a poll (frozen, so shared): a flood makes few
        drops = None
        for _ in range(reads):
            try:
                if cmsg:
                    data, anc, _flags, src = rx.recvmsg(size, cmsg)
                    if anc:
                        drops = anc
                else:
                    data, src = rx.recvfrom(size)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # e.g. ECONNREFUSED reported after a unicast send
                self._count("rx_" + errno.errorcode.get(exc.errno, "OSError"))
                continue
            src = src[:2]
            if self._is_own(data, src):
                self.echoes += 1
                continue
            if peers is not None and src not in peers:
                self._count("not_a_peer")
                continue
            if len(data) > self._max_payload:
                self._count("oversize")
                continue
            meta = metas.get(src)
            if meta is None:
                if t is None:
                    t = float(self._now())
                source = sources.get(src)
                if source is None:
                    if len(sources) > 1024:  # spoofed sources must not grow this without bound
                        sources.clear()
                    source = sources[src] = f"{src[0]}:{src[1]}"
                meta = metas[src] = RadioMeta(t, source)
            out.append((data, meta))
        self.counters.received += len(out)
        if drops is not None:
            self._note_drops(drops)
        return out

    def _note_drops(self, ancillary) -> None:
        for level, kind, value in ancillary:
            if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL and len(value) >= _DROPS.size:
                (n,) = _DROPS.unpack_from(value)
                if self.kernel_drops is None or n > self.kernel_drops:
                    self.kernel_drops = n
                    self.counters.errors["kernel_drops"] = n

    def close(self) -> None:
        """Close the sockets (leaving the group). Idempotent."""
        self._closed = True
        for sock in {id(s): s for s in (self._rx, self._tx) if s is not None}.values():
            try:
                sock.close()
            except OSError:
                pass
        self._rx = self._tx = None
