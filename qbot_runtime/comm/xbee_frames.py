"""XBee API frames: build, escape, decode, and a streaming parser that counts what it drops.

Wire format (Digi XBee API, both protocols)
-------------------------------------------
::

    0x7E | length (uint16, big-endian) | frame data (length bytes) | checksum (1 byte)

    frame data = frame type (1 byte) + type-specific fields
    checksum   = 0xFF - (sum(frame data) & 0xFF)    so sum(frame data) + checksum == 0xFF (mod 256)

API mode 1 (``AP=1``) sends the bytes as they are. API mode 2 (``AP=2``, "escaped") replaces
every 0x7E, 0x7D, 0x11 or 0x13 after the start delimiter (length and checksum included) by
``0x7D, byte ^ 0x20``; the length and checksum are those of the unescaped frame data. In mode 2
a raw 0x7E therefore always starts a frame, which is what lets the parser resynchronise after
any damage; in mode 1 a 0x7E may also sit inside the data, so after a bad frame the parser
rescans from the byte after the rejected delimiter.

Frame types handled here (multi-byte fields big-endian):

====  =========================  ===========================================================
type  name                       fields after the type byte
====  =========================  ===========================================================
0x08  AT command                 frame id, AT command (2 ASCII), parameter (optional)
0x09  AT command, queued         as 0x08; applied on AC
0x88  AT command response        frame id, AT command, status, value
0x10  Zigbee transmit request    frame id, dest64 (8), dest16 (2), radius, options, data
0x8B  Zigbee transmit status     frame id, dest16 (2), retries, delivery status, discovery
0x90  Zigbee receive packet      src64 (8), src16 (2), options, data
0x00  802.15.4 TX, 64-bit dest   frame id, dest64 (8), options, data
0x01  802.15.4 TX, 16-bit dest   frame id, dest16 (2), options, data
0x89  802.15.4 TX status         frame id, status
0x80  802.15.4 RX, 64-bit src    src64 (8), RSSI (-dBm), options, data
0x81  802.15.4 RX, 16-bit src    src16 (2), RSSI (-dBm), options, data
====  =========================  ===========================================================

A Zigbee broadcast goes to dest64 ``0x000000000000FFFF`` with dest16 ``0xFFFE``; an 802.15.4
broadcast to dest16 ``0xFFFF`` (or dest64 ``0x000000000000FFFF``). Frame id 0 asks the module
not to send a transmit status.

Nothing in this module does I/O; it is shared by the driver (:mod:`drivers.xbee`), the module
emulator and the fuzz tests.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from qbot_runtime.comm.framing import ResyncParser
from qbot_runtime.errors import PacketError

START = 0x7E
ESCAPE = 0x7D
XON = 0x11
XOFF = 0x13
ESCAPE_XOR = 0x20
_SPECIAL = frozenset((START, ESCAPE, XON, XOFF))

BROADCAST64 = 0x000000000000FFFF
UNKNOWN16 = 0xFFFE  #: Zigbee "address not known" (used as dest16 of a broadcast)
BROADCAST16 = 0xFFFF  #: 802.15.4 16-bit broadcast address

#: Largest frame data the parser accepts. Real modules send far less (about 128 bytes
#: for an RF frame); a longer length field is treated as damage, not waited for.
MAX_FRAME_DATA = 512

# frame types
AT_COMMAND = 0x08
AT_COMMAND_QUEUED = 0x09
AT_RESPONSE = 0x88
ZB_TRANSMIT_REQUEST = 0x10
ZB_TRANSMIT_STATUS = 0x8B
ZB_RECEIVE_PACKET = 0x90
TX64_REQUEST = 0x00
TX16_REQUEST = 0x01
TX_STATUS_802 = 0x89
RX64_PACKET = 0x80
RX16_PACKET = 0x81

# AT response status
AT_OK = 0x00
AT_ERROR = 0x01
AT_INVALID_COMMAND = 0x02
AT_INVALID_PARAMETER = 0x03

# transmit status (delivery status of 0x8B; status of 0x89 uses 0-3 of the same numbers)
TX_SUCCESS = 0x00
TX_NO_ACK = 0x01  #: 802.15.4: no ACK received
TX_CCA_FAILURE = 0x02  #: 802.15.4: clear-channel assessment failed (channel busy)
TX_PURGED = 0x03
TX_NETWORK_ACK_FAILURE = 0x21
TX_NOT_JOINED = 0x22
TX_RESOURCE_ERROR = 0x32  #: Zigbee: lack of free buffers, timers, etc.
TX_PAYLOAD_TOO_LARGE = 0x74


class FrameError(PacketError):
    """Frame data too short or otherwise malformed for its frame type."""


# --------------------------------------------------------------------------- framing

def checksum(frame_data: bytes) -> int:
    """The API checksum of ``frame_data``: ``0xFF - (sum & 0xFF)``."""
    return 0xFF - (sum(frame_data) & 0xFF)


def escape(raw: bytes) -> bytes:
    """Escape the bytes that follow a start delimiter (API mode 2)."""
    out = bytearray()
    for b in raw:
        if b in _SPECIAL:
            out.append(ESCAPE)
            out.append(b ^ ESCAPE_XOR)
        else:
            out.append(b)
    return bytes(out)


def unescape(data: bytes) -> bytes:
    """Undo :func:`escape`; a trailing lone escape byte is a FrameError."""
    out = bytearray()
    it = iter(data)
    for b in it:
        if b == ESCAPE:
            nxt = next(it, None)
            if nxt is None:
                raise FrameError("escaped data ends with a lone 0x7D")
            out.append(nxt ^ ESCAPE_XOR)
        else:
            out.append(b)
    return bytes(out)


def build_frame(frame_data: bytes, api_mode: int = 2) -> bytes:
    """Wrap ``frame_data`` in delimiter, length and checksum; escape it in API mode 2.

    Parameters
    ----------
    frame_data : bytes
        Frame type byte followed by its fields (1..65535 bytes).
    api_mode : {1, 2}
        ``AP`` setting of the module.

    Returns
    -------
    bytes
        The frame as it goes on the serial line.
    """
    if api_mode not in (1, 2):
        raise ValueError(f"api_mode must be 1 or 2, not {api_mode!r}")
    n = len(frame_data)
    if not 0 < n <= 0xFFFF:
        raise FrameError(f"frame data of {n} bytes cannot be framed (1..65535)")
    body = bytes((n >> 8, n & 0xFF)) + bytes(frame_data) + bytes((checksum(frame_data),))
    return bytes((START,)) + (escape(body) if api_mode == 2 else body)


# --------------------------------------------------------------------------- frame data builders

def _cmd(command: str | bytes) -> bytes:
    c = command.encode("ascii") if isinstance(command, str) else bytes(command)
    if len(c) != 2:
        raise ValueError(f"an AT command has two characters, not {command!r}")
    return c


def at_command(frame_id: int, command: str | bytes, parameter: bytes = b"", queued: bool = False) -> bytes:
    """Frame data of an AT command (0x08) or queued AT command (0x09)."""
    t = AT_COMMAND_QUEUED if queued else AT_COMMAND
    return bytes((t, frame_id & 0xFF)) + _cmd(command) + bytes(parameter)


def at_response(frame_id: int, command: str | bytes, status: int, value: bytes = b"") -> bytes:
    """Frame data of an AT command response (0x88)."""
    return bytes((AT_RESPONSE, frame_id & 0xFF)) + _cmd(command) + bytes((status & 0xFF,)) + bytes(value)


def zigbee_transmit_request(frame_id: int, data: bytes, dest64: int = BROADCAST64, dest16: int = UNKNOWN16,
                            radius: int = 0, options: int = 0) -> bytes:
    """Frame data of a Zigbee transmit request (0x10); a broadcast by default."""
    return (bytes((ZB_TRANSMIT_REQUEST, frame_id & 0xFF)) + dest64.to_bytes(8, "big") + dest16.to_bytes(2, "big")
            + bytes((radius & 0xFF, options & 0xFF)) + bytes(data))


def zigbee_transmit_status(frame_id: int, delivery_status: int, dest16: int = 0xFFFD, retries: int = 0,
                           discovery_status: int = 0) -> bytes:
    """Frame data of a Zigbee transmit status (0x8B)."""
    return (bytes((ZB_TRANSMIT_STATUS, frame_id & 0xFF)) + dest16.to_bytes(2, "big")
            + bytes((retries & 0xFF, delivery_status & 0xFF, discovery_status & 0xFF)))


def zigbee_receive_packet(src64: int, src16: int, data: bytes, options: int = 0x02) -> bytes:
    """Frame data of a Zigbee receive packet (0x90); options 0x02 = broadcast."""
    return (bytes((ZB_RECEIVE_PACKET,)) + src64.to_bytes(8, "big") + src16.to_bytes(2, "big")
            + bytes((options & 0xFF,)) + bytes(data))


def tx64_request(frame_id: int, data: bytes, dest64: int = BROADCAST64, options: int = 0) -> bytes:
    """Frame data of an 802.15.4 transmit request with a 64-bit destination (0x00)."""
    return bytes((TX64_REQUEST, frame_id & 0xFF)) + dest64.to_bytes(8, "big") + bytes((options & 0xFF,)) + bytes(data)


def tx16_request(frame_id: int, data: bytes, dest16: int = BROADCAST16, options: int = 0) -> bytes:
    """Frame data of an 802.15.4 transmit request with a 16-bit destination (0x01)."""
    return bytes((TX16_REQUEST, frame_id & 0xFF)) + dest16.to_bytes(2, "big") + bytes((options & 0xFF,)) + bytes(data)


def tx_status_802(frame_id: int, status: int) -> bytes:
    """Frame data of an 802.15.4 transmit status (0x89)."""
    return bytes((TX_STATUS_802, frame_id & 0xFF, status & 0xFF))


def rx64_packet(src64: int, rssi: int, data: bytes, options: int = 0x02) -> bytes:
    """Frame data of an 802.15.4 receive packet, 64-bit source (0x80); rssi in -dBm."""
    return bytes((RX64_PACKET,)) + src64.to_bytes(8, "big") + bytes((rssi & 0xFF, options & 0xFF)) + bytes(data)


def rx16_packet(src16: int, rssi: int, data: bytes, options: int = 0x02) -> bytes:
    """Frame data of an 802.15.4 receive packet, 16-bit source (0x81); rssi in -dBm."""
    return bytes((RX16_PACKET,)) + src16.to_bytes(2, "big") + bytes((rssi & 0xFF, options & 0xFF)) + bytes(data)


# --------------------------------------------------------------------------- decoded frames

@dataclass(frozen=True)
class ATCommand:
    """0x08 / 0x09."""

    frame_id: int
    command: str
    parameter: bytes
    queued: bool


@dataclass(frozen=True)
class ATResponse:
    """0x88."""

    frame_id: int
    command: str
    status: int
    value: bytes


@dataclass(frozen=True)
class TransmitRequest:
    """0x10, 0x00 or 0x01. Absent address fields are None."""

    frame_type: int
    frame_id: int
    dest64: int | None
    dest16: int | None
    options: int
    data: bytes
    radius: int = 0

    @property
    def is_broadcast(self) -> bool:
        if self.frame_type == TX16_REQUEST:
            return self.dest16 == BROADCAST16
        return self.dest64 == BROADCAST64


@dataclass(frozen=True)
class TransmitStatus:
    """0x8B (Zigbee) or 0x89 (802.15.4); ``status`` is the delivery status."""

    frame_type: int
    frame_id: int
    status: int
    dest16: int | None = None
    retries: int = 0
    discovery: int = 0


@dataclass(frozen=True)
class ReceivePacket:
    """0x90, 0x80 or 0x81. ``rssi`` is in dBm (negative) for 802.15.4, None for Zigbee."""

    frame_type: int
    src64: int | None
    src16: int | None
    options: int
    data: bytes
    rssi: float | None = None


@dataclass(frozen=True)
class UnknownFrame:
    """A well-formed frame of a type this module does not decode."""

    frame_type: int
    body: bytes


def _need(fd: bytes, n: int, what: str) -> None:
    if len(fd) < n:
        raise FrameError(f"{what} frame (type 0x{fd[0]:02X}) needs at least {n} bytes, got {len(fd)}")


def _ascii2(b: bytes) -> str:
    return b.decode("latin-1")


def decode(frame_data: bytes):
    """Decode the frame data of one checked frame into a dataclass.

    Returns
    -------
    ATCommand | ATResponse | TransmitRequest | TransmitStatus | ReceivePacket | UnknownFrame

    Raises
    ------
    FrameError
        If the frame data is empty or too short for its type.
    """
    fd = bytes(frame_data)
    if not fd:
        raise FrameError("empty frame data")
    t = fd[0]
    if t in (AT_COMMAND, AT_COMMAND_QUEUED):
        _need(fd, 4, "AT command")
        return ATCommand(fd[1], _ascii2(fd[2:4]), fd[4:], t == AT_COMMAND_QUEUED)
    if t == AT_RESPONSE:
        _need(fd, 5, "AT response")
        return ATResponse(fd[1], _ascii2(fd[2:4]), fd[4], fd[5:])
    if t == ZB_TRANSMIT_REQUEST:
        _need(fd, 14, "transmit request")
        return TransmitRequest(t, fd[1], int.from_bytes(fd[2:10], "big"), int.from_bytes(fd[10:12], "big"),
                               fd[13], fd[14:], radius=fd[12])
    if t == TX64_REQUEST:
        _need(fd, 11, "TX64 request")
        return TransmitRequest(t, fd[1], int.from_bytes(fd[2:10], "big"), None, fd[10], fd[11:])
    if t == TX16_REQUEST:
        _need(fd, 5, "TX16 request")
        return TransmitRequest(t, fd[1], None, int.from_bytes(fd[2:4], "big"), fd[4], fd[5:])
    if t == ZB_TRANSMIT_STATUS:
        _need(fd, 7, "transmit status")
        return TransmitStatus(t, fd[1], fd[5], dest16=int.from_bytes(fd[2:4], "big"), retries=fd[4],
                              discovery=fd[6])
    if t == TX_STATUS_802:
        _need(fd, 3, "TX status")
        return TransmitStatus(t, fd[1], fd[2])
    if t == ZB_RECEIVE_PACKET:
        _need(fd, 12, "receive packet")
        return ReceivePacket(t, int.from_bytes(fd[1:9], "big"), int.from_bytes(fd[9:11], "big"), fd[11], fd[12:])
    if t == RX64_PACKET:
        _need(fd, 11, "RX64 packet")
        return ReceivePacket(t, int.from_bytes(fd[1:9], "big"), None, fd[10], fd[11:], rssi=-float(fd[9]))
    if t == RX16_PACKET:
        _need(fd, 5, "RX16 packet")
        return ReceivePacket(t, None, int.from_bytes(fd[1:3], "big"), fd[4], fd[5:], rssi=-float(fd[3]))
    return UnknownFrame(t, fd[1:])


# --------------------------------------------------------------------------- streaming parser

@dataclass
class ParserCounters:
    """What a :class:`FrameParser` delivered and what it threw away."""

    frames: int = 0  #: good frames delivered
    bad_checksum: int = 0  #: complete frames whose checksum did not match
    bad_length: int = 0  #: length field 0 or above the parser's maximum
    truncated: int = 0  #: API mode 2: a new delimiter arrived before the frame was complete
    junk_bytes: int = 0  #: bytes outside any frame (searching for a delimiter)

    @property
    def errors(self) -> int:
        """Number of damaged frames seen (junk bytes not included)."""
        return self.bad_checksum + self.bad_length + self.truncated

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class _PlainFrames(ResyncParser):
    """API mode 1 frames: ``0x7E``, a big-endian length, the frame data, the checksum; counted
    into a :class:`ParserCounters` (skipped bytes as ``junk_bytes``)."""

    HEADER = bytes([START])
    head_bytes = 3

    def __init__(self, counters: ParserCounters, max_length: int):
        super().__init__()
        self.counters, self.max_length = counters, max_length

    def _count(self, counter: str, n: int = 1) -> None:
        name = "junk_bytes" if counter == "skipped_bytes" else counter
        setattr(self.counters, name, getattr(self.counters, name) + n)

    def _frame_length(self, buf, i):
        length = (buf[i + 1] << 8) | buf[i + 2]
        return None if length == 0 or length > self.max_length else 3 + length + 1

    def _check(self, frame: bytes):
        body = frame[3:-1]
        if (sum(body) + frame[-1]) & 0xFF != 0xFF:
            return "bad_checksum"
        return body


class FrameParser:
    """Cut a byte stream into checked frame data, never raising on bad input.

    Bytes are accumulated across :meth:`feed` calls and only complete frames are returned,
    however the stream is split into reads.

    Parameters
    ----------
    api_mode : {1, 2}
        ``AP`` of the module whose output is parsed.
    max_length : int
        Largest frame-data length accepted; a larger length field counts as ``bad_length``.
    """

    def __init__(self, api_mode: int = 2, max_length: int = MAX_FRAME_DATA):
        if api_mode not in (1, 2):
            raise ValueError(f"api_mode must be 1 or 2, not {api_mode!r}")
        self.api_mode = api_mode
        self.max_length = int(max_length)
        self.counters = ParserCounters()
        self._plain = _PlainFrames(self.counters, self.max_length)  # mode 1
        self._frame = bytearray()  # mode 2: unescaped bytes after the delimiter
        self._in_frame = False
        self._escaped = False

    def reset(self) -> None:
        """Forget any partial frame (counters are kept)."""
        self._plain.reset()
        self._frame.clear()
        self._in_frame = self._escaped = False

    def feed(self, data: bytes) -> list[bytes]:
        """Add ``data`` to the stream; return the frame data of every frame it completed."""
        if not data:
            return []
        return self._feed_escaped(data) if self.api_mode == 2 else self._feed_plain(data)

    # API mode 1: the shared resynchronising search (qbot_runtime.comm.framing); after a bad
    # frame it resumes at the byte after its delimiter.
    def _feed_plain(self, data: bytes) -> list[bytes]:
        return self._plain.feed(data)

    # API mode 2: byte state machine; a raw 0x7E always starts a new frame.
    def _feed_escaped(self, data: bytes) -> list[bytes]:
        c, out, frame = self.counters, [], self._frame
        for b in data:
            if b == START:
                if self._in_frame:
                    c.truncated += 1
                self._in_frame, self._escaped = True, False
                frame.clear()
                continue
            if not self._in_frame:
                c.junk_bytes += 1
                continue
            if self._escaped:
                b ^= ESCAPE_XOR
                self._escaped = False
            elif b == ESCAPE:
                self._escaped = True
                continue
            frame.append(b)
            n = len(frame)
            if n < 2:
                continue
            length = (frame[0] << 8) | frame[1]
            if n == 2:
                if length == 0 or length > self.max_length:
                    c.bad_length += 1
                    self._in_frame = False
                continue
            if n == length + 3:
                self._in_frame = False
                if sum(frame[2:]) & 0xFF == 0xFF:  # data + checksum
                    out.append(bytes(frame[2:-1]))
                    c.frames += 1
                else:
                    c.bad_checksum += 1
        return out
