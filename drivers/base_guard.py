"""The base guard: a small process that owns the motor base's serial port and stops the
wheels when the control process goes silent, freezes or dies.

Why a process: a watchdog *thread* freezes with its process under ``SIGSTOP`` and dies with
it under ``SIGKILL``, and neither the iRobot Create OI nor the Kobuki firmware has a
command timeout of its own (a Drive Direct or a Base Control holds until the next one).
Robot bases that people deploy put that timeout below the control process (kobuki_node's
``cmd_vel_timeout``, the Crazyflie's emergency-stop watchdog, ArduPilot's loop-stall
disarm); here it is this process, started by ``qbot run`` for the run's lifetime.

Who does what::

    qbot run (control process)                      guard process (python -m drivers.base_guard)
    SpeedBase: torques -> set-points (robot model)  the base driver's SerialWheelLink:
    GuardLink: set-points  ---- socketpair ---->      protocol, ramp, command rate, STOP latch
               wheel speeds <---------------------    encoder feedback
                                                    timer: no set-point for ``timeout`` s
                                                    while the wheels move -> zero, held

The guard runs the same driver code as an unguarded base (``SpeedBase.open_link``), so the
protocol, the ramp and the latch of :mod:`drivers.base_model` are the ones under test.

Messages (one per packet of an ``AF_UNIX`` ``SOCK_SEQPACKET`` socketpair, so boundaries
are kept and either side sees the other's death as end-of-file; first byte the type):

======  ==========  ============================================================
type    direction   payload
======  ==========  ============================================================
``S``   to guard    ``<dd`` wheel linear speed set-points v_l, v_r (m/s)
``B``   to guard    ``<d`` brake (HOLD): to rest at this deceleration (m/s^2), zero held
``Z``   to guard    stop: zero at once, latched
``A``   to guard    re-arm after a timeout stop (the operator's restart)
``C``   to guard    close: zero, the base's shutdown bytes, release the port, exit
``R``   to client   JSON: the link opened (its ``info()``)
``E``   to client   UTF-8: the link could not be opened (the guard exits)
``F``   to client   ``<dddd`` measured v_l, v_r (m/s) over dt (s), and when it was sent
``I``   to client   JSON: the link's ``info()``, every 0.25 s
``H``   to client   ``<d`` alive: the guard's main loop ran at this time, every ``timeout / 4`` s (at most 0.05 s)
``T``   to client   ``<d`` the guard stopped the wheels after this many silent seconds
``L``   to client   UTF-8: the serial link failed (the guard exits)
======  ==========  ============================================================

Timing: the client sends a set-point at most every 5 ms (and at once when the wheels
start or stop), so a healthy loop refreshes the guard about 200 times a second; the guard
waits on the socket with a deadline at the timeout, so it acts within about a millisecond
of it. A timeout stop *latches*: set-points that come after it (a thawed loop finishing
the tick it was frozen in) are ignored and counted until the client re-arms the guard
(``A``), which ``qbot run`` does only on the operator's restart, after its own failsafe has
seen the stop (a STOP, cause ``loop_stall``). On end-of-file (the control process was killed or crashed) the guard commands
zero at once, keeps sending zero at the base's command rate for ``linger`` s, sends the
shutdown bytes and exits. The guard runs in its own session (a Ctrl-C meant for ``qbot
run`` does not reach it), ignores SIGINT and closes the base cleanly on SIGTERM.

Times in ``H`` and ``F`` are ``time.monotonic()`` (``CLOCK_MONOTONIC``, one clock for every
process of the machine). A guard that hangs (``SIGSTOP``, a deadlock of its main loop, starved
of the CPU) stops saying ``H``: the client's reader judges it hung when its socket is empty and
the newest ``H`` is ``timeout`` s old, or when a feedback ``F`` (sent by the guard's serial
reader thread, which may outlive a wedged main loop) was sent ``timeout`` s after the newest
``H`` before it (the socket is read in order, so a backlog never looks like silence). Then it
kills the guard (``SIGKILL`` ends a stopped process too, and the kernel releases the port),
opens the port itself and writes zero speed there (the driver's one zero command,
:meth:`~drivers.base_model.SerialWheelLink.write_zero`: the second path to the wheels) and
marks the link failed, so the run goes to STOP (``base_lost``, the event naming the hung
guard) and the runtime's reopening starts a new guard, which holds zero until the operator's
restart. A client that was itself starved reads the messages that queued meanwhile in order
and does not take a healthy guard for a hung one. ``close()`` watches the same way: a guard
that hangs while the run closes is killed and zero written within ``timeout`` too. If the guard process itself is killed, the base keeps its last command until
the control process sees the guard gone (end-of-file, a DeviceIOError on the next command)
and the runtime's failsafe handles a lost base; a replugged port comes back the same way.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time

from qbot_runtime.config.scenario import RobotModelSection
from qbot_runtime.device_url import DeviceURL, driver_class, parse_url
from qbot_runtime.errors import DeviceInitError, QbotError
from qbot_runtime.ports import Clock

from .base_model import SpeedBase, WheelLink

_SPEEDS = struct.Struct("<dd")
_FEEDBACK = struct.Struct("<dddd")
_ALIVE = struct.Struct("<d")
_SILENCE = struct.Struct("<d")
_DECEL = struct.Struct("<d")
_MAX_MSG = 65536
INFO_PERIOD = 0.25  #: s between two info snapshots the guard sends
MIN_INTERVAL = 0.005  #: s, the client's shortest interval between two set-points
ALIVE_MAX = 0.05  #: s, the longest interval between two messages of a healthy guard


def alive_period(timeout: float) -> float:
    """s between the guard's alive messages: four of them fit in the client's ``timeout``."""
    return min(ALIVE_MAX, timeout / 4.0)


def _json(obj) -> bytes:
    return json.dumps(obj, default=str).encode()


# ---- the control process's side ------------------------------------------------------------

class GuardLink(WheelLink):
    """A :class:`WheelLink` whose serial port is owned by a guard process.

    Parameters
    ----------
    url : str
        The base's URL (``kobuki:///dev/...``), opened by the guard with its own driver.
    timeout : float
        Seconds without a set-point, while the wheels move, after which the guard stops them.
    open_timeout : float
        Seconds to wait for the guard to open the base.
    where : str, optional
        Name in messages.
    linger : float
        Seconds the guard keeps sending zero after the control process is gone.
    write_zero : callable, optional
        The second path to the wheels: writes zero speed on the base's port from this
        process (called after a hung guard is killed); None: none.
    """

    def __init__(self, url: str, timeout: float, open_timeout: float, *, where: str | None = None,
                 linger: float = 0.5, python: str = sys.executable, write_zero=None):
        if not (math.isfinite(timeout) and timeout > 0):
            raise DeviceInitError(f"{url}: the guard's timeout {timeout!r} must be > 0")
        self.url, self.timeout, self.linger = url, float(timeout), float(linger)
        self.where = where or url
        self._io_error: str | None = None
        self._info: dict = {}
        self.sent = 0
        self.send_failures = 0
        self.guard_stops = 0
        self._last_send = -math.inf
        self._last_speeds = (0.0, 0.0)
        self._last_kind = b""
        self._write_zero = write_zero
        self.hung: str | None = None  #: what was done about a guard that stopped answering
        self.callback_errors = 0  #: messages whose handling raised (the reader carries on)
        self._alive_t = time.monotonic()  #: when the guard's main loop last said it ran (its H)
        self._closed = False
        self._lock = threading.Lock()
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self._sock = ours
        # -P: the current folder is not on the guard's import path (a drivers/ there must not shadow
        # the installed one); its output goes nowhere, its errors come over the socket (L, E)
        cmd = [python, "-P", "-m", "drivers.base_guard", "--fd", str(theirs.fileno()), "--timeout",
               repr(self.timeout), "--linger", repr(float(linger)), url]
        try:
            self.proc = subprocess.Popen(cmd, pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL,
                                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                         start_new_session=True)
        except OSError as exc:
            ours.close()
            raise DeviceInitError(f"{self.where}: cannot start the base guard: {exc}") from None
        finally:
            theirs.close()
        try:
            self._await_ready(open_timeout)
        except BaseException:
            self._kill()
            raise
        self._reader = threading.Thread(target=self._read_loop, name=f"{self.where} guard reader", daemon=True)
        self._reader.start()

    def _await_ready(self, open_timeout: float) -> None:
        deadline = time.monotonic() + open_timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise DeviceInitError(f"{self.where}: the base guard did not open the base within {open_timeout:g} s")
            ready, _, _ = select.select([self._sock], [], [], min(left, 0.1))
            if not ready:
                if self.proc.poll() is not None:
                    raise DeviceInitError(f"{self.where}: the base guard exited with status {self.proc.returncode} "
                                          "before opening the base")
                continue
            data = self._sock.recv(_MAX_MSG)
            if not data:
                self.proc.wait(timeout=2.0)
                raise DeviceInitError(f"{self.where}: the base guard exited with status {self.proc.returncode} "
                                      "before opening the base")
            kind, body = data[:1], data[1:]
            if kind == b"R":
                self._info = json.loads(body)
                self._alive_t = time.monotonic()
                return
            if kind == b"E":
                raise DeviceInitError(body.decode("utf-8", "replace"))

    # ---- WheelLink ------------------------------------------------------------------------
    @property
    def io_error(self) -> str | None:
        return self._io_error

    def set_speeds(self, v_l: float, v_r: float) -> None:
        now = time.monotonic()
        speeds = (float(v_l), float(v_r))
        moving, was = speeds != (0.0, 0.0), self._last_speeds != (0.0, 0.0)
        if now - self._last_send < MIN_INTERVAL and moving == was and self._last_kind == b"S":
            return
        self._last_speeds, self._last_send, self._last_kind = speeds, now, b"S"
        self._send(b"S" + _SPEEDS.pack(*speeds))

    def brake(self, decel: float) -> None:
        """HOLD: the guard's link brakes to rest (it ramps, so a frozen loop cannot stop the
        ramp; the guard's own timeout still stops the wheels if the loop stays silent)."""
        now = time.monotonic()
        if now - self._last_send < MIN_INTERVAL and self._last_kind == b"B":
            return
        self._last_send, self._last_kind = now, b"B"
        self._send(b"B" + _DECEL.pack(float(decel)))

    def stop(self) -> None:
        self._last_speeds, self._last_send, self._last_kind = (0.0, 0.0), time.monotonic(), b"Z"
        self._send(b"Z", wait=0.05)

    def rearm(self) -> None:
        """Release the guard's timeout latch (the operator's restart)."""
        self._send(b"A", wait=0.05)

    def info(self) -> dict:
        out = dict(self._info)
        out.update({"guard_pid": self.proc.pid, "guard_timeout": self.timeout, "guard_stops": self.guard_stops,
                    "sent_to_guard": self.sent, "send_failures": self.send_failures, "guard_hung": self.hung,
                    "io_error": self._io_error or out.get("io_error")})
        return out

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._send(b"C", wait=0.2, closing=True)
        if self._io_error is not None:  # C may not have gone: end-of-file makes the guard zero and exit
            try:
                self._sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        # its close (or its linger on end-of-file) and exit; a guard that hangs while closing (no H
        # for timeout: its reader thread still reads them) must not leave the wheels going
        deadline = time.monotonic() + self.linger + 1.0
        while True:
            try:
                self.proc.wait(timeout=0.02)
                break
            except subprocess.TimeoutExpired:
                pass
            now = time.monotonic()
            if now >= deadline or (self._io_error is None and now - self._alive_t >= self.timeout):
                self._kill_process()
                if self._write_zero is not None:
                    try:
                        self._write_zero()
                    except QbotError:
                        pass
                break
        reader = getattr(self, "_reader", None)
        if reader is not None and reader is not threading.current_thread():
            reader.join(timeout=1.0)
        self._sock.close()

    # ---- internals ------------------------------------------------------------------------
    def _send(self, data: bytes, wait: float = 0.0, closing: bool = False) -> None:
        if self._io_error is not None or (self._closed and not closing):
            return
        try:
            if wait > 0:
                ready = select.select([], [self._sock], [], wait)[1]
                if not ready:
                    raise BlockingIOError
            self._sock.send(data, socket.MSG_DONTWAIT)
            self.sent += 1
        except BlockingIOError:
            self.send_failures += 1  # the guard is not reading; its own timer covers this
        except (OSError, ValueError) as exc:  # ValueError: the socket was closed under us
            self._io_error = self._io_error or f"the base guard is gone ({getattr(exc, 'strerror', None) or exc})"

    def _read_loop(self) -> None:
        poll = alive_period(self.timeout)
        while True:
            try:
                ready = select.select([self._sock], [], [], poll)[0]
            except (OSError, ValueError):  # closed under us
                ready = [self._sock]
            if not ready:  # the socket is empty: judge the guard's silence
                silent = time.monotonic() - self._alive_t
                if silent >= self.timeout and not self._closed and self._io_error is None:
                    self._hung_guard(silent)
                    return
                continue
            try:
                data = self._sock.recv(_MAX_MSG)
            except OSError:
                data = b""
            if not data:
                if not self._closed:
                    code = self.proc.poll()
                    self._io_error = self._io_error or f"the base guard exited (status {code})"
                return
            kind, body = data[:1], data[1:]
            try:
                if not self._message(kind, body):
                    return
            except Exception:  # noqa: BLE001 - a callback's bug must not end the hang and end-of-file watch
                self.callback_errors += 1

    def _message(self, kind: bytes, body: bytes) -> bool:
        """One message from the guard; False when the reader must end (the guard judged hung)."""
        if kind == b"H" and len(body) == _ALIVE.size:
            self._alive_t = max(self._alive_t, _ALIVE.unpack(body)[0])
        elif kind == b"F" and len(body) == _FEEDBACK.size:
            v_l, v_r, dt, sent = _FEEDBACK.unpack(body)
            silent = sent - self._alive_t  # the guard's serial reader talks, its main loop does not
            if silent >= self.timeout and not self._closed and self._io_error is None:
                self._hung_guard(silent)
                return False
            callback = self.on_speeds
            if callback is not None:
                callback(v_l, v_r, dt)
        else:
            self._control_message(kind, body)
        return True

    def _control_message(self, kind: bytes, body: bytes) -> None:
        if kind == b"I":
            try:
                info = json.loads(body)
            except ValueError:
                return
            if not isinstance(info, dict):
                return
            self._info = info
            stalls = info.get("guard_stalls")
            if isinstance(stalls, int) and stalls > self.guard_stops:  # a T lost to a full buffer
                self._guard_stopped(stalls - self.guard_stops, "the guard stopped the wheels (reported late)")
        elif kind == b"T" and len(body) == _SILENCE.size:
            silent = _SILENCE.unpack(body)[0]
            self._guard_stopped(1, f"the guard stopped the wheels: no set-point for {silent:.3f} s")
        elif kind == b"L":
            self._io_error = body.decode("utf-8", "replace")

    def _hung_guard(self, silent: float) -> None:
        """The guard said nothing for ``silent`` s: kill it, write zero by the second path,
        and fail the link (the runtime's failsafe stops and a new guard is started)."""
        # said first, so the run's failsafe names this and not the socket the kill resets
        self._io_error = self._io_error or (f"the base guard hung: nothing from it for {silent:.3f} s; "
                                            "killed, zero written to the base directly")
        self._kill_process()
        done = "killed"
        if self._write_zero is not None:
            try:
                self._write_zero()
                done += ", zero written to the base directly"
            except QbotError as exc:
                done += f"; zero could not be written directly ({exc})"
        self.hung = f"the base guard hung ({silent:.3f} s silent): {done}"

    def _guard_stopped(self, n: int, reason: str) -> None:
        self.guard_stops += n
        self._last_speeds = (0.0, 0.0)
        callback = self.on_stopped
        if callback is not None:
            for _ in range(n):
                callback(reason)

    def _kill_process(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()  # SIGKILL: a stopped process dies too, and its port is released
            try:
                self.proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                pass

    def _kill(self) -> None:
        self._kill_process()
        try:
            self._sock.close()
        except OSError:
            pass


class GuardedBase(SpeedBase):
    """A speed base whose serial port is owned by a guard process (see the module docstring).

    ``GuardedBase.from_url(url, robot_model, clock, timeout=0.2)`` validates the URL with
    the base's own driver, starts the guard, and waits for it to open the base.
    """

    @classmethod
    def from_url(cls, url: DeviceURL, robot_model: RobotModelSection | None = None,
                 clock: Clock | None = None, *, timeout: float = 0.2, linger: float = 0.5) -> "GuardedBase":
        inner = driver_class("base", url.scheme)
        if not (isinstance(inner, type) and issubclass(inner, SpeedBase) and inner.link_class is not None):
            raise DeviceInitError(f"{url.text}: the {url.scheme}:// driver cannot run behind the base guard "
                                  "(set failsafe.guard: false to run it in-process)")
        options = inner.url_options(url)
        limits, follow = inner.settings(options)
        link_class = inner.link_class

        def write_zero() -> None:
            link_class.write_zero(url.path, options["baud"], url.text)

        link = GuardLink(url.text, timeout, open_timeout=options.get("timeout", 1.0) + 10.0,
                         where=url.text, linger=linger, write_zero=write_zero)
        return cls(link, robot_model if robot_model is not None else RobotModelSection(), clock, limits, follow)


# ---- the guard process ---------------------------------------------------------------------

class Guard:
    """The guard's loop around an open link (see the module docstring)."""

    def __init__(self, sock: socket.socket, link, timeout: float, linger: float = 0.5):
        self.sock, self.link, self.timeout, self.linger = sock, link, timeout, linger
        self.stalls = 0
        self.dropped = 0
        self.ignored = 0  #: set-points refused while latched after a timeout
        self.latched = False
        self._moving = False
        self._last = time.monotonic()
        self._terminate = False
        link.on_speeds = self._feedback

    def _send(self, data: bytes) -> None:
        try:
            self.sock.send(data, socket.MSG_DONTWAIT)
        except BlockingIOError:
            self.dropped += 1  # a frozen client: what it misses is stale anyway
        except OSError:
            pass

    def _feedback(self, v_l: float, v_r: float, dt: float) -> None:
        self._send(b"F" + _FEEDBACK.pack(v_l, v_r, dt, time.monotonic()))

    def terminate(self, *_args) -> None:
        self._terminate = True

    def serve(self) -> str:
        """Run until the client closes, goes away, or the link fails; returns which."""
        link, sock = self.link, self.sock
        sock.setblocking(False)
        next_info = next_alive = time.monotonic()
        alive = alive_period(self.timeout)
        while True:
            if self._terminate:
                link.close()
                return "terminated"
            if link.io_error is not None:
                self._send(b"L" + f"{link.where}: serial link failed: {link.io_error}".encode())
                link.close()
                return "link failed"
            now = time.monotonic()
            if now >= next_alive:  # this loop ran: what the client's hang watch counts
                self._send(b"H" + _ALIVE.pack(now))
                next_alive = now + alive
            if now >= next_info:
                info = dict(link.info())
                info.update(guard_stalls=self.stalls, guard_dropped=self.dropped, guard_ignored=self.ignored,
                            guard_latched=self.latched)
                self._send(b"I" + _json(info))
                next_info = now + INFO_PERIOD
            wait = min(next_info - now, next_alive - now)
            if self._moving:
                wait = min(wait, self._last + self.timeout - now)
            try:
                ready = select.select([sock], [], [], max(0.0, wait))[0]
            except InterruptedError:
                continue
            if ready:
                outcome = self._drain()
                if outcome:
                    return outcome
            now = time.monotonic()
            if self._moving and now - self._last >= self.timeout:
                link.stop()
                self._moving = False
                self.latched = True  # until the client re-arms: the run must see the stop first
                self.stalls += 1
                self._send(b"T" + _SILENCE.pack(now - self._last))

    def _drain(self) -> str | None:
        link = self.link
        while True:
            try:
                data = self.sock.recv(_MAX_MSG)
            except BlockingIOError:
                return None
            except OSError:
                data = b""
            if not data:  # the control process is gone: zero now, zero for a while, close
                link.stop()
                time.sleep(self.linger)
                link.close()
                return "client gone"
            kind = data[:1]
            self._last = time.monotonic()
            if kind == b"S" and len(data) == 1 + _SPEEDS.size:
                v_l, v_r = _SPEEDS.unpack_from(data, 1)
                if self.latched:
                    self.ignored += 1
                elif math.isfinite(v_l) and math.isfinite(v_r):
                    link.set_speeds(v_l, v_r)
                    self._moving = (v_l, v_r) != (0.0, 0.0)
                else:
                    link.stop()
                    self._moving = False
            elif kind == b"B" and len(data) == 1 + _DECEL.size:
                decel = _DECEL.unpack_from(data, 1)[0]
                if math.isfinite(decel) and decel > 0:
                    link.brake(decel)  # still "moving" until the client says more: its silence stops
                else:
                    link.stop()
                    self._moving = False
            elif kind == b"Z":
                link.stop()
                self._moving = False
            elif kind == b"A":
                self.latched = False
            elif kind == b"C":
                link.close()
                return "closed"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m drivers.base_guard",
                                     description="Own a motor base's serial port for qbot run; stop the wheels "
                                                 "when the control process goes silent (started by qbot run).")
    parser.add_argument("--fd", type=int, required=True, help="file descriptor of the socketpair end")
    parser.add_argument("--timeout", type=float, required=True, help="s without a set-point while moving")
    parser.add_argument("--linger", type=float, default=0.5, help="s of zero speed after the client is gone")
    parser.add_argument("url", help="the base's device URL")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sock = socket.socket(fileno=args.fd)
    try:
        url = parse_url(args.url)
        inner = driver_class("base", url.scheme)
        link = inner.open_link(url)
    except QbotError as exc:
        try:
            sock.send(b"E" + str(exc).encode())
        except OSError:
            pass
        return 2
    guard = Guard(sock, link, args.timeout, args.linger)
    signal.signal(signal.SIGTERM, guard.terminate)
    signal.signal(signal.SIGHUP, guard.terminate)
    try:
        info = dict(link.info())
        info["guard_pid"] = os.getpid()
        sock.send(b"R" + _json(info))
        outcome = guard.serve()
    except OSError:  # the client went away while we opened: nothing to serve
        outcome = "client gone"
    except Exception as exc:  # noqa: BLE001 - a bug here must still stop the wheels and say why
        try:
            sock.send(b"L" + f"{link.where}: the base guard failed: {type(exc).__name__}: {exc}".encode())
        except OSError:
            pass
        outcome = "link failed"
    finally:
        link.close()  # zero, the shutdown bytes, the port released (idempotent)
    return 3 if outcome == "link failed" else 0


if __name__ == "__main__":
    sys.exit(main())
