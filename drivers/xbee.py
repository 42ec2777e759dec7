"""XBee radio driver: broadcasts over a Digi XBee module in API mode, never blocking the caller.

URL
---
``xbee:///dev/ttyUSB0?baud=115200&mode=api2&protocol=zigbee&open_timeout=2``

=============  ==========  ===========================================================
option         default     meaning
=============  ==========  ===========================================================
baud           115200      UART rate of the module (its BD setting), 8N1, no flow control
mode           api2        ``api1`` (AP=1) or ``api2`` (AP=2, escaped)
protocol       zigbee      ``zigbee`` (frames 0x10/0x8B/0x90) or ``802.15.4`` (0x01/0x89/0x80/0x81)
open_timeout   2.0         seconds to wait for the module to answer its AT queries on open
tx_queue       64          frames waiting for the serial line; beyond that send() drops
rx_queue       256         received frames waiting for poll(); beyond that the oldest drop
=============  ==========  ===========================================================

Wire format
-----------
API frames ``0x7E | length (uint16 BE) | frame data | checksum`` as described in
:mod:`qbot_runtime.comm.xbee_frames`, escaped in API mode 2. :meth:`XBeeRadio.send` writes one broadcast:
Zigbee ``0x10`` to dest64 ``000000000000FFFF`` / dest16 ``FFFE`` (radius 0, options 0), or
802.15.4 ``0x01`` to dest16 ``FFFF``. Every frame carries a frame id 1..255, so the module
answers a transmit status (0x8B / 0x89) which is counted by status code. Received ``0x90``,
``0x80`` and ``0x81`` frames come out of :meth:`XBeeRadio.poll` with their source address (16
hex digits for a 64-bit source, 4 for a 16-bit one) and, on 802.15.4, the RSSI in dBm.

Opening
-------
The serial device is opened (a missing or busy device is a DeviceInitError), then AT queries
AP, VR, HV, SH, SL, NP, NI, MY go out as 0x08 frames and are awaited for ``open_timeout``. A
module answers a local AT command in a few milliseconds, so the unanswered ones are sent again
after the serial line's round trip (83 ms at 115200 baud, 0.45 s at 9600), and once more after
twice that; every copy stays awaited, so a module that answers late (still starting up) opens on
its first answer, and one lost answer costs the e-stop tens of milliseconds, not a third of
``open_timeout``. No answer to AP means the module did not answer at all (wrong baud rate,
wrong API mode, transparent mode, no power): :class:`ModuleNotAnswering`, a DeviceInitError
and a DeviceTimeout. An AP other than the URL's mode is a DeviceInitError. NP gives
:attr:`XBeeRadio.max_payload` (84 bytes for a Zigbee broadcast); when the firmware has no NP
the driver assumes 84 (Zigbee) or 100 (802.15.4). :meth:`XBeeRadio.info` returns what was read.

Threads
-------
A reader thread reads whatever the port holds (50 ms read timeout), feeds a streaming
:class:`~qbot_runtime.comm.xbee_frames.FrameParser` and files the frames; a writer thread drains a bounded
queue onto the line (1 s write timeout). :meth:`send` and :meth:`poll` only touch in-memory
queues. The receive queue holds ``rx_queue`` frames; when it is full the oldest frame is
dropped (``counters.rx_overflow``), and :meth:`poll` hands out at most ``limit`` frames a call
(the caller's budget), oldest first, leaving the rest queued. A flood on the air is bounded by
the serial line before it gets here: at 115200 baud the module passes at most 11.5 kB/s,
about 600 of the smallest receive frames a second, which the parser (Python, about 0.2 us a
byte) and a budget of one frame per tick at 1 kHz both keep up with, so the queue stays
short and every frame beyond it is counted. Both threads are daemons; :meth:`close` lets the writer drain its queue (for at most
0.5 s), joins both and closes the port, and is idempotent. An I/O failure of the port (device unplugged) stops
the threads and makes the next send() or poll() raise DeviceIOError.

Why not digi-xbee
-----------------
Digi's ``digi-xbee`` (1.5) was tried first. It opens on a pty, speaks API modes 1 and 2 and
802.15.4 (``Raw802Device``), its ``send_data_async`` does not wait, and transmit statuses could
be collected through ``add_packet_received_callback``. But its packet reader only logs a frame
with a bad checksum (no count, so the promise that corrupted bytes are counted cannot be kept
through it), and on a module that does not answer (wrong baud rate) ``open()`` took 8.2 s to
raise ``InvalidOperatingModeException`` (its 4 s synchronous timeout, then a ``+++``
command-mode attempt), well past "a few seconds". The frame format is small, so this driver is its own codec
on pyserial; digi-xbee serves the tests as an independent check of the codec and the emulator.
"""

from __future__ import annotations

import collections
import queue
import threading
import time
from dataclasses import dataclass, field

import serial

from qbot_runtime.device_url import DeviceURL
from qbot_runtime.errors import DeviceInitError, DeviceIOError, DeviceTimeout, PacketError
from qbot_runtime.ports import Radio, RadioCounters, RadioMeta

from qbot_runtime.comm import xbee_frames as xf

_PROTOCOLS = ("zigbee", "802.15.4")
_MODES = {"api1": 1, "api2": 2, "1": 1, "2": 2}
_DEFAULT_NP = {"zigbee": 84, "802.15.4": 100}
_OPEN_QUERIES = ("AP", "VR", "HV", "SH", "SL", "NP", "NI", "MY")
_URL_OPTIONS = {"baud", "mode", "protocol", "open_timeout", "tx_queue", "rx_queue"}
_READ_TIMEOUT = 0.05
_WRITE_TIMEOUT = 1.0
_JOIN_TIMEOUT = 3.0
_DRAIN_TIMEOUT = 0.5  # close(): time left to write what is still queued
DEFAULT_RX_QUEUE = 256


class PayloadTooLarge(PacketError):
    """send() was given more bytes than one frame of this module carries (ATNP)."""

    def __init__(self, device: str, size: int, limit: int):
        self.device, self.size, self.limit = device, size, limit
        super().__init__(f"xbee radio {device}: payload of {size} bytes exceeds the module's "
                         f"{limit}-byte maximum (ATNP)")


class ModuleNotAnswering(DeviceInitError, DeviceTimeout):
    """The serial device opened but no XBee answered an API-mode AT query in time."""


@dataclass
class XBeeCounters(RadioCounters):
    """:class:`~qbot_runtime.ports.RadioCounters` plus what the XBee link reports.

    ``sent`` counts frames written to the serial line, ``received`` receive frames parsed,
    ``dropped`` frames lost on our side (queue full, write timeout) plus transmit failures.
    ``errors`` holds the non-zero error counts below by name, for code that only knows
    RadioCounters.
    """

    queued: int = 0  #: send() calls accepted
    queue_full: int = 0  #: send() calls dropped because the writer queue was full
    write_timeouts: int = 0
    tx_ok: int = 0  #: transmit status 0 (success)
    tx_failed: dict = field(default_factory=dict)  #: transmit status code -> count, codes != 0
    bad_checksum: int = 0
    bad_length: int = 0
    truncated: int = 0
    junk_bytes: int = 0
    malformed: int = 0  #: checksum fine but too short for its frame type
    other_frames: int = 0  #: frames of types the driver does not use (e.g. 0x8A modem status)
    rx_overflow: int = 0  #: received frames discarded because the receive queue (rx_queue) was full

    @property
    def tx_failures(self) -> int:
        return sum(self.tx_failed.values())


class XBeeRadio(Radio):
    """A broadcast :class:`~qbot_runtime.ports.Radio` on an XBee module in API mode.

    Parameters
    ----------
    port : str
        Serial device path.
    baud : int
        UART rate.
    api_mode : {1, 2}
        The module's AP setting.
    protocol : {"zigbee", "802.15.4"}
        Firmware of the module.
    open_timeout : float
        Seconds to wait for answers to the AT queries on open.
    tx_queue : int
        Frames the writer queue holds before send() starts dropping.
    rx_queue : int
        Received frames kept for poll(); when full, the oldest is dropped (``rx_overflow``).
    clock : object, optional
        Anything with ``now()`` (a :class:`~qbot_runtime.ports.Clock`), or a callable; used for
        the receive time in :class:`~qbot_runtime.ports.RadioMeta`. Default ``time.monotonic``.

    Raises
    ------
    DeviceInitError
        The device cannot be opened, or the module's AP differs from ``api_mode``.
    ModuleNotAnswering
        Nothing answered the AT AP query within ``open_timeout``.
    """

    def __init__(self, port: str, *, baud: int = 115200, api_mode: int = 2, protocol: str = "zigbee",
                 open_timeout: float = 2.0, tx_queue: int = 64, rx_queue: int = DEFAULT_RX_QUEUE, clock=None):
        if api_mode not in (1, 2):
            raise DeviceInitError(f"xbee radio {port}: API mode must be 1 or 2, not {api_mode!r}")
        if protocol not in _PROTOCOLS:
            raise DeviceInitError(f"xbee radio {port}: protocol must be zigbee or 802.15.4, not {protocol!r}")
        if not open_timeout > 0 or int(tx_queue) < 1 or int(rx_queue) < 1:
            raise DeviceInitError(f"xbee radio {port}: open_timeout, tx_queue and rx_queue must be positive")
        self.port, self.baud, self.api_mode, self.protocol = port, int(baud), api_mode, protocol
        self.counters = XBeeCounters()
        if clock is None:
            self._now = time.monotonic
        else:
            self._now = clock.now if hasattr(clock, "now") else clock
        self._parser = xf.FrameParser(api_mode)
        self._txq: queue.Queue = queue.Queue(maxsize=int(tx_queue))
        self._rx: collections.deque = collections.deque()
        self._rx_limit = int(rx_queue)
        self._rx_lock = threading.Lock()
        self._pending: dict[int, list] = {}  # frame id -> [command, Event, ATResponse | None]
        self._pending_lock = threading.Lock()
        self._frame_id = 0
        self._id_lock = threading.Lock()
        self._stop = threading.Event()
        self._drain_deadline = 0.0
        self._failure: BaseException | None = None
        self._closed = False
        self._info: dict = {}
        self._max_payload = _DEFAULT_NP[protocol]
        try:
            self._serial = serial.Serial(port=port, baudrate=self.baud, bytesize=8, parity="N", stopbits=1,
                                         timeout=_READ_TIMEOUT, write_timeout=_WRITE_TIMEOUT, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceInitError(f"xbee radio {port}: cannot open the serial device: {exc}") from None
        self._reader = threading.Thread(target=self._read_loop, name=f"xbee-rx {port}", daemon=True)
        self._writer = threading.Thread(target=self._write_loop, name=f"xbee-tx {port}", daemon=True)
        self._reader.start()
        self._writer.start()
        try:
            self._handshake(float(open_timeout))
        except BaseException:
            self.close()
            raise

    @classmethod
    def from_url(cls, url: DeviceURL, **context) -> "XBeeRadio":
        """Open the radio named by ``xbee:///dev/ttyUSB0?baud=...&mode=...&protocol=...``.

        ``context`` may hold ``clock`` (see the class); other context keys are ignored.
        """
        port = url.path or url.host
        if not port:
            raise DeviceInitError(f"{url.text}: no serial device in the URL")
        unknown = set(url.options) - _URL_OPTIONS
        if unknown:
            raise DeviceInitError(f"{url.text}: unknown option(s) {', '.join(sorted(unknown))} "
                                  f"(known: {', '.join(sorted(_URL_OPTIONS))})")
        mode_text = url.option("mode", "api2").lower()
        if mode_text not in _MODES:
            raise DeviceInitError(f"{url.text}: option mode={mode_text!r} must be api1 or api2")
        protocol = url.option("protocol", "zigbee").lower()
        if protocol not in _PROTOCOLS:
            raise DeviceInitError(f"{url.text}: option protocol={protocol!r} must be zigbee or 802.15.4")
        return cls(port, baud=url.option("baud", 115200, int), api_mode=_MODES[mode_text], protocol=protocol,
                   open_timeout=url.option("open_timeout", 2.0, float), tx_queue=url.option("tx_queue", 64, int),
                   rx_queue=url.option("rx_queue", DEFAULT_RX_QUEUE, int), clock=context.get("clock"))

    # ------------------------------------------------------------------ Radio port
    @property
    def max_payload(self) -> int:
        """Largest payload one broadcast carries, from ATNP."""
        return self._max_payload

    def send(self, payload: bytes) -> None:
        """Queue one broadcast and return at once.

        Raises
        ------
        PayloadTooLarge
            ``len(payload) > max_payload``.
        DeviceIOError
            The radio is closed or its port failed.
        """
        self._check_usable()
        payload = bytes(payload)
        if len(payload) > self._max_payload:
            raise PayloadTooLarge(self.port, len(payload), self._max_payload)
        fid = self._next_frame_id()
        if self.protocol == "zigbee":
            fd = xf.zigbee_transmit_request(fid, payload)
        else:
            fd = xf.tx16_request(fid, payload, dest16=xf.BROADCAST16)
        self._enqueue(xf.build_frame(fd, self.api_mode), count=True)

    def poll(self, limit: int | None = None) -> list[tuple[bytes, RadioMeta]]:
        """The payloads received since the last poll, oldest first, at most ``limit`` of them
        (the rest stay queued); never waits for I/O."""
        self._check_usable()
        with self._rx_lock:
            rx = self._rx
            if limit is None or len(rx) <= limit:
                out = list(rx)
                rx.clear()
            else:
                out = [rx.popleft() for _ in range(max(0, int(limit)))]
        return out

    def info(self) -> dict:
        """What the module said on open: firmware (VR), hardware (HV), address64 (SH/SL),
        max_payload (NP), api_mode (AP), node_id (NI), address16 (MY), plus port, baud, protocol.
        Values the module did not report are None."""
        return dict(self._info)

    def at_command(self, command: str, parameter: bytes = b"", timeout: float = 1.0) -> bytes:
        """Send one AT command and wait for its response value. Blocks: for preflight tools,
        never for the control loop.

        Raises
        ------
        DeviceTimeout
            No response within ``timeout``.
        DeviceIOError
            The module answered with a non-zero status.
        """
        self._check_usable()
        resp = self._at_many([(command, bytes(parameter))], timeout, attempts=1).get(command.upper())
        if resp is None:
            raise DeviceTimeout(f"xbee radio {self.port}: no answer to AT {command} within {timeout:.1f} s")
        if resp.status != xf.AT_OK:
            raise DeviceIOError(f"xbee radio {self.port}: AT {command} answered status {resp.status}")
        return resp.value

    def close(self) -> None:
        """Drain the writer queue, stop and join both threads, close the port. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._drain_deadline = time.monotonic() + _DRAIN_TIMEOUT
        self._stop.set()
        for t in (self._writer, self._reader):
            if t.is_alive() and t is not threading.current_thread():
                t.join(timeout=_JOIN_TIMEOUT)
        try:
            self._serial.close()
        except (serial.SerialException, OSError):
            pass

    def __repr__(self) -> str:
        return f"XBeeRadio({self.port!r}, baud={self.baud}, api_mode={self.api_mode}, protocol={self.protocol!r})"

    # ------------------------------------------------------------------ internals
    def _check_usable(self) -> None:
        if self._closed:
            raise DeviceIOError(f"xbee radio {self.port}: the radio is closed")
        if self._failure is not None:
            raise DeviceIOError(f"xbee radio {self.port}: serial I/O failed: {self._failure}")

    def _next_frame_id(self) -> int:
        with self._id_lock:
            self._frame_id = self._frame_id % 255 + 1
            return self._frame_id

    def _enqueue(self, raw: bytes, count: bool) -> None:
        try:
            self._txq.put_nowait((raw, int(count)))
        except queue.Full:
            self.counters.queue_full += 1
            self.counters.dropped += 1
            self._sync_errors()
            return
        if count:
            self.counters.queued += 1

    def _resend_after(self, frames) -> float:
        """Seconds to wait for the answers to ``frames`` before sending the unanswered again: the
        round trip on the serial line at this baud rate (queries out, answers back, taken as
        twice the queries), doubled, plus 50 ms for the module and a USB adapter's latency
        timer. 83 ms at 115200 baud for the eight queries of the open; 0.45 s at 9600."""
        line = 3 * sum(len(f) for f in frames) * 10.0 / self.baud  # 8N1: 10 bits a byte
        return 0.05 + 2.0 * line

    def _at_many(self, commands, timeout: float, attempts: int = 3) -> dict:
        """Send AT commands (name, parameter) and wait up to ``timeout`` for their answers;
        name -> ATResponse. An unanswered command is sent again, at most ``attempts - 1``
        times: first after the line's round trip (:meth:`_resend_after`), then after twice as
        long each time. Every copy sent stays awaited until the end, so a module that answers
        late (after a resend) is heard on its first answer."""
        deadline = time.monotonic() + timeout
        todo = {}  # name -> parameter, in the caller's order
        for c, p in commands:
            todo.setdefault(c.upper(), bytes(p))
        answered = threading.Event()  # set by the reader on every answer to one of these frames
        answers: dict = dict.fromkeys(todo)  # name -> its first answer, None until then
        waits = []  # (frame id, pending entry) of every copy sent

        def send(names):
            frames = []
            for name in names:
                fid = self._next_frame_id()
                entry = [name, answered, None]
                with self._pending_lock:
                    self._pending[fid] = entry
                waits.append((fid, entry))
                frames.append(xf.build_frame(xf.at_command(fid, name, todo[name]), self.api_mode))
            for raw in frames:
                self._enqueue(raw, count=False)
            return frames

        def missing():
            for _, (name, _, resp) in waits:
                if resp is not None and answers[name] is None:
                    answers[name] = resp
            return [n for n, a in answers.items() if a is None]

        try:
            wait = self._resend_after(send(list(todo)))
            resends = max(0, int(attempts) - 1)
            next_send = min(deadline, time.monotonic() + wait)
            while True:
                left = missing()
                now = time.monotonic()
                if not left or self._failure is not None or now >= deadline:
                    break
                if resends and now >= next_send:
                    resends -= 1
                    wait *= 2.0
                    send(left)
                    next_send = min(deadline, time.monotonic() + wait)
                    continue
                answered.clear()
                if missing():  # an answer between the check and the clear is not lost
                    answered.wait(max(0.0, (next_send if resends else deadline) - time.monotonic()))
        finally:
            with self._pending_lock:
                for fid, _ in waits:
                    self._pending.pop(fid, None)
        missing()
        return {n: a for n, a in answers.items() if a is not None}

    def _handshake(self, timeout: float) -> None:
        ans = self._at_many([(c, b"") for c in _OPEN_QUERIES], timeout)
        if self._failure is not None:
            raise DeviceInitError(f"xbee radio {self.port}: serial I/O failed on open: {self._failure}")
        ap = ans.get("AP")
        if ap is None:
            raise ModuleNotAnswering(
                f"xbee radio {self.port}: the module did not answer (no reply to AT AP within {timeout:.1f} s "
                f"at {self.baud} baud in API mode {self.api_mode}); check the baud rate (BD), the API mode (AP) "
                f"and the power")

        def val(name):
            r = ans.get(name)
            return r.value if r is not None and r.status == xf.AT_OK and r.value else None

        ap_value = val("AP")
        if ap_value is not None and ap_value[-1] != self.api_mode:
            raise DeviceInitError(f"xbee radio {self.port}: the module is in API mode {ap_value[-1]} (ATAP) "
                                  f"but the URL asks for api{self.api_mode}")
        np_value = val("NP")
        if np_value is not None and int.from_bytes(np_value, "big") > 0:
            self._max_payload = int.from_bytes(np_value, "big")
        sh, sl = val("SH"), val("SL")
        addr64 = None
        if sh is not None and sl is not None:
            addr64 = f"{(int.from_bytes(sh, 'big') << 32) | int.from_bytes(sl, 'big'):016X}"
        vr, hv, my, ni = val("VR"), val("HV"), val("MY"), val("NI")
        self._info = {
            "port": self.port,
            "baud": self.baud,
            "protocol": self.protocol,
            "api_mode": ap_value[-1] if ap_value is not None else None,
            "firmware": vr.hex().upper() if vr is not None else None,
            "hardware": hv.hex().upper() if hv is not None else None,
            "address64": addr64,
            "address16": my.hex().upper() if my is not None else None,
            "node_id": ni.decode("ascii", "replace") if ni is not None else None,
            "max_payload": self._max_payload,
            "max_payload_from_module": np_value is not None,
        }

    def _sync_errors(self) -> None:
        c = self.counters
        names = ("bad_checksum", "bad_length", "truncated", "malformed", "queue_full", "write_timeouts", "rx_overflow")
        c.errors.update({n: getattr(c, n) for n in names if getattr(c, n)})
        if c.tx_failed:
            c.errors["tx_failed"] = c.tx_failures

    def _read_loop(self) -> None:
        ser, parser, c = self._serial, self._parser, self.counters
        while not self._stop.is_set():
            try:
                data = ser.read(max(1, ser.in_waiting))
            except (serial.SerialException, OSError, TypeError, ValueError) as exc:
                if not self._stop.is_set():
                    self._failure = exc
                    self._stop.set()
                return
            if not data:
                continue
            frames = parser.feed(data)
            pc = parser.counters
            c.bad_checksum, c.bad_length, c.truncated, c.junk_bytes = (pc.bad_checksum, pc.bad_length,
                                                                       pc.truncated, pc.junk_bytes)
            for fd in frames:
                self._dispatch(fd)
            if pc.errors or c.malformed:
                self._sync_errors()

    def _dispatch(self, fd: bytes) -> None:
        c = self.counters
        try:
            frame = xf.decode(fd)
        except xf.FrameError:
            c.malformed += 1
            return
        if isinstance(frame, xf.ReceivePacket):
            if frame.src64 is not None:
                source = f"{frame.src64:016X}"
            else:
                source = f"{frame.src16:04X}"
            item = (frame.data, RadioMeta(self._now(), source, frame.rssi))
            with self._rx_lock:
                if len(self._rx) >= self._rx_limit:
                    self._rx.popleft()
                    c.rx_overflow += 1
                    overflow = True
                else:
                    overflow = False
                self._rx.append(item)
            c.received += 1
            if overflow:
                self._sync_errors()
        elif isinstance(frame, xf.TransmitStatus):
            if frame.status == xf.TX_SUCCESS:
                c.tx_ok += 1
            else:
                c.tx_failed[frame.status] = c.tx_failed.get(frame.status, 0) + 1
                c.dropped += 1
                self._sync_errors()
        elif isinstance(frame, xf.ATResponse):
            with self._pending_lock:
                entry = self._pending.get(frame.frame_id)
            if entry is not None and entry[0] == frame.command.upper():
                entry[2] = frame
                entry[1].set()
            else:
                c.other_frames += 1
        else:
            c.other_frames += 1

    def _write_loop(self) -> None:
        ser, c = self._serial, self.counters
        while True:
            try:
                raw, is_data = self._txq.get(timeout=_READ_TIMEOUT)
            except queue.Empty:
                if self._stop.is_set():
                    return
                continue
            if self._failure is not None:
                return
            if self._stop.is_set() and time.monotonic() > self._drain_deadline:
                c.dropped += is_data  # closing and the line is stuck: give up on the rest
                continue
            try:
                ser.write(raw)
            except serial.SerialTimeoutException:
                c.write_timeouts += 1
                c.dropped += is_data
                self._sync_errors()
                continue
            except (serial.SerialException, OSError, TypeError, ValueError) as exc:
                if not self._stop.is_set():
                    self._failure = exc
                    self._stop.set()
                return
            c.sent += is_data
