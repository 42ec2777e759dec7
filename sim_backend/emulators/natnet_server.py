"""A NatNet server on loopback that streams simulated robots the way Motive does.

It speaks the bytes of OptiTrack's NatNet protocol (the layout is documented in the
NatNet SDK; the client-side parser is ``drivers.natnet_protocol``, which this module does
not import: the two are independent encodings of the same format, so a test pairing
them checks one against the other).

Sockets and traffic
-------------------
Two UDP sockets bound to ``host`` (which must be in 127.0.0.0/8): the command socket
(``command_port``, 0 = any free port) and the data socket (``data_port``, 0 = any free
port); the chosen ports are the attributes :attr:`NatNetServer.command_port` and
:attr:`NatNetServer.data_port`. On the command socket it answers

* NAT_CONNECT (0) with NAT_SERVERINFO (1): app name (256 bytes), app version and NatNet
  version (4 bytes each), clock frequency (uint64, 1e9 ticks/s), data port (uint16),
  is-multicast (uint8), multicast group (4 bytes); the sender becomes a unicast client;
* NAT_REQUEST_MODELDEF (4) with NAT_MODELDEF (5): one marker set and one rigid body
  description per robot, in the framing of ``natnet_version``;
* NAT_KEEPALIVE (10): refreshes the client, no answer;
* NAT_REQUEST (2): answered with NAT_RESPONSE (3) carrying the int32 0;
* anything else (or a datagram shorter than its header) with NAT_UNRECOGNIZED_REQUEST
  (100); everything is counted in :attr:`NatNetServer.requests`.

Every 1/``rate_hz`` s it sends one NAT_FRAMEOFDATA (7) from the data socket: with
``multicast=None`` to every unicast client heard in the last ``client_timeout`` s, at
the address its NAT_CONNECT came from; otherwise to ``(multicast, data_port)`` with
IP_MULTICAST_IF = ``host`` and TTL 0, so nothing leaves the machine.

Frames hold per robot a marker set (3 markers around the body), a rigid body (id,
position, quaternion, mean error 0.0005 m, params bit 0 = valid; an untracked body is
sent at the origin with the identity rotation, as its params say it is not valid) and
3 labeled markers; no legacy markers, skeletons, assets, force plates or devices. The
suffix carries the server time since :meth:`start` as the timestamp and the 1 GHz
tick count in the three high-resolution stamps (and, in 4.x, the precision timestamp).

The simulated world stays outside: ``bodies()`` returns ``(id, name, x, y, yaw,
valid)`` per robot in planar coordinates (metres, rad, yaw counter-clockwise seen from
above) and is called from the server thread once per frame and on each model request.
Motive's frame is Y-up (planar x = X, y = -Z, yaw about +Y) unless ``up="z"``
(x = X, y = Y, yaw about +Z). Frame loss can be injected with ``drop_rate`` and a
``numpy.random.Generator``; :meth:`send_raw` sends arbitrary bytes to the clients.
"""

from __future__ import annotations

import ipaddress
import math
import select
import socket
import struct
import threading
import time
from collections import Counter
from collections.abc import Callable

from qbot_runtime.errors import ConfigError

Body = tuple[int, str, float, float, float, bool]

_HEADER = struct.Struct("<HH")
_RB = struct.Struct("<i3f4ffh")
_LABELED = struct.Struct("<i3ffhf")
_CLOCK_HZ = 1_000_000_000


def planar_to_motive(x: float, y: float, yaw: float, up: str = "y", height: float = 0.0):
    """The 3-D position and quaternion (qx, qy, qz, qw) of a planar pose.

    Y-up: X = x, Y = height, Z = -y and a rotation by ``yaw`` about +Y, q = (0, sin(yaw/2),
    0, cos(yaw/2)); it turns the body's +X axis to (cos yaw, 0, -sin yaw), which is planar
    (cos yaw, sin yaw). Z-up: (x, y, height) and q = (0, 0, sin(yaw/2), cos(yaw/2)).
    """
    s, c = math.sin(yaw / 2.0), math.cos(yaw / 2.0)
    if up == "y":
        return (x, height, -y), (0.0, s, 0.0, c)
    if up == "z":
        return (x, y, height), (0.0, 0.0, s, c)
    raise ConfigError(f"up must be 'y' or 'z', not {up!r}")


def _cstr(text: str) -> bytes:
    return text.encode("utf-8") + b"\0"


def _packet(msg_id: int, payload: bytes) -> bytes:
    return _HEADER.pack(msg_id, min(len(payload), 0xFFFF)) + payload


class NatNetServer:
    """Motive's streaming side, on loopback, for tests and the SIL world.

    Parameters
    ----------
    bodies : callable
        ``bodies() -> [(id, name, x, y, yaw, valid), ...]`` in planar coordinates.
    natnet_version : tuple
        NatNet version announced and used for framing: (3, 0), (3, 1), (4, 0), (4, 1).
    rate_hz : float
        Frames per second.
    host : str
        Loopback address both sockets bind to (127.0.0.0/8 only).
    command_port, data_port : int
        Ports to bind, 0 = pick a free one.
    multicast : str or None
        Multicast group for the frames, or None to stream unicast to connected clients.
    up : {"y", "z"}
        Motive's up axis.
    app_name, app_version
        What NAT_SERVERINFO says the server is.
    height : float
        Height of the rigid bodies above the floor, m.
    drop_rate : float
        Probability that a frame is not sent (needs ``rng``).
    rng : numpy.random.Generator, optional
        Source of the frame drops and the bit flips.
    flip_rate : float
        Probability that a frame goes out with :attr:`flip_bits` (1) random bits of the whole
        datagram flipped (the corruption a flaky link or a broken switch gives). Both can be
        set while it runs.
    client_timeout : float
        A unicast client not heard from for this long gets no more frames, s.
    """

    def __init__(self, bodies: Callable[[], list[Body]], natnet_version=(4, 1), rate_hz: float = 120.0,
                 host: str = "127.0.0.1", command_port: int = 0, data_port: int = 0,
                 multicast: str | None = None, up: str = "y", *, app_name: str = "Motive",
                 app_version=(3, 1, 0, 0), height: float = 0.0, drop_rate: float = 0.0, rng=None,
                 client_timeout: float = 10.0, flip_rate: float = 0.0):
        if not ipaddress.ip_address(host) in ipaddress.ip_network("127.0.0.0/8"):
            raise ConfigError(f"NatNetServer host must be a loopback address, not {host}")
        if multicast is not None and not ipaddress.ip_address(multicast).is_multicast:
            raise ConfigError(f"{multicast} is not a multicast group")
        v = (tuple(int(c) for c in natnet_version) + (0, 0, 0, 0))[:4]
        if v[:2] not in ((3, 0), (3, 1), (4, 0), (4, 1)):
            raise ConfigError(f"NatNetServer speaks NatNet 3.0, 3.1, 4.0, 4.1, not {v[0]}.{v[1]}")
        if up not in ("y", "z"):
            raise ConfigError(f"up must be 'y' or 'z', not {up!r}")
        if not rate_hz > 0:
            raise ConfigError("rate_hz must be > 0")
        if (drop_rate or flip_rate) and rng is None:
            raise ConfigError("drop_rate and flip_rate need a numpy.random.Generator as rng")
        self.bodies = bodies
        self.version = v
        self.rate_hz = float(rate_hz)
        self.host = host
        self.multicast = multicast
        self.up = up
        self.app_name = app_name
        self.app_version = (tuple(int(c) for c in app_version) + (0, 0, 0, 0))[:4]
        self.height = float(height)
        self.drop_rate = float(drop_rate)
        self.flip_rate = float(flip_rate)
        self.flip_bits = 1  #: bits flipped in a frame that is flipped
        self.frames_flipped = 0
        self.rng = rng
        self.client_timeout = float(client_timeout)

        self.requests: Counter = Counter()  #: requests received, by message id
        self.frames_sent = 0
        self.frames_dropped = 0
        self.send_errors = 0
        self.frame_number = 0
        self._clients: dict[tuple[str, int], float] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic()
        self._closed = False

        self._cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._cmd.bind((host, command_port))
            self._data.bind((host, data_port))
            if multicast is not None:
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(host))
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        except OSError:
            self._cmd.close()
            self._data.close()
            raise
        self._cmd.setblocking(False)
        self.command_port = self._cmd.getsockname()[1]
        self.data_port = self._data.getsockname()[1]

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> NatNetServer:
        """Start answering and streaming (a daemon thread). Returns self."""
        if self._thread is None and not self._closed:
            self._t0 = time.monotonic()
            self._thread = threading.Thread(target=self._run, name="natnet-server", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread and close the sockets. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._cmd.close()
        self._data.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def clients(self) -> list[tuple[str, int]]:
        """Unicast clients that connected, by address."""
        with self._lock:
            return list(self._clients)

    # ------------------------------------------------------------------ encoding

    def server_info(self) -> bytes:
        """The NAT_SERVERINFO packet."""
        group = self.multicast or "0.0.0.0"
        payload = (self.app_name.encode("utf-8")[:255].ljust(256, b"\0") + bytes(self.app_version)
                   + bytes(self.version)
                   + struct.pack("<QHB", _CLOCK_HZ, self.data_port, self.multicast is not None)
                   + socket.inet_aton(group))
        return _packet(1, payload)

    def _sized(self) -> bool:
        return self.version[:2] >= (4, 1)

    def _described(self, kind: int, body: bytes) -> bytes:
        if self._sized():
            return struct.pack("<iI", kind, len(body)) + body
        return struct.pack("<i", kind) + body

    def model_def(self, bodies: list[Body] | None = None) -> bytes:
        """The NAT_MODELDEF packet for ``bodies`` (default: ``self.bodies()``)."""
        bodies = self.bodies() if bodies is None else bodies
        items = []
        markers = ("m1", "m2", "m3")
        offsets = ((0.05, 0.0, 0.0), (-0.05, 0.0, 0.04), (-0.05, 0.0, -0.04))
        for body_id, name, *_ in bodies:
            items.append(self._described(0, _cstr(name) + struct.pack("<i", len(markers))
                                         + b"".join(_cstr(m) for m in markers)))
            rb = _cstr(name) + struct.pack("<ii3f", int(body_id), -1, 0.0, 0.0, 0.0)
            rb += struct.pack("<i", len(offsets))
            rb += b"".join(struct.pack("<3f", *o) for o in offsets)
            rb += b"".join(struct.pack("<i", k + 1) for k in range(len(offsets)))
            if self.version[0] >= 4:
                rb += b"".join(_cstr(m) for m in markers)
            items.append(self._described(1, rb))
        return _packet(5, struct.pack("<i", len(items)) + b"".join(items))

    def _section(self, count: int, items: bytes) -> bytes:
        if self._sized():
            return struct.pack("<iI", count, len(items)) + items
        return struct.pack("<i", count) + items

    def frame(self, bodies: list[Body], frame_number: int, t: float) -> bytes:
        """The NAT_FRAMEOFDATA packet for ``bodies`` at server time ``t``."""
        marker_sets, rigid, labeled = [], [], []
        for body_id, name, x, y, yaw, valid in bodies:
            (px, py, pz), q = planar_to_motive(x, y, yaw, self.up, self.height)
            if not valid:
                (px, py, pz), q = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)
            pts = [(px + dx, py + dy, pz + dz) for dx, dy, dz in
                   ((0.05, 0.0, 0.0), (-0.05, 0.0, 0.04), (-0.05, 0.0, -0.04))]
            marker_sets.append(_cstr(name) + struct.pack("<i", 3) + b"".join(struct.pack("<3f", *p) for p in pts))
            rigid.append(_RB.pack(int(body_id), px, py, pz, *q, 0.0005, 1 if valid else 0))
            labeled.extend(_LABELED.pack((int(body_id) << 16) | (k + 1), *p, 0.014, 0, 0.0001)
                           for k, p in enumerate(pts))
        ticks = int(t * _CLOCK_HZ)
        out = struct.pack("<i", frame_number)
        out += self._section(len(marker_sets), b"".join(marker_sets))
        out += self._section(0, b"")  # legacy other markers
        out += self._section(len(rigid), b"".join(rigid))
        out += self._section(0, b"")  # skeletons
        if self._sized():
            out += self._section(0, b"")  # assets
        out += self._section(len(labeled), b"".join(labeled))
        out += self._section(0, b"")  # force plates
        out += self._section(0, b"")  # devices
        out += struct.pack("<IIdQQQ", 0, 0, t, ticks, ticks, ticks)
        if self.version[0] >= 4:
            out += struct.pack("<II", int(t), int((t % 1.0) * 2**32) & 0xFFFFFFFF)
        out += struct.pack("<h", 0)
        return _packet(7, out)

    # ------------------------------------------------------------------ the thread

    def send_raw(self, datagram: bytes) -> None:
        """Send ``datagram`` as it is to the clients (or the group) from the data socket."""
        for addr in self._targets():
            try:
                self._data.sendto(datagram, addr)
            except OSError:
                self.send_errors += 1

    def _targets(self) -> list[tuple[str, int]]:
        if self.multicast is not None:
            return [(self.multicast, self.data_port)]
        now = time.monotonic()
        with self._lock:
            for addr in [a for a, seen in self._clients.items() if now - seen > self.client_timeout]:
                del self._clients[addr]
            return list(self._clients)

    def _answer(self, datagram: bytes, addr) -> None:
        if len(datagram) < _HEADER.size:
            self.requests["short"] += 1
            reply = _packet(100, b"")
        else:
            msg_id, _size = _HEADER.unpack_from(datagram, 0)
            self.requests[msg_id] += 1
            reply = None
            if msg_id == 0:
                with self._lock:
                    self._clients[addr] = time.monotonic()
                reply = self.server_info()
            elif msg_id == 4:
                reply = self.model_def()
            elif msg_id == 10:
                with self._lock:
                    if addr in self._clients:
                        self._clients[addr] = time.monotonic()
            elif msg_id == 2:
                reply = _packet(3, struct.pack("<i", 0))
            else:
                reply = _packet(100, b"")
        if reply is not None:
            try:
                self._cmd.sendto(reply, addr)
            except OSError:
                self.send_errors += 1

    def _stream(self) -> None:
        bodies = list(self.bodies())
        self.frame_number += 1
        if self.drop_rate and self.rng.random() < self.drop_rate:
            self.frames_dropped += 1
            return
        packet = self.frame(bodies, self.frame_number, time.monotonic() - self._t0)
        if self.flip_rate and self.rng.random() < self.flip_rate:
            packet = bytearray(packet)
            for bit in self.rng.integers(8 * len(packet), size=self.flip_bits):
                packet[bit // 8] ^= 1 << (bit % 8)
            packet = bytes(packet)
            self.frames_flipped += 1
        for addr in self._targets():
            try:
                self._data.sendto(packet, addr)
                self.frames_sent += 1
            except OSError:
                self.send_errors += 1

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_frame = time.monotonic()
        while not self._stop.is_set():
            wait = max(0.0, min(next_frame - time.monotonic(), 0.05))
            try:
                readable, _, _ = select.select([self._cmd], [], [], wait)
            except (OSError, ValueError):
                return
            if readable:
                while True:
                    try:
                        datagram, addr = self._cmd.recvfrom(65536)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        if self._stop.is_set():
                            return
                        break
                    self._answer(datagram, addr)
            now = time.monotonic()
            if now >= next_frame:
                self._stream()
                next_frame += period
                if next_frame < now - period:  # fell far behind (loaded machine): do not burst
                    next_frame = now + period
