"""Byte-level emulator of XBee modules on pseudo-terminals, sharing a simulated air.

Each :class:`XBeeModuleEmulator` owns a pty pair: the driver (or digi-xbee, or any serial
program) opens the slave path :attr:`XBeeModuleEmulator.port` and talks XBee API frames to it
(wire format in :mod:`qbot_runtime.comm.xbee_frames`, whose codec this module uses for the bytes).
The modules share one :class:`XBeeAir`, the radio channel.

What a module does with the frames it reads
-------------------------------------------
- ``0x08`` / ``0x09`` AT command -> ``0x88`` response. Queries of AP, HV, VR, SH, SL, NI, MY,
  CE, SM, NP, ID, CH, BD, AI, DD, OP, NR, EE, AO and a few more return the module's setting;
  a parameter sets a writable one (NI, AP, CE, SM, ID, CH, AO, EE, MY on 802.15.4; a new AP
  takes effect after the response); AC and WR answer OK; anything else answers status 2
  (invalid command).
- ``0x10`` (Zigbee) or ``0x00`` / ``0x01`` (802.15.4) transmit request -> the frame goes on the
  air, and a ``0x8B`` / ``0x89`` transmit status comes back when it has left (frame id 0: none).
  A payload above NP answers status 0x74 at once; a request of the other protocol's type is
  ignored and counted. "At once" means after ``response_delay`` (1 ms), the module's
  processing time; responses are written by the air's scheduler thread.
- A broadcast reaches every other module of the same protocol within ``range_m`` (positions
  from the callables, taken when the frame leaves the air), each copy lost with probability
  ``loss`` drawn from the generator; a receiver writes ``0x90`` (Zigbee) or ``0x80`` / ``0x81``
  with RSSI (802.15.4; 0x81 when the sender has a 16-bit address MY other than 0xFFFE/0xFFFF)
  ``latency`` seconds after the frame left the air. A unicast (any other destination) goes to
  the module with that address and reports success only if it arrived (else 0x21 Zigbee,
  0x01 802.15.4).

Air time and queueing
---------------------
One frame occupies the shared channel for ``(payload + overhead_bytes) * 8 / air_rate_bps``
seconds (about 3.7 ms for an 84-byte Zigbee broadcast at 250 kb/s); frames from all modules
wait for each other, so a flood is delayed. A module holds at most ``queue_limit`` frames
waiting for or on the air; a request beyond that fails (after ``response_delay``) with 0x32
(Zigbee resource error) or 0x02 (802.15.4 CCA failure), as a real module's buffers run out.

The serial line is paced at the baud rate too (``pace_serial``, on by default), 10 bits a
byte (8N1), each way: the module takes bytes from the pty no faster than they would arrive
over a UART, so a host that writes faster finds the pty's buffer filling and its writes
blocking (what RTS/CTS flow control does to it), and a frame the module sends is written
to the pty when its last byte would have arrived, one frame after the other; what does not
fit the module's ``serial_buffer`` (1024 bytes) while the line drains is dropped. At 115200 baud
an 84-byte broadcast takes 8.7 ms on the serial line against 3.7 ms on the air: for one
module's own traffic the UART, not the air, is the narrower pipe.

Baud rate
---------
The module reads the pty's termios speed each time bytes arrive; when it differs from the
module's ``baud`` the bytes are what a real UART makes of a wrong rate: ignored (counted in
``counters.wrong_baud_bytes``), so the module does not answer.

Threads and timeouts
--------------------
One reader thread per module (select with a 50 ms timeout, so close() returns within about
that) and one scheduler thread per air; all daemon threads, joined by close(). Writes to the
pty are non-blocking: when the reader of the slave side does not keep up, the frame is dropped
and counted (``counters.write_overflow``), so one stalled program cannot stall the air.
``position`` callables are called from the air's scheduler thread.

Fault injection: :meth:`XBeeModuleEmulator.inject_serial` writes raw bytes to the serial side
(garbage, corrupt frames, forged statuses); :meth:`XBeeModuleEmulator.stall_serial` stops
reading the line, so the program on the other side finds it blocked.

The frame codec comes from :mod:`qbot_runtime.comm.xbee_frames` (pure functions, no I/O and no driver
logic), so the emulator and the driver share one definition of the bytes.
"""

from __future__ import annotations

import heapq
import itertools
import math
import os
import select
import termios
import threading
import time
import tty
from dataclasses import dataclass
from typing import Callable

import numpy as np

from qbot_runtime.comm import xbee_frames as xf  # the codec only: no driver logic crosses over

_BD_CODES = {1200: 0, 2400: 1, 4800: 2, 9600: 3, 19200: 4, 38400: 5, 57600: 6, 115200: 7, 230400: 8}
_PROTOCOLS = ("zigbee", "802.15.4")
_WRITABLE = {"NI", "AP", "CE", "SM", "ID", "CH", "AO", "EE"}
_NO_VALUE_OK = {"AC", "WR", "FR", "RE"}


@dataclass
class EmulatorCounters:
    """What one emulated module did."""

    frames_in: int = 0  #: good API frames read from the serial side
    at_commands: int = 0
    tx_requests: int = 0
    tx_ok: int = 0  #: transmit status 0 returned
    tx_failed: int = 0  #: transmit status other than 0 returned
    rx_delivered: int = 0  #: receive frames written to the serial side
    unsupported: int = 0  #: frames of a type this module does not handle
    wrong_baud_bytes: int = 0  #: bytes ignored because the pty speed differed from ``baud``
    write_overflow: int = 0  #: frames dropped because the serial side was not read


class XBeeAir:
    """The shared radio channel of several :class:`XBeeModuleEmulator`.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of every random draw (packet loss).
    range_m : float
        A frame reaches modules closer than this, m.
    loss : float
        Probability that one receiver misses one frame.
    latency : float
        Delay from a frame leaving the air to the receiver writing it to its serial side, s.
    air_rate_bps : float
        Raw air rate (250 kb/s for 2.4 GHz 802.15.4).
    overhead_bytes : int
        PHY/MAC/network header bytes added to each payload for its air time.
    queue_limit : int
        Frames one module may have waiting for or on the air.
    rssi_at_1m, path_loss_exponent : float
        Log-distance model of the RSSI reported by 802.15.4 receivers, dBm.
    clock : callable
        Monotonic time in seconds.
    """

    def __init__(self, rng: np.random.Generator, range_m: float = 5.0, loss: float = 0.0, latency: float = 0.002,
                 air_rate_bps: float = 250000, *, overhead_bytes: int = 31, queue_limit: int = 4,
                 rssi_at_1m: float = -40.0, path_loss_exponent: float = 2.5,
                 clock: Callable[[], float] = time.monotonic):
        if not isinstance(rng, np.random.Generator):
            raise TypeError("rng must be a numpy.random.Generator")
        self.rng, self.range_m, self.loss, self.latency = rng, float(range_m), float(loss), float(latency)
        self.air_rate_bps, self.overhead_bytes, self.queue_limit = float(air_rate_bps), int(overhead_bytes), int(queue_limit)
        self.rssi_at_1m, self.path_loss_exponent, self.clock = float(rssi_at_1m), float(path_loss_exponent), clock
        self.modules: list[XBeeModuleEmulator] = []
        self.frames_on_air = 0  #: frames that have left the air
        self.copies_delivered = 0  #: receptions scheduled (one per receiver in range)
        self.copies_lost = 0  #: receptions lost to ``loss``
        self.busy_until = 0.0
        self._events: list = []
        self._seq = itertools.count()
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self._stop = False

    # lifecycle ---------------------------------------------------------------------
    def start(self) -> "XBeeAir":
        """Start the scheduler thread (also done by the first module's start())."""
        with self._cond:
            if self._thread is None and not self._stop:
                self._thread = threading.Thread(target=self._run, name="xbee-air", daemon=True)
                self._thread.start()
        return self

    def close(self) -> None:
        """Stop the scheduler; pending frames are discarded. Idempotent."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
            t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=2.0)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    def airtime(self, payload_len: int) -> float:
        """Seconds one frame with ``payload_len`` bytes of data occupies the channel."""
        return (payload_len + self.overhead_bytes) * 8.0 / self.air_rate_bps

    def rssi(self, distance: float) -> int:
        """RSSI byte (-dBm) an 802.15.4 receiver reports at ``distance`` m."""
        dbm = self.rssi_at_1m - 10.0 * self.path_loss_exponent * math.log10(max(distance, 0.1))
        return int(min(255, max(0, round(-dbm))))

    # called by modules ---------------------------------------------------------------
    def _attach(self, module: "XBeeModuleEmulator") -> None:
        with self._cond:
            if module not in self.modules:
                self.modules.append(module)
        self.start()

    def _detach(self, module: "XBeeModuleEmulator") -> None:
        with self._cond:
            if module in self.modules:
                self.modules.remove(module)

    def _schedule(self, when: float, fn: Callable[[], None]) -> None:
        # caller holds self._cond
        heapq.heappush(self._events, (when, next(self._seq), fn))
        self._cond.notify_all()

    def _later(self, delay: float, fn: Callable[[], None]) -> None:
        with self._cond:
            self._schedule(self.clock() + delay, fn)

    def _transmit(self, sender: "XBeeModuleEmulator", req: xf.TransmitRequest) -> None:
        """Queue ``req`` on the air, or fail it at once when the sender's buffers are full."""
        with self._cond:
            now = self.clock()
            if sender._air_pending >= self.queue_limit:
                self._schedule(now + sender.response_delay, lambda: sender._tx_status(req, sender._overflow_status))
                return
            sender._air_pending += 1
            end = max(now, self.busy_until) + self.airtime(len(req.data))
            self.busy_until = end
            self._schedule(end, lambda: self._air_done(sender, req, end))

    def _air_done(self, sender: "XBeeModuleEmulator", req: xf.TransmitRequest, t_end: float) -> None:
        # runs on the scheduler thread with self._cond held
        sender._air_pending -= 1
        self.frames_on_air += 1
        sx, sy = sender.position()
        delivered_to_dest = False
        for m in list(self.modules):
            if m is sender or m.protocol != sender.protocol or not m._running:
                continue
            if not req.is_broadcast and not m._is_address(req):
                continue
            mx, my = m.position()
            d = math.hypot(mx - sx, my - sy)
            if d >= max(self.range_m, sender.range_m or 0.0, m.range_m or 0.0):
                continue
            if self.loss > 0.0 and self.rng.random() < self.loss:
                self.copies_lost += 1
                continue
            delivered_to_dest = True
            self.copies_delivered += 1
            rssi = self.rssi(d)
            self._schedule(t_end + self.latency, lambda m=m, rssi=rssi: m._receive(sender, req, rssi))
        if req.is_broadcast or delivered_to_dest:
            status = xf.TX_SUCCESS
        else:
            status = sender._unicast_fail_status
        sender._tx_status(req, status)

    def _run(self) -> None:
        with self._cond:
            while not self._stop:
                now = self.clock()
                if self._events and self._events[0][0] <= now:
                    _, _, fn = heapq.heappop(self._events)
                    fn()
                    continue
                timeout = (self._events[0][0] - now) if self._events else 0.1
                self._cond.wait(timeout=min(timeout, 0.1))


class XBeeModuleEmulator:
    """One emulated XBee module in API mode on its own pty.

    Parameters
    ----------
    air : XBeeAir
        The channel shared with the other modules.
    position : callable
        Returns the module's current (x, y) in m; called from the air's thread.
    address64 : int
        The module's 64-bit address (SH << 32 | SL).
    baud : int
        UART rate the module listens at; a pty set to another speed gets no answer.
    api_mode : {1, 2}
        AP setting.
    protocol : {"zigbee", "802.15.4"}
        Firmware: which frame types the module speaks and what VR reports.
    node_id : str
        NI string.
    address16 : int, optional
        MY. Zigbee default: derived from the 64-bit address (a network address); 802.15.4
        default 0xFFFE (64-bit addressing, so receivers get 0x80 frames).
    hardware_version, firmware_version : int, optional
        HV (default 0x2E41, an S2C through-hole) and VR (default 0x4060 Zigbee, 0x2003 802.15.4).
    max_payload : int, optional
        NP (default 84 Zigbee broadcast, 100 for 802.15.4).
    response_delay : float
        Processing time before an AT response or an immediate transmit failure is written, s.
        A module that answers in zero time races digi-xbee, which sometimes registers its
        response listener only after the answer has arrived and then waits 4 s.
    pace_serial : bool
        Pace the serial line at ``baud`` in both directions (see "Air time and queueing").
    serial_buffer : int
        Bytes the module holds for the host while the paced line drains (its UART transmit
        buffer, a few hundred bytes on real modules); a frame that would not fit is dropped
        and counted in ``counters.write_overflow``, so traffic from the air beyond the
        line's rate is lost rather than delivered ever later.
    """

    def __init__(self, air: XBeeAir, position: Callable[[], tuple[float, float]], address64: int,
                 baud: int = 115200, api_mode: int = 2, protocol: str = "zigbee", node_id: str = "qbot1", *,
                 address16: int | None = None, hardware_version: int = 0x2E41, firmware_version: int | None = None,
                 max_payload: int | None = None, response_delay: float = 0.001, pace_serial: bool = True,
                 serial_buffer: int = 1024, range_m: float | None = None):
        if protocol not in _PROTOCOLS:
            raise ValueError(f"protocol must be one of {_PROTOCOLS}, not {protocol!r}")
        if api_mode not in (1, 2):
            raise ValueError(f"api_mode must be 1 or 2, not {api_mode!r}")
        speed = getattr(termios, f"B{int(baud)}", None)
        if speed is None:
            raise ValueError(f"baud rate {baud} has no termios speed")
        self.air, self.position, self.address64 = air, position, int(address64) & 0xFFFFFFFFFFFFFFFF
        #: this module's reach when longer than the air's (a station's module with a better antenna:
        #: a pair of modules hears each other within the longer of their ranges)
        self.range_m = None if range_m is None else float(range_m)
        self.baud, self.protocol, self.node_id = int(baud), protocol, node_id
        self.response_delay = float(response_delay)
        self.pace_serial = bool(pace_serial)
        self.serial_buffer = int(serial_buffer)
        self._byte_time = 10.0 / self.baud  #: one 8N1 byte on the line, s
        self._rx_free_at = 0.0  #: when the bytes taken from the host so far have all arrived
        self._tx_free_at = 0.0  #: when the module's last frame to the host has been sent
        self._speed = speed
        zigbee = protocol == "zigbee"
        if address16 is None:
            address16 = ((self.address64 & 0xFFFF) or 1) if zigbee else 0xFFFE
            if zigbee and address16 >= 0xFFF8:
                address16 &= 0x7FFF
        self.address16 = int(address16) & 0xFFFF
        if firmware_version is None:
            firmware_version = 0x4060 if zigbee else 0x2003
        if max_payload is None:
            max_payload = 84 if zigbee else 100
        self._overflow_status = xf.TX_RESOURCE_ERROR if zigbee else xf.TX_CCA_FAILURE
        self._unicast_fail_status = xf.TX_NETWORK_ACK_FAILURE if zigbee else xf.TX_NO_ACK
        self.settings: dict[str, bytes] = {
            "AP": bytes((api_mode,)),
            "HV": int(hardware_version).to_bytes(2, "big"),
            "VR": int(firmware_version).to_bytes(2, "big"),
            "SH": (self.address64 >> 32).to_bytes(4, "big"),
            "SL": (self.address64 & 0xFFFFFFFF).to_bytes(4, "big"),
            "NI": node_id.encode("ascii", "replace"),
            "MY": self.address16.to_bytes(2, "big"),
            "CE": b"\x00",
            "SM": b"\x00",
            "NP": int(max_payload).to_bytes(2, "big"),
            "ID": bytes(8) if zigbee else b"\x33\x32",
            "CH": b"\x0c",
            "BD": bytes((_BD_CODES.get(self.baud, 7),)),
            "AO": b"\x00",
            "EE": b"\x00",
            "NR": b"",
            "AI": b"\x00",
            "OP": bytes(8),
            "DD": (0x00120000 if zigbee else 0x00010000).to_bytes(4, "big"),
        }
        if not zigbee:
            self.settings.pop("AI")
            self.settings.pop("OP")
        self.counters = EmulatorCounters()
        self.parser = xf.FrameParser(api_mode)
        self._air_pending = 0
        self._running = False
        self._stalled = False
        self._closed = False
        self._write_lock = threading.Lock()
        self._count_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self._port = os.ttyname(self._slave)

    # public ------------------------------------------------------------------------
    @property
    def port(self) -> str:
        """The pty slave path a driver opens."""
        return self._port

    @property
    def api_mode(self) -> int:
        return self.settings["AP"][0]

    def start(self) -> "XBeeModuleEmulator":
        """Attach to the air and start answering. Idempotent."""
        if self._closed:
            raise RuntimeError("emulator is closed")
        if self._thread is None:
            self._running = True
            self.air._attach(self)
            self._thread = threading.Thread(target=self._run, name=f"xbee-emu-{self.node_id}", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop answering, leave the air, close the pty. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._running = False
        self.air._detach(self)
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        with self._write_lock:
            for fd in (self._master, self._slave):
                try:
                    os.close(fd)
                except OSError:
                    pass

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    def inject_serial(self, raw: bytes) -> bool:
        """Write raw bytes to the serial side as if the module had sent them (fault injection).

        Returns False if they did not fit into the pty buffer.
        """
        with self._write_lock:
            if self._closed:
                return False
            try:
                return os.write(self._master, bytes(raw)) == len(raw)
            except OSError:
                return False

    def stall_serial(self, stalled: bool = True) -> None:
        """Stop (or resume) reading the serial side, as a module holding CTS off would:
        the pty fills up and the writer on the other side blocks (fault injection)."""
        self._stalled = bool(stalled)

    # serial side ---------------------------------------------------------------------
    def _speed_matches(self) -> bool:
        try:
            attrs = termios.tcgetattr(self._slave)
        except termios.error:
            return False
        return attrs[4] == self._speed and attrs[5] == self._speed

    def _run(self) -> None:
        while self._running:
            if self._stalled:
                time.sleep(0.01)
                continue
            try:
                ready, _, _ = select.select([self._master], [], [], 0.05)
                if not ready:
                    continue
                data = os.read(self._master, self._read_size())
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                break
            if not data:
                continue
            if self.pace_serial:  # the bytes arrive one byte time after another
                self._rx_free_at = max(self.air.clock(), self._rx_free_at) + len(data) * self._byte_time
                wait = self._rx_free_at - self.air.clock()
                if wait > 0:
                    time.sleep(wait)
            if not self._speed_matches():
                self.counters.wrong_baud_bytes += len(data)
                continue
            for fd in self.parser.feed(data):
                self.counters.frames_in += 1
                try:
                    self._handle(xf.decode(fd))
                except xf.FrameError:
                    self.counters.unsupported += 1

    def _read_size(self) -> int:
        """Bytes to take from the pty at once: about 2 ms of line time when paced."""
        if not self.pace_serial:
            return 4096
        return max(1, min(4096, int(0.002 / self._byte_time)))

    def _write(self, frame_data: bytes, on_written: Callable[[], None] | None = None) -> None:
        """Send a frame to the host; ``on_written`` once it is on the pty (not if it overflowed)."""
        raw = xf.build_frame(frame_data, self.api_mode)
        if self.pace_serial:  # on the pty when its last byte would have arrived, in order
            with self.air._cond:  # (re-entrant: the air's events run holding it)
                now = self.air.clock()
                backlog = max(0.0, self._tx_free_at - now) / self._byte_time  # bytes not yet sent
                if backlog + len(raw) > self.serial_buffer:
                    self.counters.write_overflow += 1
                    return
                self._tx_free_at = max(now, self._tx_free_at) + len(raw) * self._byte_time
                self.air._schedule(self._tx_free_at, lambda: self._write_raw(raw, on_written))
            return
        self._write_raw(raw, on_written)

    def _write_raw(self, raw: bytes, on_written: Callable[[], None] | None = None) -> bool:
        with self._write_lock:
            if self._closed:
                return False
            try:
                n = os.write(self._master, raw)
            except (BlockingIOError, OSError):
                n = 0
        if n < len(raw):  # the rest would have overflowed the receiver's UART buffer
            self.counters.write_overflow += 1
            return False
        if on_written is not None:
            on_written()
        return True

    def _handle(self, frame) -> None:
        if isinstance(frame, xf.ATCommand):
            self.counters.at_commands += 1
            self._at(frame)
        elif isinstance(frame, xf.TransmitRequest):
            ok_types = (xf.ZB_TRANSMIT_REQUEST,) if self.protocol == "zigbee" else (xf.TX64_REQUEST, xf.TX16_REQUEST)
            if frame.frame_type not in ok_types:
                self.counters.unsupported += 1
                return
            self.counters.tx_requests += 1
            if len(frame.data) > int.from_bytes(self.settings["NP"], "big"):
                self.air._later(self.response_delay, lambda: self._tx_status(frame, xf.TX_PAYLOAD_TOO_LARGE))
                return
            self.air._transmit(self, frame)
        else:
            self.counters.unsupported += 1

    def _at(self, cmd: xf.ATCommand) -> None:
        name = cmd.command.upper()
        new_ap = None
        if name in _NO_VALUE_OK:
            status, value = xf.AT_OK, b""
        elif name not in self.settings:
            status, value = xf.AT_INVALID_COMMAND, b""
        elif not cmd.parameter:
            status, value = xf.AT_OK, self.settings[name]
        elif name in _WRITABLE or (name == "MY" and self.protocol == "802.15.4"):
            status, value = xf.AT_OK, b""
            if name == "AP":
                if cmd.parameter[-1] not in (1, 2):
                    status = xf.AT_INVALID_PARAMETER
                else:
                    new_ap = cmd.parameter[-1]
            else:
                self.settings[name] = bytes(cmd.parameter)
                if name == "MY":
                    self.address16 = int.from_bytes(cmd.parameter[-2:], "big")
        else:
            status, value = xf.AT_INVALID_PARAMETER, b""
        response = xf.at_response(cmd.frame_id, name, status, value)

        def answer():
            self._write(response)
            if new_ap is not None:
                self.settings["AP"] = bytes((new_ap,))
                self.parser = xf.FrameParser(new_ap)

        self.air._later(self.response_delay, answer)

    # air side (called by XBeeAir) -----------------------------------------------------
    def _is_address(self, req: xf.TransmitRequest) -> bool:
        if req.frame_type == xf.TX16_REQUEST:
            return req.dest16 == self.address16
        return req.dest64 == self.address64

    def _tx_status(self, req: xf.TransmitRequest, status: int) -> None:
        with self._count_lock:  # called from the reader and from the air thread
            if status == xf.TX_SUCCESS:
                self.counters.tx_ok += 1
            else:
                self.counters.tx_failed += 1
        if req.frame_id == 0 or not self._running:
            return
        if req.frame_type == xf.ZB_TRANSMIT_REQUEST:
            dest16 = 0xFFFD if req.is_broadcast else (req.dest16 if req.dest16 is not None else xf.UNKNOWN16)
            self._write(xf.zigbee_transmit_status(req.frame_id, status, dest16=dest16))
        else:
            self._write(xf.tx_status_802(req.frame_id, status))

    def _receive(self, sender: "XBeeModuleEmulator", req: xf.TransmitRequest, rssi: int) -> None:
        if not self._running:
            return
        options = 0x02 if req.is_broadcast else 0x00
        if self.protocol == "zigbee":
            if not req.is_broadcast:
                options = 0x01
            fd = xf.zigbee_receive_packet(sender.address64, sender.address16, req.data, options)
        elif sender.address16 in (0xFFFE, 0xFFFF):
            fd = xf.rx64_packet(sender.address64, rssi, req.data, options)
        else:
            fd = xf.rx16_packet(sender.address16, rssi, req.data, options)
        self._write(fd, self._delivered)

    def _delivered(self) -> None:
        self.counters.rx_delivered += 1
