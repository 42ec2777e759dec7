"""Signed MAVLink 2 state packets: the radio codec of real robots (docs/design.md section 5).

:class:`MavlinkCodec` turns a :class:`~qbot_runtime.comm.packets.StateMessage` into one
MAVLink 2 frame of the project dialect ``dialects/qbot.xml`` and back; it is the codec
:class:`~qbot_runtime.runtime.node.RobotNode` uses, in the simulator and on robots alike.

Wire format
-----------
One frame per radio datagram, little-endian::

    offset size  field
    0      1     magic 0xFD (MAVLink 2)
    1      1     payload length n: 25, less when trailing zero bytes are cut (24 when
                 events = 0 mod 256); a longer payload (extension fields of a newer dialect)
                 is read and its extra bytes ignored, as MAVLink 2 asks
    2      1     incompat flags: 0x01 = signed (no other bit is accepted)
    3      1     compat flags (0)
    4      1     sequence number, mod 256  -> StateMessage.seq
    5      1     system id                -> StateMessage.sender
    6      1     component id (1 by default)
    7      3     message id 42100 (QBOT_STATE), 24 bit
    10     n     payload, MAVLink 2 field order (sorted by type size):
                   uint32 time_boot_ms   sender time, ms, mod 2^32
                   float  x, y           hand position x_i, m
                   float  px, py         source estimate, m
                   int16  vx, vy         hand velocity v_i, mm/s (rounded; |v| < 32.768 m/s)
                   uint8  events         event counter, mod 256
    10+n   2     CRC-16/MCRF4XX (X.25) of bytes 1 .. 9+n and the CRC_EXTRA byte of QBOT_STATE
    12+n   13    signature (only when flag 0x01): link id (1), timestamp (6, 10 us units since
                 2015-01-01 00:00 UTC), first 6 bytes of SHA-256(key + bytes 0 .. 18+n)

A full payload is 27 bytes (25 of the first layout, then the extension field ``spread``, uint16
mm, which is outside the CRC extra so frames of the first layout decode, with the spread
unknown): 39 bytes on the wire unsigned, 52 signed, inside the 84-byte payload of one
unfragmented Zigbee broadcast. MAVLink 2 cuts trailing zero bytes, so a frame without a
spread is the first layout's 37 / 50 bytes.

Generated code
--------------
The Python of the dialect is produced by pymavlink's ``mavgen`` the first time a codec is
made, into a cache directory keyed by the SHA-256 of the XML and the pymavlink version:
``$QBOT_RUNTIME_CACHE_DIR``, else ``$XDG_CACHE_HOME/qbot-runtime``, else
``~/.cache/qbot-runtime``. It is written to a temporary directory and renamed into place, so
several processes may start at once; if the cache cannot be written the code is generated
into a private temporary directory instead. Generation takes well under a second. Beside the
generated ``qbot.py`` its compiled code is kept (``qbot.<interpreter tag>.code``: this
interpreter's magic number and the source's SHA-256, then the marshalled code), written
whether or not Python writes ``.pyc`` files (``PYTHONDONTWRITEBYTECODE``), so a process does
not compile the 60 kB module again (about 10 ms, on every ``qbot estop`` otherwise); a file
that does not match is ignored and written afresh.

Checks on receive, in this order
--------------------------------
The cheap ones first, so that a flood of junk or forgeries costs a header check or one
SHA-256 (in C) per frame; a valid signature also covers the CRC bytes, so the CRC is only
computed for frames that are genuine or unsigned.

1. framing, flags, length and message id -> :class:`MalformedPacket`; a system id outside
   ``team`` -> :class:`UnknownSender`;
2. unsigned frame while a key is set (and ``allow_unsigned`` is false), and any station message
   without a signature and a key to check it (``allow_unsigned`` never covers commands) ->
   :class:`UnsignedPacket`; signature (SHA-256 with the key, constant-time compare) ->
   :class:`BadSignature`;
3. CRC -> :class:`MalformedPacket`;
4. the receiver's own system id -> :class:`OwnIdPacket` (and a conflict record);
5. with ``max_age_s``: a timestamp more than ``max_age_s`` behind or ahead of the receiver's
   clock -> :class:`StalePacket`;
6. timestamp not newer than the last one *accepted* on the stream (system id, component id,
   link id); or a new stream that starts before this receiver did (:attr:`MavlinkCodec.start`)
   or more than ``new_stream_window_s`` behind the local timestamp -> :class:`ReplayedPacket`;
7. a robot id that another link-layer source (``RadioMeta.source``) sent within the last
   ``rebind_after_s`` -> :class:`ConflictingSender` (and a conflict record); not for the
   station's id, whose key is its identity (``qbot estop`` speaks for it from another radio);
8. non-finite numbers -> :class:`MalformedPacket`.

Only a frame that passes all of them updates the stream's timestamp and the id's source.
pymavlink's own ``check_signature`` stores the timestamp *before* it compares the signature,
so one forged frame with a far-future timestamp would make it refuse the real sender until
that time; this module checks the signature itself (hashlib) first for that reason. For the
same reason the conflict check comes before the stream moves: a second sender with the same
id and a clock running ahead cannot lock the first one out. Without a key, signatures are
neither made nor checked (and no timestamp is trusted: rules 5 and 6 need a key).

Freshness: what the team relies on
----------------------------------
MAVLink signing timestamps are wall-clock time (10 us units since 2015), so the rule is
*synchronised clocks with a tolerance*: the robots' clocks agree to within ``max_age_s``
(``security.max_age`` of the robot file, 1 s; NTP or chrony on the lab network keeps them
within milliseconds), and

- a frame older than ``max_age_s`` by the receiver's clock, or as far in its future, is
  dropped: a capture replayed later than that is refused whoever receives it;
- a new stream whose first timestamp is before the receiver started is dropped: a capture
  replayed to a robot that started after it was recorded is refused at once;
- on a known stream every timestamp must be newer than the last accepted one.

What is left: a frame recorded after the receiver started, that the receiver never heard
(out of range, lost), replayed within ``max_age_s`` of its recording, once. The rule costs
no byte on the air: the 50-byte signed frame already carries the timestamp (a join
handshake or a session nonce would add bytes to every frame and a protocol to the team).
With ``max_age_s`` set, outgoing timestamps follow the local clock only (MAVLink would also
follow the newest timestamp heard, which would carry one robot's clock error to the others).

Identity
--------
A robot id belongs to the first link-layer source it was accepted from (an XBee 64-bit
address, a UDP ``ip:port``). While that source keeps sending, the same id from another
source is a conflict: dropped, counted in ``counters.conflict`` and recorded in
:attr:`MavlinkCodec.conflicts` (an :class:`IdConflict` per id: sources and frame counts, first
and last seen); :meth:`MavlinkCodec.active_conflicts` lists the ids with a recent one. A
correctly signed frame bearing the receiver's own id is always a conflict (another robot
configured with the same id, or this robot's frames sent back to it). After
``rebind_after_s`` of silence from its source an id moves to the new one (a robot restarted
on another port; counted in ``rebinds``).

The codec is not thread-safe; one codec belongs to one control loop.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import hmac
import importlib.util
import io
import marshal
import math
import os
import shutil
import struct
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Callable, Iterable

from qbot_runtime.errors import ConfigError, PacketError
from qbot_runtime.comm.packets import StateMessage
from qbot_runtime.comm import station_messages as sm

DIALECT_XML = Path(__file__).resolve().parent / "dialects" / "qbot.xml"
CACHE_ENV = "QBOT_RUNTIME_CACHE_DIR"
MSG_ID = 42100
KEY_SIZE = 32

#: Unix time of 2015-01-01 00:00:00 UTC, the epoch of MAVLink signing timestamps
SIGNING_EPOCH = 1420070400
_STX = 0xFD
_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sysid, compid, id lo16, id hi8
_HEADER_LEN = _HEADER.size  # 10
_CRC_LEN = 2
_SIG_LEN = 13
_IFLAG_SIGNED = 0x01
_MAX_SOURCES = 8  # sources kept per conflict record; more are counted together
_INT16 = (-32768, 32767)


# -- errors ------------------------------------------------------------------------------------
class MalformedPacket(PacketError):
    """Not a well-formed QBOT_STATE frame: bad framing, flags, length, id, CRC or numbers."""

    reason = "malformed"


class UnsignedPacket(PacketError):
    """An unsigned frame reached a codec that has a key and does not allow unsigned frames."""

    reason = "unsigned"


class BadSignature(PacketError):
    """The signature does not match the key (forged, wrong key or corrupted in flight)."""

    reason = "bad_signature"


class ReplayedPacket(PacketError):
    """A correctly signed frame whose timestamp is not newer than its stream's last one, or
    a new stream that starts before this receiver did."""

    reason = "replayed"


class _FromSender(PacketError):
    """A frame refused for who sent it or when; says which robot id and link-layer source."""

    def __init__(self, message: str = "", sender: int | None = None, source: str = ""):
        super().__init__(message)
        self.sender, self.source = sender, source


class StalePacket(_FromSender):
    """A correctly signed frame whose timestamp is more than ``max_age`` behind (or ahead of)
    the receiver's clock: a late replay, or clocks that disagree (``age`` in s, > 0 = old)."""

    reason = "stale"

    def __init__(self, message: str = "", sender: int | None = None, source: str = "", age: float = 0.0):
        super().__init__(message, sender, source)
        self.age = age


class WrongSender(_FromSender):
    """A message its sender may not send: a station message from a robot id, a robot's from
    the station's id (see :mod:`qbot_runtime.comm.station_messages`)."""

    reason = "wrong_sender"


class UnknownSender(_FromSender):
    """A frame from a system id that is not in the team (checked before the signature)."""

    reason = "unknown_sender"


class OwnIdPacket(_FromSender):
    """A frame bearing the receiver's own system id, correctly signed (with a key): another
    robot with the same id, or this robot's own frames sent back to it. Recorded as a conflict."""

    reason = "own_id"


class ConflictingSender(_FromSender):
    """A correctly signed, fresh frame of a robot id that another link-layer source is using:
    two senders with one id. The first source keeps the id; this one is dropped."""

    reason = "conflict"


@dataclass
class CodecCounters:
    """What a :class:`MavlinkCodec` did: frames made, accepted, and dropped per reason."""

    encoded: int = 0
    accepted: int = 0
    unsigned_accepted: int = 0  #: unsigned frames let through by ``allow_unsigned``
    malformed: int = 0
    unknown_sender: int = 0
    unsigned: int = 0
    bad_signature: int = 0
    own_id: int = 0
    stale: int = 0
    replayed: int = 0
    conflict: int = 0
    wrong_sender: int = 0
    rebinds: int = 0  #: a robot id moved to another source after its first one fell silent (not a drop)

    @property
    def dropped(self) -> int:
        return (self.malformed + self.unknown_sender + self.unsigned + self.bad_signature + self.own_id
                + self.stale + self.replayed + self.conflict + self.wrong_sender)

    def as_dict(self) -> dict:
        return {**asdict(self), "dropped": self.dropped}


@dataclass
class IdConflict:
    """Two link-layer sources heard with one robot id (or anyone heard with the receiver's own).

    Times are the codec's clock (wall seconds since the Unix epoch).
    """

    sender: int  #: the robot id
    first_seen: float
    last_seen: float
    bound: str  #: the source whose frames are accepted for this id ("" for the receiver's own id)
    sources: dict = field(default_factory=dict)  #: source -> correctly signed frames heard since the conflict began
    dropped: int = 0  #: frames refused because of the conflict

    def as_dict(self) -> dict:
        return {**asdict(self), "sources": dict(self.sources)}


def signing_time(frame: bytes) -> float | None:
    """The signing timestamp of a signed MAVLink 2 frame as Unix seconds; None when the frame
    is not a signed MAVLink 2 frame (nothing is verified: read it after :meth:`decode`)."""
    if len(frame) < _HEADER_LEN + _CRC_LEN + _SIG_LEN or frame[0] != _STX or not frame[2] & _IFLAG_SIGNED:
        return None
    return SIGNING_EPOCH + int.from_bytes(frame[-12:-6], "little") / 1e5


# -- key file ----------------------------------------------------------------------------------
def load_key(path) -> bytes:
    """Read a 32-byte MAVLink signing key.

    The file holds either the 32 raw key bytes, or 64 hexadecimal characters (upper or
    lower case; surrounding whitespace such as a final newline is ignored). MAVLink tools
    usually derive the key as SHA-256 of a passphrase; write its digest or hex digest.

    Raises
    ------
    ConfigError
        The file cannot be read, or is of another size (the message names the file and
        the size found), or 64 characters that are not hex.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read the signing key: {exc.strerror or exc}", source=str(path)) from None
    if len(data) == KEY_SIZE:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_SIZE:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            raise ConfigError("signing key of 64 characters is not hexadecimal", source=str(path)) from None
    raise ConfigError(f"signing key must be {KEY_SIZE} raw bytes or {2 * KEY_SIZE} hex characters, "
                      f"the file has {len(data)} bytes", source=str(path))


# -- generated dialect -------------------------------------------------------------------------
def default_cache_dir() -> Path:
    """Where generated dialect code is kept (see the module docstring)."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "qbot-runtime"


def _mavgen(xml: Path, out_dir: Path) -> Path:
    """Run pymavlink's mavgen on ``xml``; returns the generated ``.py`` in ``out_dir``."""
    from pymavlink.generator import mavgen

    target = out_dir / xml.stem
    opts = mavgen.Opts(str(target), wire_protocol="2.0", language="Python3", validate=True)
    chatter = io.StringIO()
    try:
        with contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter):
            ok = mavgen.mavgen(opts, [str(xml)])
    except SystemExit:  # mavgen calls exit(1) when validation fails
        ok = False
    py = target.with_suffix(".py")
    if not ok or not py.is_file():
        raise ConfigError(f"mavgen failed: {chatter.getvalue().strip()[-400:]}", source=str(xml))
    return py


def _exec_module(py: Path, name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, py)
    module = importlib.util.module_from_spec(spec)
    exec(_compiled(py), module.__dict__)  # what the loader's exec_module does, from our own compiled copy
    if MSG_ID not in getattr(module, "mavlink_map", {}):
        raise ImportError(f"{py.name} has no message {MSG_ID}")
    return module


_CODE_DIGEST = 16  #: bytes of each SHA-256 in a compiled-code file's header


def _code_path(py: Path) -> Path:
    return py.with_name(f"{py.stem}.{sys.implementation.cache_tag or 'python'}.code")


def _compiled(py: Path):
    """The code object of the generated ``py``: from its compiled copy beside it when that copy
    is of this source and this interpreter, else compiled (and the copy written, if it can be)."""
    source = py.read_bytes()
    want = hashlib.sha256(importlib.util.MAGIC_NUMBER + source).digest()[:_CODE_DIGEST]
    path = _code_path(py)
    try:
        data = path.read_bytes()
    except OSError:
        data = b""
    head, check, body = data[:_CODE_DIGEST], data[_CODE_DIGEST:2 * _CODE_DIGEST], data[2 * _CODE_DIGEST:]
    if head == want and hashlib.sha256(body).digest()[:_CODE_DIGEST] == check:
        try:
            return marshal.loads(body)
        except (EOFError, ValueError, TypeError):
            pass
    code = compile(source, str(py), "exec", dont_inherit=True)
    body = marshal.dumps(code)
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        with os.fdopen(fd, "wb") as fh:
            fh.write(want + hashlib.sha256(body).digest()[:_CODE_DIGEST] + body)
        os.replace(tmp, path)  # whole or not at all: another process reads the old copy or this one
    except OSError:  # a cache we may not write: compiled again next time
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
    return code


def load_dialect(xml=DIALECT_XML, cache_dir=None) -> ModuleType:
    """The pymavlink module generated from the dialect ``xml`` (generated on first use).

    Parameters
    ----------
    xml : path-like
        The dialect; the project's ``qbot.xml`` by default.
    cache_dir : path-like, optional
        Cache root; :func:`default_cache_dir` when omitted.

    Returns
    -------
    module
        The generated module (``MAVLink``, ``MAVLink_qbot_state_message``, ``mavlink_map``...).
    """
    xml = Path(xml).resolve()
    try:
        digest = hashlib.sha256(xml.read_bytes()).hexdigest()
    except OSError as exc:
        raise ConfigError(f"cannot read the MAVLink dialect: {exc.strerror or exc}", source=str(xml)) from None
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    return _load_cached(str(xml), digest, str(root))


def _pymavlink_version() -> str:
    """pymavlink's version, part of the cache key: from the ``Version`` line of the dist-info
    installed beside the package, read without importing pymavlink or :mod:`importlib.metadata`
    (whose import and scan of every installed package cost tens of milliseconds of a codec's
    start-up, ``qbot estop``'s included); :mod:`importlib.metadata` when pymavlink is installed
    some other way."""
    found = _dist_info_version("pymavlink")
    if found is not None:
        return found
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("pymavlink")
    except PackageNotFoundError:
        return "unknown"


def _dist_info_version(package: str) -> str | None:
    """The version in the one ``<package>-<version>.dist-info/METADATA`` beside the installed
    package ``package`` (found, not imported); None when there is not exactly one to read."""
    try:
        spec = importlib.util.find_spec(package)
    except (ImportError, ValueError):
        return None
    locations = list(getattr(spec, "submodule_search_locations", None) or ())
    if spec is None or len(locations) != 1:
        return None
    site = os.path.dirname(locations[0])
    prefix = package.lower() + "-"
    try:
        infos = [n for n in os.listdir(site) if n.lower().startswith(prefix) and n.endswith(".dist-info")]
    except OSError:
        return None
    if len(infos) != 1:
        return None
    try:
        with open(os.path.join(site, infos[0], "METADATA"), encoding="utf-8") as fh:
            for line in fh:
                if not line.strip():
                    break  # the end of the headers
                name, colon, value = line.partition(":")
                if colon and name.strip().lower() == "version":
                    return value.strip() or None
    except (OSError, UnicodeDecodeError):
        return None
    return None


@functools.lru_cache(maxsize=8)
def _load_cached(xml: str, digest: str, root: str) -> ModuleType:
    # memo per (file, content, cache): every codec of a process shares one generated module
    key = hashlib.sha256(f"{digest}:{_pymavlink_version()}:2.0".encode()).hexdigest()[:20]
    stem = Path(xml).stem
    name = f"qbot_runtime._mavgen_{stem}_{key}"
    final = Path(root) / f"mavgen-{stem}-{key}"
    py = final / f"{stem}.py"
    if py.is_file():
        try:
            return _exec_module(py, name)
        except Exception:  # noqa: BLE001 - a damaged cache entry: move it aside, generate afresh
            aside = final.with_name(f".broken-{final.name}-{os.getpid()}")
            with contextlib.suppress(OSError):
                os.rename(final, aside)
            shutil.rmtree(aside, ignore_errors=True)
    try:
        Path(root).mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{stem}-", dir=root))
    except OSError:
        tmp = None
    if tmp is not None:
        try:
            _mavgen(Path(xml), tmp)
            try:
                os.rename(tmp, final)  # atomic; fails if another process got there first
            except OSError:
                pass
            if py.is_file():
                try:
                    return _exec_module(py, name)
                except Exception:  # noqa: BLE001
                    pass
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    # no usable cache: generate privately and load from there
    with tempfile.TemporaryDirectory(prefix="qbot-mavgen-") as private:
        return _exec_module(_mavgen(Path(xml), Path(private)), name)


# -- the codec ---------------------------------------------------------------------------------
def encode_spread(spread) -> int:
    """QBOT_STATE.spread: the cloud's spread in mm, 1..65535 (saturated), 0 when not known."""
    if spread is None or not math.isfinite(spread):
        return 0
    return int(min(65535.0, max(1.0, round(float(spread) * 1000.0))))


class MavlinkCodec:
    """Encode/decode :class:`StateMessage` as (signed) MAVLink 2 ``QBOT_STATE`` frames.

    Parameters
    ----------
    system_id : int
        This robot's MAVLink system id, 1..254; it must equal ``StateMessage.sender`` of
        every message encoded.
    key : bytes, optional
        32-byte signing key (see :func:`load_key`). None: frames are sent unsigned and
        signatures of received frames are not checked.
    link_id : int
        Link id written into outgoing signatures, 0..255.
    allow_unsigned : bool
        With a key: accept unsigned frames too (counted in ``unsigned_accepted``).
    clock : callable
        Wall-clock seconds since the Unix epoch, for signing timestamps (``time.time``).
    component_id : int
        MAVLink component id of outgoing frames, 1..255.
    new_stream_window_s : float or None
        A stream not seen before is accepted only if its timestamp is at most this far
        behind the local timestamp (MAVLink's rule; 60 s) and not before :attr:`start`.
        None: any first timestamp (tools that read old captures).
    max_age_s : float or None
        The freshness rule of a team with synchronised clocks (``security.max_age``): a
        signed frame whose timestamp is more than this many seconds behind or ahead of this
        codec's clock is dropped as :class:`StalePacket`, and outgoing timestamps follow the
        clock alone (not the newest timestamp heard). None (the default): no such rule.
    team : iterable of int, optional
        The robot ids of the team; frames of other system ids are dropped before their
        signature is computed (:class:`UnknownSender`). None: any id.
    start : float, optional
        Wall-clock time this receiver started (the clock's reading at construction by
        default); with ``new_stream_window_s`` set, a new stream must not start before it.
    rebind_after_s : float
        A robot id heard from a second link-layer source is a conflict while its first
        source was heard within this many seconds (1 s); after that the id moves to the new
        source (a sender that restarted on another port, counted in ``rebinds``).
    dialect : module, optional
        A module from :func:`load_dialect`; loaded (and generated if needed) when omitted.
    station_id : int, optional
        The station's system id: frames from it are accepted (it joins ``team``) but only
        its messages, QBOT_STATION_HEARTBEAT and QBOT_COMMAND; a robot's id may send only
        the robots' (:class:`WrongSender` otherwise). None: no station messages at all.
    sender_keys : dict of int to bytes, optional
        The key that verifies a given system id's frames instead of ``key`` (the robots verify
        the station's frames with the station key; see docs/design.md section 10). Frames
        are always signed with ``key``.

    Attributes
    ----------
    counters : CodecCounters
    conflicts : dict of int to IdConflict
        Robot ids heard from two sources, and the receiver's own id heard from anyone.
    """

    def __init__(self, system_id: int, key: bytes | None = None, link_id: int = 0,
                 allow_unsigned: bool = False, clock: Callable[[], float] = time.time, *,
                 component_id: int = 1, new_stream_window_s: float | None = 60.0,
                 max_age_s: float | None = None, team: Iterable[int] | None = None,
                 start: float | None = None, rebind_after_s: float = 1.0, dialect=None,
                 station_id: int | None = None, sender_keys: dict[int, bytes] | None = None):
        if not isinstance(system_id, int) or not 1 <= system_id <= 254:
            raise ConfigError(f"MAVLink system id {system_id!r} outside 1..254")
        if not isinstance(component_id, int) or not 1 <= component_id <= 255:
            raise ConfigError(f"MAVLink component id {component_id!r} outside 1..255")
        if not isinstance(link_id, int) or not 0 <= link_id <= 255:
            raise ConfigError(f"MAVLink signing link id {link_id!r} outside 0..255")
        if key is not None:
            key = bytes(key)
            if len(key) != KEY_SIZE:
                raise ConfigError(f"signing key must be {KEY_SIZE} bytes, got {len(key)}")
        if max_age_s is not None and not (math.isfinite(max_age_s) and max_age_s > 0):
            raise ConfigError(f"max_age_s must be a positive number of seconds, got {max_age_s!r}")
        if not (math.isfinite(rebind_after_s) and rebind_after_s >= 0):
            raise ConfigError(f"rebind_after_s must be >= 0, got {rebind_after_s!r}")
        self.system_id, self.component_id, self.link_id = system_id, component_id, link_id
        self.key, self.allow_unsigned, self.clock = key, allow_unsigned, clock
        self.new_stream_window = None if new_stream_window_s is None else int(new_stream_window_s * 1e5)
        self.max_age = None if max_age_s is None else int(max_age_s * 1e5)
        self.station_id = None if station_id is None else int(station_id)
        self.team = None if team is None else frozenset(int(i) for i in team) | {system_id}
        if self.team is not None and self.station_id is not None:
            self.team = self.team | {self.station_id}
        self.sender_keys = {}
        for sid, k in (sender_keys or {}).items():
            k = bytes(k)
            if len(k) != KEY_SIZE:
                raise ConfigError(f"signing key of system {sid} must be {KEY_SIZE} bytes, got {len(k)}")
            self.sender_keys[int(sid)] = k
        self.start = self._wall_timestamp() if start is None else self._to_timestamp(start)
        self.rebind_after = float(rebind_after_s)
        self.counters = CodecCounters()
        self.conflicts: dict[int, IdConflict] = {}
        self._mod = dialect if dialect is not None else load_dialect()
        self._msg_type = self._mod.mavlink_map[MSG_ID]
        self._unpacker = self._msg_type.unpacker
        self._fields = self._msg_type.ordered_fieldnames
        self._crc_extra = bytes((self._msg_type.crc_extra,))
        self._payload_len = self._unpacker.size
        # the team layer's messages (qbot_runtime.comm.station_messages): id -> (type, class)
        self._others = {mid: (self._mod.mavlink_map[mid], cls) for mid, cls in sm.MESSAGE_TYPES.items()
                        if mid in self._mod.mavlink_map}
        self._mav = self._mod.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        if key is not None:
            self._mav.signing.secret_key = key
            self._mav.signing.link_id = link_id
            self._mav.signing.sign_outgoing = True
        self._tx_timestamp = 0  # last signing timestamp sent
        self._other_seq = 0  # MAVLink sequence of the team layer's messages (a state's is the core's)
        self._seen_timestamp = 0  # newest timestamp accepted from anyone
        self._streams: dict[tuple[int, int, int], int] = {}
        self._bound: dict[int, list] = {}  # robot id -> [source, wall time it was last accepted from]

    # -- sizes ---------------------------------------------------------------------------------
    @property
    def payload_size(self) -> int:
        """Untruncated QBOT_STATE payload, bytes (25)."""
        return self._payload_len

    @property
    def size(self) -> int:
        """Largest frame this codec writes: 39 bytes unsigned, 52 signed."""
        return _HEADER_LEN + self._payload_len + _CRC_LEN + (_SIG_LEN if self.key is not None else 0)

    # -- timestamps ----------------------------------------------------------------------------
    @staticmethod
    def _to_timestamp(unix: float) -> int:
        try:
            return int((float(unix) - SIGNING_EPOCH) * 1e5)
        except (TypeError, ValueError, OverflowError):
            return 0

    def _wall_timestamp(self) -> int:
        """The clock now in signing units (10 us since 2015)."""
        try:
            return self._to_timestamp(self.clock())
        except Exception:  # noqa: BLE001 - a clock that fails reads as the epoch
            return 0

    def _local_timestamp(self) -> int:
        """Now in signing units, never behind what was sent; nor behind what was seen, unless
        the team's clocks are the reference (``max_age_s`` set)."""
        wall = self._wall_timestamp()
        if self.max_age is not None:
            return max(wall, self._tx_timestamp)
        return max(wall, self._seen_timestamp, self._tx_timestamp)

    # -- encode --------------------------------------------------------------------------------
    def encode(self, msg) -> bytes:
        """One MAVLink 2 frame for ``msg`` (signed when the codec has a key): a
        :class:`StateMessage`, or a message of :mod:`~qbot_runtime.comm.station_messages`.

        Raises
        ------
        PacketError
            Non-finite or unrepresentable numbers, or a sender other than ``system_id``.
        """
        if type(msg) is not StateMessage:
            return self._encode_other(msg)
        if msg.sender != self.system_id:
            raise PacketError(f"message from robot {msg.sender} given to the codec of system {self.system_id}")
        try:
            x, y, vx_f, vy_f, px, py, t = (float(v) for v in (*msg.position, *msg.velocity,
                                                              *msg.estimate, msg.time))
        except (TypeError, ValueError):
            raise PacketError(f"a state from robot {msg.sender} that is not numbers") from None
        if not all(math.isfinite(v) for v in (x, y, vx_f, vy_f, px, py, t)):
            raise PacketError(f"refusing to encode a non-finite state from robot {msg.sender}")
        vx, vy = int(round(vx_f * 1000.0)), int(round(vy_f * 1000.0))
        if not all(_INT16[0] <= v <= _INT16[1] for v in (vx, vy)):
            raise PacketError(f"velocity {msg.velocity} m/s does not fit int16 mm/s")
        t_ms = int(round(t * 1000.0)) & 0xFFFFFFFF
        spread_mm = encode_spread(msg.spread)
        try:
            m = self._msg_type(t_ms, x, y, vx, vy, px, py, int(msg.events) & 0xFF, spread_mm)
            self._mav.seq = int(msg.seq) & 0xFF
            if self.key is not None:
                # strictly increasing, and never behind the clock or anything accepted
                self._tx_timestamp = max(self._local_timestamp(), self._tx_timestamp + 1)
                self._mav.signing.timestamp = self._tx_timestamp
            frame = m.pack(self._mav)
        except (struct.error, OverflowError, ValueError, TypeError) as exc:
            raise PacketError(f"cannot encode the state of robot {msg.sender}: {exc}") from None
        self.counters.encoded += 1
        return bytes(frame)

    def _sign_and_pack(self, m, seq: int) -> bytes:
        self._mav.seq = int(seq) & 0xFF
        if self.key is not None:
            self._tx_timestamp = max(self._local_timestamp(), self._tx_timestamp + 1)
            self._mav.signing.timestamp = self._tx_timestamp
        return bytes(m.pack(self._mav))

    def _encode_other(self, msg) -> bytes:
        entry = self._others.get(getattr(msg, "MSG_ID", None))
        if entry is None:
            raise PacketError(f"no message of this dialect for {type(msg).__name__}")
        if msg.sender != self.system_id:
            raise PacketError(f"message from system {msg.sender} given to the codec of system {self.system_id}")
        msg_type = entry[0]
        try:
            m = msg_type(*msg.fields())
            frame = self._sign_and_pack(m, self._other_seq)
        except (struct.error, OverflowError, ValueError, TypeError) as exc:
            raise PacketError(f"cannot encode {type(msg).__name__} of system {msg.sender}: {exc}") from None
        self._other_seq = (self._other_seq + 1) & 0xFF
        self.counters.encoded += 1
        return frame

    # -- decode --------------------------------------------------------------------------------
    def _drop(self, exc: PacketError) -> PacketError:
        setattr(self.counters, exc.reason, getattr(self.counters, exc.reason) + 1)
        return exc

    def decode(self, data: bytes, source: str = "") -> StateMessage:
        """The :class:`StateMessage` in one frame; ``seq`` is the MAVLink sequence number.

        Parameters
        ----------
        data : bytes
            One frame as received.
        source : str
            The link-layer source of the frame (``RadioMeta.source``: an XBee 64-bit address,
            a UDP ``ip:port``); "" when unknown, which disables the conflict check.

        Raises
        ------
        MalformedPacket, UnknownSender, UnsignedPacket, BadSignature, OwnIdPacket, StalePacket,
        ReplayedPacket, ConflictingSender
            (all :class:`PacketError`) after counting the drop in :attr:`counters`.
        """
        try:
            buf = bytes(data)
        except TypeError:
            raise self._drop(MalformedPacket(f"not bytes: {type(data).__name__}")) from None
        n = len(buf)
        # 1. framing, from the header alone: what a flood of junk costs stops here
        if n < _HEADER_LEN + 1 + _CRC_LEN:
            raise self._drop(MalformedPacket(f"frame of {n} bytes is too short"))
        stx, plen, iflags, _cflags, seq, sysid, compid, id_lo, id_hi = _HEADER.unpack_from(buf)
        if stx != _STX:
            raise self._drop(MalformedPacket(f"not a MAVLink 2 frame (start byte 0x{stx:02X})"))
        if iflags & ~_IFLAG_SIGNED:
            raise self._drop(MalformedPacket(f"unknown incompat flags 0x{iflags:02X}"))
        signed = iflags == _IFLAG_SIGNED
        expected = _HEADER_LEN + plen + _CRC_LEN + (_SIG_LEN if signed else 0)
        if plen == 0 or n != expected:
            raise self._drop(MalformedPacket(f"frame of {n} bytes, its header says {expected}"))
        msg_id = id_lo | (id_hi << 16)
        if msg_id == MSG_ID:
            other, payload_len, crc_extra = None, self._payload_len, self._crc_extra
        else:
            other = self._others.get(msg_id)
            if other is None:
                raise self._drop(MalformedPacket(f"message id {msg_id} is not of the qbot dialect"))
            payload_len, crc_extra = other[0].unpacker.size, bytes((other[0].crc_extra,))
        if self.team is not None and sysid not in self.team:
            raise self._drop(UnknownSender(f"system {sysid} is not in the team", sysid, source))
        from_station = sysid == self.station_id
        if (msg_id in sm.STATION_MESSAGES) != from_station:
            raise self._drop(WrongSender(f"message {msg_id} may not come from system {sysid}", sysid, source))
        # 2. the signature (one SHA-256 in C; it covers the CRC bytes, so it goes first)
        end = _HEADER_LEN + plen
        timestamp = None
        key = self.sender_keys.get(sysid, self.key) if self.sender_keys else self.key
        if from_station and (key is None or not signed):  # commands are never taken unsigned
            raise self._drop(UnsignedPacket(f"station message from system {sysid} without a signature to check"))
        if key is not None:
            if not signed:
                if not self.allow_unsigned:
                    raise self._drop(UnsignedPacket(f"unsigned frame from system {sysid}"))
            else:
                # signature first: a forged frame must not touch any stream state
                if not hmac.compare_digest(buf[-6:], hashlib.sha256(key + buf[:-6]).digest()[:6]):
                    raise self._drop(BadSignature(f"bad signature on a frame from system {sysid}"))
                timestamp = int.from_bytes(buf[-12:-6], "little")
        crc = self._mod.x25crc(buf[1:end])
        crc.accumulate(crc_extra)
        if crc.crc != int.from_bytes(buf[end:end + 2], "little"):
            raise self._drop(MalformedPacket("CRC mismatch"))
        # 3. who and when: own id, freshness, replay, two sources for one id
        if sysid == self.system_id:
            self._conflict(sysid, source, "")
            raise self._drop(OwnIdPacket(f"a frame bearing this robot's own id {sysid} (from {source or 'an unknown source'})",
                                         sysid, source))
        stream = None
        if timestamp is not None:
            if self.max_age is not None:
                age = self._wall_timestamp() - timestamp
                if abs(age) > self.max_age:
                    raise self._drop(StalePacket(
                        f"frame of system {sysid} is {age / 1e5:+.3f} s old, beyond max_age "
                        f"{self.max_age / 1e5:g} s", sysid, source, age / 1e5))
            stream = (sysid, compid, buf[-13])
            last = self._streams.get(stream)
            if last is not None:
                if timestamp <= last:
                    raise self._drop(ReplayedPacket(f"timestamp {timestamp} not after {last} on stream {stream}"))
            elif self.new_stream_window is not None:
                if timestamp < self.start:
                    raise self._drop(ReplayedPacket(f"new stream {stream} starts before this receiver did"))
                if timestamp + self.new_stream_window < self._local_timestamp():
                    raise self._drop(ReplayedPacket(f"new stream {stream} starts with an old timestamp"))
        if source and not from_station:  # the station may speak from two radios (qbot estop): its key is its identity
            self._check_source(sysid, source)

        if other is not None:
            msg = self._decode_other(other, buf[_HEADER_LEN:end], payload_len, sysid)
        else:
            payload = buf[_HEADER_LEN:end][:payload_len].ljust(payload_len, b"\0")
            values = dict(zip(self._fields, self._unpacker.unpack(payload)))
            position, estimate = (values["x"], values["y"]), (values["px"], values["py"])
            if not all(math.isfinite(v) for v in (*position, *estimate)):
                raise self._drop(MalformedPacket(f"non-finite state from system {sysid}"))
            msg = StateMessage(sysid, values["time_boot_ms"] / 1000.0, position,
                               (values["vx"] / 1000.0, values["vy"] / 1000.0), estimate,
                               values["events"], seq, values["spread"] / 1000.0 if values["spread"] else None)

        # accepted: now the stream and the id's source may move on
        if stream is not None:
            self._streams[stream] = timestamp
            self._seen_timestamp = max(self._seen_timestamp, timestamp)
        if source and not from_station:
            self._accept_source(sysid, source)
        if self.key is not None and not signed:
            self.counters.unsigned_accepted += 1
        self.counters.accepted += 1
        return msg

    def _decode_other(self, other, payload: bytes, payload_len: int, sysid: int):
        msg_type, cls = other
        flat = msg_type.unpacker.unpack(payload[:payload_len].ljust(payload_len, b"\0"))
        values, k = {}, 0
        for name, length in zip(msg_type.ordered_fieldnames, msg_type.array_lengths):
            if length and not isinstance(flat[k], bytes):  # a numeric array unpacks into its elements
                values[name], k = flat[k:k + length], k + length
            else:  # a number, or a char array (one bytes value)
                values[name], k = flat[k], k + 1
        try:
            return cls.from_values(sysid, values)
        except (ValueError, KeyError, TypeError) as exc:
            raise self._drop(MalformedPacket(f"{msg_type.msgname} from system {sysid}: {exc}")) from None

    # -- one id, one source --------------------------------------------------------------------
    def _now(self) -> float:
        try:
            return float(self.clock())
        except Exception:  # noqa: BLE001
            return 0.0

    def _conflict(self, sysid: int, source: str, bound: str) -> IdConflict:
        """Record a frame of ``sysid`` from ``source`` that conflicts with ``bound``."""
        now = self._now()
        rec = self.conflicts.get(sysid)
        if rec is None:
            rec = self.conflicts[sysid] = IdConflict(sysid, now, now, bound)
            if bound:
                rec.sources[bound] = 0
        key = source if source in rec.sources or len(rec.sources) < _MAX_SOURCES else "(others)"
        rec.sources[key] = rec.sources.get(key, 0) + 1
        rec.last_seen = now
        rec.dropped += 1
        return rec

    def _check_source(self, sysid: int, source: str) -> None:
        bound = self._bound.get(sysid)
        if bound is None or bound[0] == source:
            return
        if self._now() - bound[1] > self.rebind_after:
            return  # its first source fell silent: _accept_source moves the id
        self._conflict(sysid, source, bound[0])
        raise self._drop(ConflictingSender(
            f"system {sysid} from {source}, while {bound[0]} sends with that id", sysid, source))

    def _accept_source(self, sysid: int, source: str) -> None:
        now = self._now()
        bound = self._bound.get(sysid)
        if bound is None:
            self._bound[sysid] = [source, now]
            return
        if bound[0] != source:
            self.counters.rebinds += 1
            bound[0] = source
        bound[1] = now
        rec = self.conflicts.get(sysid)
        if rec is not None:
            rec.sources[source] = rec.sources.get(source, 0) + 1
            rec.bound = source

    def active_conflicts(self, within_s: float = 5.0) -> list[int]:
        """Robot ids with a conflicting frame in the last ``within_s`` seconds, sorted."""
        now = self._now()
        return sorted(i for i, rec in self.conflicts.items() if now - rec.last_seen <= within_s)
