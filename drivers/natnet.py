"""OptiTrack Motive over NatNet as the runtime's :class:`~qbot_runtime.ports.Mocap` port.

URL and options
---------------
``natnet://SERVER?rigid_body=qbot1&up=y&multicast=239.255.42.99`` where SERVER is the
Motive machine's address and the options are

``rigid_body``    the robot's rigid body: its name in Motive, or its streaming id (a
                  number that no body is named); required
``up``            Motive's up axis, ``y`` (Motive's default) or ``z``
``multicast``     the group frames are sent to; absent or ``none`` = unicast
``command_port``  server command port, default 1510
``data_port``     data port (the port multicast frames arrive on), default 1511
``local``         local interface address to bind and join the group on, default 0.0.0.0
``version``       force the NatNet framing (``3.0``, ``3.1``, ``4.0``, ``4.1``); default:
                  the version the server announces
``timeout``       seconds to wait for each handshake answer when opening, default 2.0

Traffic and timeouts
--------------------
Opening sends NAT_CONNECT from a UDP command socket bound to ``(local, 0)`` to
``(SERVER, command_port)``, repeated every 0.25 s until NAT_SERVERINFO arrives or
``timeout`` passes (then :class:`~qbot_runtime.errors.DeviceInitError` naming the URL);
then NAT_REQUEST_MODELDEF the same way until NAT_MODELDEF arrives, and resolves
``rigid_body`` against the names and ids it lists (unknown: DeviceInitError listing
them). In unicast the server sends frames to the command socket, and the driver sends
NAT_KEEPALIVE every second so the server keeps it registered. With ``multicast`` a
data socket bound to ``data_port`` joins the group on ``local``. A daemon thread waits
on the sockets (select, 0.1 s wake-up so :meth:`NatNetMocap.close` is quick), parses each
datagram (see :mod:`drivers.natnet_protocol` for the wire format) and keeps the newest
pose of our body; when a frame says the tracked models changed it asks for the model
definition again (at most once a second). :meth:`NatNetMocap.latest` only takes that pose
under a lock and never waits on I/O. Malformed datagrams are dropped and counted in
:attr:`NatNetMocap.counters`; nothing from the network raises out of the thread.

Only the configured server is believed: a datagram is used (handshake answers included)
only when it comes from SERVER's address (resolved once when opening) and from its command
port or a data port (the URL's ``data_port`` or the one NAT_SERVERINFO announces), the
ports Motive sends from. Anything else, a spoofed frame in the multicast group or a
datagram sent to the command socket from another program, is dropped and counted in
``counters.foreign`` (and ``counters.foreign_sources``, the first few ``ip:port``), never
parsed. Name the server in the URL by the address it sends from on the robots' network.

Planar pose
-----------
The robot's heading is its rigid body's +X axis (create the body in Motive with the
robot facing +X). Y-up (default): planar x = X, y = -Z, and yaw is the heading turned
about +Y, ``yaw = atan2(2(qw qy - qx qz), 1 - 2(qy^2 + qz^2))``; (x, y, up) = (X, -Z, Y)
is right-handed, so yaw is counter-clockwise seen from above. Z-up: x = X, y = Y,
``yaw = atan2(2(qw qz + qx qy), 1 - 2(qy^2 + qz^2))``. The quaternion is normalised
first; a zero or non-finite quaternion or position gives a sample with ``valid=False``
(and yaw 0 for a degenerate quaternion), never NaN. ``PoseSample.t`` is the local receive
time on the injected clock (``time.monotonic`` by default); the server's frame timestamp
is kept in :attr:`NatNetMocap.last_server_timestamp`.

Why not the ``natnet`` package from PyPI
----------------------------------------
``natnet`` 0.3.0 (python-natnet-client) was read and judged against this project's rules.
It does read the 4.1 byte-size fields of frames and model definitions, but: a malformed
datagram raises ``struct.error`` / ``UnicodeDecodeError`` inside its receive threads,
which are not caught, so one corrupt packet silently ends the stream and nothing counts
drops; its 4.1 frame suffix lacks the two precision-timestamp fields, so the frame
params (tracked models changed) are misread on 4.1 streams; its threads are not daemon
threads and the command thread sends a keep-alive before every receive attempt; it
prints warnings to stdout; its version comparison zips unequal-length tuples (so
``Version(4) >= Version(4, 1)`` is true). The wire format is small, so the parser is
written here instead, tested against hand-built packets and fuzzed.
"""

from __future__ import annotations

import math
import select
import socket
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

from qbot_runtime.device_url import DeviceURL
from qbot_runtime.errors import DeviceInitError, PacketError
from qbot_runtime.ports import Mocap, PoseSample

from . import natnet_protocol as nn

_OPTIONS = {"rigid_body", "up", "multicast", "command_port", "data_port", "local", "version", "timeout"}
_RESEND = 0.25  # s between handshake retries
_KEEPALIVE = 1.0  # s between unicast keep-alives
_MODELDEF_REFRESH = 1.0  # s, least time between model-definition re-requests
_WAKE = 0.1  # s, reader thread's select timeout


@dataclass
class MocapCounters:
    """What the reader thread has seen."""

    datagrams: int = 0  #: datagrams received
    frames: int = 0  #: frames of data parsed
    poses: int = 0  #: frames that held our rigid body
    missing: int = 0  #: frames without our rigid body
    dropped: int = 0  #: malformed datagrams dropped
    foreign: int = 0  #: datagrams from anywhere but the configured server, dropped unread
    foreign_sources: Counter = field(default_factory=Counter)  #: "ip:port" -> datagrams (the first 16 sources)
    messages: Counter = field(default_factory=Counter)  #: well-formed datagrams by message id
    keepalives: int = 0  #: keep-alives sent
    errors: Counter = field(default_factory=Counter)  #: drops and failures by reason


def planar_pose(position, orientation, up: str = "y") -> tuple[float, float, float, bool]:
    """Planar ``(x, y, yaw, ok)`` of a Motive rigid body pose.

    Parameters
    ----------
    position : (X, Y, Z)
        Metres in Motive's frame.
    orientation : (qx, qy, qz, qw)
        Rotation of the body in Motive's frame (need not be normalised).
    up : {"y", "z"}
        Motive's up axis.

    Returns
    -------
    x, y, yaw, ok
        ``ok`` is False when the position or quaternion is non-finite or the quaternion is
        zero; then the non-finite numbers are replaced by 0.
    """
    X, Y, Z = (float(c) for c in position)
    qx, qy, qz, qw = (float(c) for c in orientation)
    ok = all(math.isfinite(c) for c in (X, Y, Z))
    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if not (math.isfinite(norm) and norm > 1e-9):
        ok, yaw = False, 0.0
    else:
        qx, qy, qz, qw = qx / norm, qy / norm, qz / norm, qw / norm
        # heading = R(q) e_x = (1 - 2(qy^2+qz^2), 2(qx qy + qw qz), 2(qx qz - qw qy))
        hx = 1.0 - 2.0 * (qy * qy + qz * qz)
        if up == "y":
            hy = -2.0 * (qx * qz - qw * qy)  # planar y = -Z
        else:
            hy = 2.0 * (qx * qy + qw * qz)
        yaw = math.atan2(hy, hx)
    if up == "y":
        x, y = X, -Z
    else:
        x, y = X, Y
    if not ok:
        x = x if math.isfinite(x) else 0.0
        y = y if math.isfinite(y) else 0.0
    return x, y, yaw, ok


class NatNetMocap(Mocap):
    """The robot's planar pose from a Motive NatNet stream.

    Parameters
    ----------
    server : str
        Address of the Motive machine.
    rigid_body : str or int
        The rigid body's name, or its streaming id.
    up : {"y", "z"}
        Motive's up axis.
    multicast : str or None
        Multicast group of the frames; None for unicast.
    command_port, data_port : int
        Server command port; port multicast frames arrive on.
    local : str
        Local interface address.
    version : str or tuple, optional
        Force the NatNet framing; default the server's.
    timeout : float
        Seconds to wait for each handshake answer.
    clock : qbot_runtime.ports.Clock, optional
        Time base of ``PoseSample.t`` (default ``time.monotonic``).
    url : str, optional
        The device URL, for error messages.
    keepalive_interval : float
        Seconds between NAT_KEEPALIVE messages in unicast (default 1).

    Raises
    ------
    DeviceInitError
        Sockets cannot be opened, the server does not answer, its NatNet version is not
        supported, or ``rigid_body`` is not one of its rigid bodies.
    """

    def __init__(self, server: str, rigid_body, *, up: str = "y", multicast: str | None = None,
                 command_port: int = nn.DEFAULT_COMMAND_PORT, data_port: int = nn.DEFAULT_DATA_PORT,
                 local: str = "0.0.0.0", version=None, timeout: float = 2.0, clock=None,
                 url: str | None = None, keepalive_interval: float = _KEEPALIVE):
        self.url = url or f"natnet://{server}"
        if up not in ("y", "z"):
            raise DeviceInitError(f"{self.url}: up must be y or z, not {up!r}")
        if not timeout > 0:
            raise DeviceInitError(f"{self.url}: timeout must be > 0")
        try:
            self._forced = None if version is None else (
                nn.parse_version(version) if isinstance(version, str) else nn.check_version(version))
        except PacketError as exc:
            raise DeviceInitError(f"{self.url}: version: {exc}") from None
        self.up = up
        self.multicast = multicast
        self._now = clock.now if clock is not None else time.monotonic
        self._server = (server, int(command_port))
        self._data_port = int(data_port)
        self._server_ip: str | None = None  # resolved when opening
        self._timeout = float(timeout)
        self._keepalive_interval = float(keepalive_interval)
        self.counters = MocapCounters()
        self.server_info: nn.ServerInfo | None = None
        self.version: nn.Version | None = None
        self.rigid_bodies: dict[int, str] = {}
        self.body_id: int | None = None
        self.body_name: str | None = None
        self.last_server_timestamp: float | None = None
        self.last_frame_number: int | None = None
        self._tracked = False
        self._pending: PoseSample | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._last_keepalive = 0.0
        self._last_modeldef_request = 0.0
        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        try:
            self._server_ip = self._resolve_server(server)
            self._open_sockets(local, int(data_port))
            self._handshake()
            self._resolve(rigid_body)
        except BaseException:
            self._close_sockets()
            raise
        self._thread = threading.Thread(target=self._run, name=f"natnet-{server}", daemon=True)
        self._thread.start()

    @classmethod
    def from_url(cls, url: DeviceURL, clock=None) -> NatNetMocap:
        """Open the device named by a parsed ``natnet://`` URL (options in the module docstring)."""
        opts = cls.check_url(url)
        return cls(url.host, opts.pop("rigid_body"), clock=clock, url=url.text, **opts)

    @classmethod
    def check_url(cls, url: DeviceURL) -> dict:
        """The URL's options, validated (DeviceInitError) before anything opens: ports in
        1..65535, ``timeout`` a finite number of seconds up to 60."""
        url.check_options(_OPTIONS)
        if not url.host:
            raise DeviceInitError(f"{url.text}: no server address (natnet://SERVER?...)")
        body = url.option("rigid_body")
        if not body:
            raise DeviceInitError(f"{url.text}: option rigid_body (name or streaming id) is required")
        multicast = url.option("multicast")
        if multicast is not None and multicast.strip().lower() in ("", "none"):
            multicast = None
        return {"rigid_body": body, "up": url.option("up", "y").lower(), "multicast": multicast,
                "command_port": int(url.number("command_port", nn.DEFAULT_COMMAND_PORT, 1, 65535, int, lo_open=False)),
                "data_port": int(url.number("data_port", nn.DEFAULT_DATA_PORT, 1, 65535, int, lo_open=False)),
                "local": url.option("local", "0.0.0.0"), "version": url.option("version"),
                "timeout": url.number("timeout", 2.0, 0.0, 60.0)}

    # ------------------------------------------------------------------ opening

    def _resolve_server(self, server: str) -> str:
        try:
            return socket.gethostbyname(server)
        except (OSError, UnicodeError) as exc:
            raise DeviceInitError(f"{self.url}: cannot resolve the NatNet server {server!r}: {exc}") from None

    def from_server(self, source) -> bool:
        """Whether a datagram from ``source`` (ip, port) comes from the configured server."""
        if source is None:
            return True  # a datagram handed in without its source (parser tests)
        ip, port = source[0], source[1]
        if ip != self._server_ip:
            return False
        si = self.server_info
        return port in (self._server[1], self._data_port) or (si is not None and port == si.data_port)

    def _foreign(self, source) -> None:
        c = self.counters
        c.foreign += 1
        name = f"{source[0]}:{source[1]}"
        if name in c.foreign_sources or len(c.foreign_sources) < 16:
            c.foreign_sources[name] += 1
        c.errors["datagram from a foreign source"] += 1

    def _open_sockets(self, local: str, data_port: int) -> None:
        try:
            self._cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._cmd.bind((local, 0))
            self._cmd.setblocking(False)
            if self.multicast is not None:
                group = socket.inet_aton(self.multicast)
                self._data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                try:  # bound to the group, the socket takes only the group's datagrams
                    self._data.bind((self.multicast, data_port))
                except OSError:
                    self._data.bind(("", data_port))
                iface = socket.inet_aton(local)
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, group + iface)
                self._data.setblocking(False)
        except OSError as exc:
            raise DeviceInitError(f"{self.url}: cannot open the NatNet sockets: {exc}") from None

    def _send(self, packet: bytes, what: str) -> None:
        try:
            self._cmd.sendto(packet, self._server)
        except OSError as exc:
            self.counters.errors[f"send {what}: {exc.__class__.__name__}"] += 1

    def _await(self, request: bytes, reply_id: int, what: str) -> bytes:
        """Send ``request`` every 0.25 s until a ``reply_id`` message comes back; its payload."""
        deadline = time.monotonic() + self._timeout
        next_send = 0.0
        while True:
            now = time.monotonic()
            if now >= deadline:
                raise DeviceInitError(f"{self.url}: no {what} from the NatNet server at "
                                      f"{self._server[0]}:{self._server[1]} within {self._timeout:g} s")
            if now >= next_send:
                self._send(request, what)
                next_send = now + _RESEND
            try:
                readable, _, _ = select.select([self._cmd], [], [], max(0.0, min(next_send, deadline) - now))
            except (OSError, ValueError) as exc:
                raise DeviceInitError(f"{self.url}: waiting for {what}: {exc}") from None
            for datagram, source in self._drain(self._cmd) if readable else ():
                if not self.from_server(source):
                    self._foreign(source)
                    continue
                try:
                    msg_id, payload = nn.split_packet(datagram)
                except PacketError as exc:
                    self._count_drop(exc)
                    continue
                if msg_id == reply_id:
                    return payload
                # frames (unicast) and other messages before the handshake is done are ignored

    def _handshake(self) -> None:
        ask = self._forced or nn.CLIENT_VERSION
        payload = self._await(nn.connect_request(ask), nn.NAT_SERVERINFO, "NAT_SERVERINFO")
        try:
            self.server_info = nn.parse_server_info(payload)
        except PacketError as exc:
            raise DeviceInitError(f"{self.url}: bad NAT_SERVERINFO: {exc}") from None
        try:
            self.version = self._forced or nn.check_version(self.server_info.natnet_version)
        except PacketError as exc:
            raise DeviceInitError(f"{self.url}: server {self.server_info.app_name!r}: {exc}") from None
        payload = self._await(nn.request(nn.NAT_REQUEST_MODELDEF), nn.NAT_MODELDEF, "NAT_MODELDEF")
        try:
            model = nn.parse_model_def(payload, self.version)
        except PacketError as exc:
            raise DeviceInitError(f"{self.url}: bad NAT_MODELDEF: {exc}") from None
        self.rigid_bodies = dict(model.rigid_bodies)
        self._last_modeldef_request = time.monotonic()

    def _resolve(self, rigid_body) -> None:
        want = str(rigid_body).strip()
        by_name = {name: body_id for body_id, name in self.rigid_bodies.items()}
        if want in by_name:
            self.body_id, self.body_name = by_name[want], want
            return
        try:
            body_id = int(want)
        except ValueError:
            body_id = None
        if body_id is not None and body_id in self.rigid_bodies:
            self.body_id, self.body_name = body_id, self.rigid_bodies[body_id]
            return
        known = ", ".join(f"{name!r} (id {i})" for i, name in sorted(self.rigid_bodies.items())) or "none"
        raise DeviceInitError(f"{self.url}: no rigid body {want!r} on the NatNet server; it has: {known}")

    # ------------------------------------------------------------------ the reader thread

    def _drain(self, sock: socket.socket) -> list[tuple[bytes, tuple]]:
        out = []
        while True:
            try:
                out.append(sock.recvfrom(65536))
            except (BlockingIOError, InterruptedError):
                return out
            except OSError as exc:  # e.g. ICMP port unreachable reported on a UDP socket
                self.counters.errors[f"recv: {exc.__class__.__name__}"] += 1
                return out

    def _count_drop(self, exc: Exception) -> None:
        self.counters.dropped += 1
        reason = str(exc).split(":", 1)[0]
        self.counters.errors[reason] += 1

    def handle_datagram(self, datagram: bytes, source=None) -> None:
        """Parse one datagram as the reader thread does; malformed ones are counted, never raised.

        ``source`` is the (ip, port) it came from: one that is not the configured server's
        (see the module docstring) is counted in ``counters.foreign`` and not parsed.
        """
        self.counters.datagrams += 1
        if not self.from_server(source):
            self._foreign(source)
            return
        try:
            msg_id, payload = nn.split_packet(datagram)
            if msg_id == nn.NAT_FRAMEOFDATA:
                frame = nn.parse_frame(payload, self.version)
                self.counters.messages[msg_id] += 1
                self._on_frame(frame)
            elif msg_id == nn.NAT_MODELDEF:
                model = nn.parse_model_def(payload, self.version)
                self.counters.messages[msg_id] += 1
                with self._lock:
                    self.rigid_bodies = dict(model.rigid_bodies)
            elif msg_id == nn.NAT_SERVERINFO:
                info = nn.parse_server_info(payload)
                self.counters.messages[msg_id] += 1
                self.server_info = info
            else:  # responses, message strings, ...: well-formed as far as we read them
                self.counters.messages[msg_id] += 1
        except PacketError as exc:
            self._count_drop(exc)
        except Exception as exc:  # a parser bug must not kill the stream; count it loudly
            self.counters.dropped += 1
            self.counters.errors[f"parser bug: {exc.__class__.__name__}"] += 1

    def _on_frame(self, frame: nn.FrameOfData) -> None:
        t = self._now()
        self.counters.frames += 1
        self.last_server_timestamp = frame.timestamp
        self.last_frame_number = frame.frame_number
        if frame.models_changed and time.monotonic() - self._last_modeldef_request >= _MODELDEF_REFRESH:
            self._last_modeldef_request = time.monotonic()
            self._send(nn.request(nn.NAT_REQUEST_MODELDEF), "NAT_REQUEST_MODELDEF")
        rb = frame.body(self.body_id)
        if rb is None:
            self.counters.missing += 1
            return
        x, y, yaw, ok = planar_pose(rb.position, rb.orientation, self.up)
        if not ok:
            self.counters.errors["non-finite or degenerate pose"] += 1
        sample = PoseSample(t=t, x=x, y=y, yaw=yaw, valid=bool(rb.valid and ok))
        with self._lock:
            self._pending = sample
            self.counters.poses += 1
            if sample.valid:
                self._tracked = True

    def _run(self) -> None:
        socks = [s for s in (self._cmd, self._data) if s is not None]
        while not self._stop.is_set():
            try:
                readable, _, _ = select.select(socks, [], [], _WAKE)
            except (OSError, ValueError):
                if self._stop.is_set():
                    return
                self.counters.errors["select"] += 1
                self._stop.wait(_WAKE)
                continue
            for sock in readable:
                for datagram, source in self._drain(sock):
                    self.handle_datagram(datagram, source)
            if self.multicast is None and time.monotonic() - self._last_keepalive >= self._keepalive_interval:
                self._last_keepalive = time.monotonic()
                self._send(nn.request(nn.NAT_KEEPALIVE), "NAT_KEEPALIVE")
                self.counters.keepalives += 1

    # ------------------------------------------------------------------ the port

    def latest(self) -> PoseSample | None:
        """The newest pose not yet returned, or None; never waits on I/O."""
        with self._lock:
            sample, self._pending = self._pending, None
        return sample

    def info(self) -> dict:
        """What the server said and what the stream has shown so far."""
        si = self.server_info
        with self._lock:
            bodies = dict(self.rigid_bodies)
            tracked = self._tracked
        return {
            "url": self.url,
            "server_app": si.app_name if si else None,
            "server_app_version": ".".join(map(str, si.app_version)) if si else None,
            "server_natnet_version": ".".join(map(str, si.natnet_version)) if si else None,
            "natnet_version": ".".join(map(str, self.version)) if self.version else None,
            "server_multicast": si.multicast if si else None,
            "server_multicast_group": si.multicast_group if si else None,
            "server_data_port": si.data_port if si else None,
            "transport": "multicast" if self.multicast else "unicast",
            "rigid_bodies": bodies,
            "rigid_body": {"id": self.body_id, "name": self.body_name},
            "tracked": tracked,
            "frames": self.counters.frames,
            "dropped": self.counters.dropped,
            "foreign": self.counters.foreign,
            "last_server_timestamp": self.last_server_timestamp,
        }

    def _close_sockets(self) -> None:
        for sock in (self._cmd, self._data):
            if sock is not None:
                try:
                    sock.close()
                except OSError:
                    pass

    def close(self) -> None:
        """Stop the reader thread and close the sockets. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._close_sockets()
