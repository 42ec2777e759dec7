"""The ``qbot station`` and ``qbot estop`` commands around :class:`~qbot_runtime.tools.station.Station`.

``qbot station CONFIG`` opens the station's radio and log and runs the station's loop
(100 passes a second) until ``q`` or Ctrl-C, drawing the team's table twice a second and
taking single keys when the terminal is interactive:

    a arm all    s start all (at now + start_delay)    h hold all    r restart all
    d disarm     e or space: E-STOP all                q quit (stops nobody)

``--start --duration S`` runs a trial unattended (scripts, ``qbot sil``): wait until every robot
is heard, ARM (every robot must accept), START, S seconds, STOP; the exit status says whether
every step was acknowledged. ``--estop-at S`` sends a STOP to all S seconds after the start.

``qbot estop CONFIG`` is the one-shot emergency stop from any shell. It first looks for the
running station: its control socket (``.qbot-station-<system id>.sock`` beside the station
file, a connected ``SOCK_SEQPACKET`` socket) and the record the station writes beside it
(``.qbot-station-<system id>.json``: its pid, uid, process start time and station file). It
asks that station to send STOP to all, and counts its answers, only when the process listening
on the socket is the recorded one (``SO_PEERCRED``: the recorded pid, our uid or root, and the
start time in ``/proc/<pid>/stat``, so a recycled pid does not pass). The station answers
"accepted" at once, then each robot's acknowledgement as it comes. Whenever the tool cannot be
sure (no station, no record, another process at the socket, no "accepted" within
:data:`ACCEPT_TIMEOUT`, or robots that did not acknowledge in time) it also opens the radio itself
and sends STOP as the station's system id (component 2: its own signing stream and session)
until every robot acknowledged it or ``--timeout`` passed. (A station on the same XBee holds its
serial port: then the tool says so; on a second radio, or over UDP, the robots hear the tool.)
It prints one line per outcome, counts only acknowledgements it can trust, and exits 0 only
when every robot acknowledged.

The path to the station is kept lean (no scenario parsed, no codec built, nothing beyond the
standard library): it reads the station file's ``system_id`` line only. The radio path loads
and checks the whole station file.
"""

from __future__ import annotations

import json
import os
import select
import socket
import struct
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from qbot_runtime.errors import ConfigError, QbotError

if TYPE_CHECKING:  # the estop path must not pay for these: each is imported where it is used
    from qbot_runtime.config.station_file import StationConfig
    from qbot_runtime.tools.station import Pending, Station

PERIOD = 0.01  #: s between two passes of the station's loop
ACCEPT_TIMEOUT = 0.5  #: s qbot estop waits for the running station to take its e-stop
IDLE_CLIENT = 10.0  #: s the station keeps a connection to its control socket that asks nothing


def control_path(cfg: StationConfig) -> Path:
    return socket_path(cfg.path, cfg.file.system_id)


def socket_path(station_file: str | Path, system_id: int) -> Path:
    """The control socket of the station of ``station_file`` (beside it)."""
    return Path(station_file).parent / f".qbot-station-{int(system_id)}.sock"


def record_path(sock_path: Path) -> Path:
    """The running station's record beside its control socket: who listens there."""
    return sock_path.with_suffix(".json")


def proc_start(pid: int) -> int | None:
    """The start time of process ``pid`` (clock ticks after boot, ``/proc/<pid>/stat`` field
    22), or None when there is no such process: with the pid, it names one process for good."""
    try:
        with open(f"/proc/{int(pid)}/stat", "rb") as fh:
            data = fh.read()
        return int(data[data.rindex(b")") + 2:].split()[19])  # the fields after the command name
    except (OSError, ValueError, IndexError):
        return None


_CRED = struct.Struct("3i")  # struct ucred: pid, uid, gid


def peer_cred(sock: socket.socket) -> tuple[int, int, int]:
    """(pid, uid, gid) of the process at the other end of a connected Unix socket."""
    return _CRED.unpack(sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _CRED.size))


def _trusted_uid(uid: int) -> bool:
    return uid == os.getuid() or uid == 0


def station_log_path(cfg: StationConfig, when: float | None = None) -> Path:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(time.time() if when is None else when))
    return cfg.resolve(cfg.file.log_dir) / f"station-{stamp}.mcap"


def open_log(path: Path, cfg: StationConfig):
    from qbot_runtime.logs.trial_log import TrialLog

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create the log folder: {exc.strerror or exc}", source=str(path.parent)) from None
    meta = {"station": {"config": cfg.path.read_text(encoding="utf-8"), "system_id": str(cfg.file.system_id),
                        "robots": json.dumps(cfg.robots), "scenario": cfg.scenario.name}}
    return TrialLog(path, metadata=meta)


class ControlSocket:
    """The station's local control socket: ``qbot estop`` connects, sends ``estop`` and reads
    "accepted", then each robot's acknowledgement as it comes, then the end ("done", or
    "still_sending" once ``command_timeout`` passed). Beside it, the station's record
    (:func:`record_path`) lets the tool check that the process listening is this station.
    Only our own user (or root) may connect: the socket is 0600 and every peer's uid is checked.
    """

    def __init__(self, path: Path, *, config: Path | None = None, robots=(), command_timeout: float = 3.0):
        self.path = path
        self.record = record_path(path)
        self.robots, self.command_timeout = list(robots), float(command_timeout)
        for old in (path, self.record):
            try:
                old.unlink()
            except FileNotFoundError:
                pass
            except OSError as exc:
                raise ConfigError(f"cannot use the control socket: {exc.strerror or exc}", source=str(old)) from None
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self.sock.bind(str(path))
            os.chmod(path, 0o600)  # only this user may stop the team from here (and peers are checked)
            self.sock.listen(16)
        except OSError as exc:
            self.sock.close()
            raise ConfigError(f"cannot use the control socket: {exc.strerror or exc}", source=str(path)) from None
        self.sock.setblocking(False)
        self.pid = os.getpid()
        self._mine = {path: _inode(path)}
        self._write_record(config)
        self._mine[self.record] = _inode(self.record)
        self.clients: list[_Client] = []
        self.refused = 0  #: connections from another user, closed unanswered

    def _write_record(self, config: Path | None) -> None:
        doc = {"pid": self.pid, "uid": os.getuid(), "start": proc_start(self.pid),
               "config": None if config is None else os.path.realpath(config), "socket": self.path.name,
               "robots": self.robots}
        tmp = self.record.with_name(f"{self.record.name}.{self.pid}.tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o600)
            with os.fdopen(fd, "w") as fh:
                json.dump(doc, fh)
            os.replace(tmp, self.record)  # whole or not at all: the tool never reads half a record
        except OSError as exc:
            self.sock.close()
            raise ConfigError(f"cannot write the station's record: {exc.strerror or exc}",
                              source=str(self.record)) from None

    def poll(self, station: Station) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            try:
                conn.setblocking(False)
                uid = peer_cred(conn)[1]
            except OSError:
                conn.close()
                continue
            if not _trusted_uid(uid):  # the file's mode says so too; this holds while it is created
                self.refused += 1
                conn.close()
                continue
            self.clients.append(_Client(conn))
        for c in list(self.clients):
            if not c.read(station, self):
                self.clients.remove(c)

    def send(self, client: _Client, doc: dict) -> bool:
        try:
            client.conn.send(json.dumps(doc).encode())
            return True
        except OSError:  # gone, or not reading: the STOP goes on regardless
            return False

    def close(self) -> None:
        for c in self.clients:
            c.conn.close()
        self.clients.clear()
        self.sock.close()
        for f, ino in self._mine.items():  # only our own: a station started after us has its own
            if ino is not None and _inode(f) == ino:
                try:
                    f.unlink()
                except OSError:
                    pass


def _inode(path: Path) -> tuple[int, int] | None:
    try:
        st = os.lstat(path)
        return st.st_dev, st.st_ino
    except OSError:
        return None


class _Client:
    """One ``qbot estop`` connected to the control socket."""

    def __init__(self, conn: socket.socket):
        self.conn = conn
        self.pending: Pending | None = None
        self.told = -1  #: acknowledgements the tool was told of
        self.overdue_told = False
        self.since = time.monotonic()

    def read(self, station: Station, control: ControlSocket) -> bool:
        """Serve the tool; False when its connection is over."""
        while self.pending is None:
            try:
                data = self.conn.recv(256)
            except (BlockingIOError, InterruptedError):
                if time.monotonic() - self.since > IDLE_CLIENT:  # connected and never asked: let it go
                    self.conn.close()
                    return False
                return True
            except OSError:
                self.conn.close()
                return False
            if not data:
                self.conn.close()
                return False
            if data.strip() != b"estop":
                continue
            p = self.pending = station.stop()
            if not control.send(self, {"accepted": True, "seq": p.cmd.seq, "pid": control.pid,
                                       "robots": sorted(station.robots), "sent_utc": p.issued_utc,
                                       "command_timeout": station.command_timeout}):
                self.conn.close()
                return False
        p = self.pending
        if len(p.acks) != self.told or p.done or (p.overdue and not self.overdue_told):
            self.told = len(p.acks)
            doc = {"seq": p.cmd.seq, "results": {str(k): v for k, v in p.results().items()}, "missing": p.missing,
                   "ended": sorted(p.ended), "copies": p.copies}
            if p.done:
                doc["done"] = True
            elif p.overdue and not self.overdue_told:
                self.overdue_told = True
                doc["still_sending"] = True
            if not control.send(self, doc) or p.done:
                self.conn.close()
                return False
        return True


# -- the terminal ------------------------------------------------------------------------------
def _fmt(v, spec: str, none: str = "-") -> str:
    if v is None:
        return none
    try:
        if isinstance(v, tuple):
            return ",".join(format(x, spec) if x == x else "nan" for x in v)
        return format(v, spec)
    except (TypeError, ValueError):
        return str(v)


def render_table(station: Station, now: float | None = None) -> str:
    """The team's table as text (one row per robot) and the newest notes."""
    now = station.clock() if now is None else now
    head = f"{'robot':>5} {'phase':<8} {'mode':<4} {'cause':<15} {'heard':>6} {'pose x,y,yaw':<18} " \
           f"{'estimate':<12} {'fre %':>6} {'events':>6} {'overr':>5} {'batt V':>6}"
    lines = [head]
    for row in station.table(now):
        heard = row["heard"]
        heard_s = "never" if heard is None else ("SILENT" if heard > station.cfg.file.robot_timeout else f"{heard:.1f}s")
        lines.append(f"{row['robot']:>5} {row['phase']:<8} {row['mode']:<4} {row['cause'][:15]:<15} {heard_s:>6} "
                     f"{_fmt(row['pose'], '.2f'):<18} {_fmt(row['estimate'], '.2f'):<12} {_fmt(row['fre'], '.2f'):>6} "
                     f"{_fmt(row['events'], 'd'):>6} {_fmt(row['overruns'], 'd'):>5} {_fmt(row['battery_v'], '.1f'):>6}")
    pending = [p for p in station.commands if not p.done]
    if pending:
        lines.append("waiting for acks: " + "; ".join(f"{p.cmd.describe()} from {p.missing}" for p in pending))
    for _, text in list(station.notes)[-4:]:
        lines.append(f"  {text}")
    return "\n".join(lines)


class Keys:
    """Single key presses from an interactive terminal (cbreak mode), restored on close."""

    def __init__(self, stream=sys.stdin):
        self.stream = stream
        self.saved = None
        try:
            import termios
            import tty

            if stream.isatty():
                fd = stream.fileno()
                self.saved = termios.tcgetattr(fd)
                tty.setcbreak(fd)
                attrs = termios.tcgetattr(fd)
                attrs[0] &= ~termios.IXON  # Ctrl-S must not freeze the output, and with it the heartbeat
                termios.tcsetattr(fd, termios.TCSADRAIN, attrs)
        except (ImportError, OSError, ValueError):
            self.saved = None

    @property
    def active(self) -> bool:
        return self.saved is not None

    def read(self) -> str:
        if not self.active:
            return ""
        out = ""
        while select.select([self.stream], [], [], 0)[0]:
            ch = os.read(self.stream.fileno(), 32).decode("utf-8", "ignore")
            if not ch:
                break
            out += ch
        return out

    def close(self) -> None:
        if self.saved is not None:
            import termios

            termios.tcsetattr(self.stream.fileno(), termios.TCSADRAIN, self.saved)
            self.saved = None


KEYMAP = {"a": "ARM", "s": "START", "h": "HOLD", "r": "RESTART", "d": "DISARM", "e": "STOP", " ": "STOP"}


def on_key(station: Station, ch: str) -> bool:
    """Act on one key; False to quit."""
    ch = ch.lower()
    if ch == "q":
        return False
    from qbot_runtime.comm.station_messages import Command

    c = Command[KEYMAP[ch]] if ch in KEYMAP else None
    if c is Command.START:
        station.start()
    elif c is not None:
        station.command(c)
    return True


# -- the unattended trial ----------------------------------------------------------------------
class TrialFailed(QbotError):
    exit_code = 1


def _wait(station: Station, done, timeout: float, tick=None) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        station.step()
        if tick is not None:
            tick()
        if done():
            return True
        time.sleep(PERIOD)
    return done()


def _refusals(p: Pending) -> str:
    from qbot_runtime.comm.station_messages import AckResult
    from qbot_runtime.runtime.station_link import cause_name

    bad = {r: a for r, a in p.acks.items() if a.result != AckResult.DONE}
    parts = [f"robot {r}: {AckResult(a.result)}{' (' + cause_name(a.cause) + ')' if a.cause else ''}"
             for r, a in sorted(bad.items())]
    if p.missing:
        parts.append(f"no answer from {', '.join(map(str, p.missing))}")
    return "; ".join(parts)


def run_trial(station: Station, duration: float, *, estop_at: float | None = None, heard_timeout: float = 60.0,
              tick=None, out=sys.stderr) -> dict:
    """Arm, start, run ``duration`` s, stop; raises TrialFailed naming the robots that did not follow."""
    from qbot_runtime.comm.station_messages import AckResult

    cfg = station.cfg.file
    if not _wait(station, station.all_heard, heard_timeout, tick):
        silent = [r for r, v in station.robots.items() if station.silent(v) or v.status is None]
        raise TrialFailed(f"robot{'s' if len(silent) > 1 else ''} {', '.join(map(str, silent))} not heard "
                          f"within {heard_timeout:g} s")
    for attempt in range(10):  # a robot may still be waiting for its first pose
        arm = station.arm()
        _wait(station, lambda: arm.done, cfg.command_timeout + 1.0, tick)
        if not arm.missing and all(a.result == AckResult.DONE for a in arm.acks.values()):
            break
        time.sleep(0.5)
    else:
        raise TrialFailed(f"ARM not accepted: {_refusals(arm)}")
    start = station.start()
    _wait(station, lambda: start.done, cfg.command_timeout + 1.0, tick)
    if start.missing or any(a.result != AckResult.DONE for a in start.acks.values()):
        why = _refusals(start)
        stop = station.stop()  # those that accepted would start at the time: stop them, and know it
        _wait(station, lambda: stop.done, cfg.command_timeout + 1.0, tick)
        raise TrialFailed(f"START not accepted: {why}; STOP sent to all"
                          + (f" (no answer from {', '.join(map(str, stop.missing))})" if stop.missing else ""))
    t0 = start.cmd.start_time
    print(f"qbot station: trial starts at {time.strftime('%H:%M:%S', time.gmtime(t0))}.{int(t0 % 1 * 1000):03d} UTC, "
          f"{duration:g} s", file=out, flush=True)
    estop = None
    while station.wall() < t0 + duration:
        station.step()
        if tick is not None:
            tick()
        if estop_at is not None and estop is None and station.wall() >= t0 + estop_at:
            estop = station.stop()
        time.sleep(PERIOD)
    end = station.stop()
    _wait(station, lambda: end.done and (estop is None or estop.done), cfg.command_timeout + 1.0, tick)
    station.trial_running = False
    return {"start_time": t0, "duration": duration, "arm_seq": arm.cmd.seq, "start_seq": start.cmd.seq,
            "estop_seq": None if estop is None else estop.cmd.seq, "end_seq": end.cmd.seq,
            "end_missing": end.missing, "estop_missing": [] if estop is None else estop.missing}


# -- the commands ------------------------------------------------------------------------------
def _open_radio(cfg: StationConfig):
    """The station's radio, reopened with back-off when it fails (an unplugged XBee)."""
    from qbot_runtime.device_url import open_device
    from qbot_runtime.runtime.reopen import wrap

    fs = cfg.scenario.failsafe
    opener = lambda: open_device("radio", cfg.file.radio)  # noqa: E731
    return wrap("radio", opener(), opener, backoff=fs.reopen_backoff, backoff_max=fs.reopen_max)


def _interrupt(*_):
    raise KeyboardInterrupt


def cmd_station(cfg: StationConfig, *, start: bool = False, duration: float | None = None,
                estop_at: float | None = None, web: int | None = None, log_path: Path | None = None,
                out=sys.stderr, web_origins=()) -> int:
    import signal

    previous = {}
    for sig in (signal.SIGTERM, signal.SIGHUP):  # like Ctrl-C: the terminal is restored, the log closed
        try:
            previous[sig] = signal.signal(sig, _interrupt)
        except (ValueError, OSError):  # not the main thread
            pass
    try:
        return _station(cfg, start, duration, estop_at, web, log_path, out, web_origins)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _station(cfg, start, duration, estop_at, web, log_path, out, web_origins=()) -> int:
    from qbot_runtime.tools.station import Station, station_codec

    log_path = Path(log_path) if log_path else station_log_path(cfg)
    codec = station_codec(cfg)
    log = open_log(log_path, cfg)
    radio = None
    control = None
    view = None
    keys = None
    try:
        radio = _open_radio(cfg)
        view = None
        if web is not None:
            from qbot_runtime.tools.live_view import LiveView

            view = LiveView(cfg, port=web, origins=web_origins)
        station = Station(cfg, radio, codec, log=log, on_message=None if view is None else view.on_message)
        if view is not None:
            view.attach(station)
            print(f"qbot station: live view on ws://127.0.0.1:{view.port} (Foxglove: open a connection, "
                  f"layout docs/foxglove-station-layout.json)", file=out, flush=True)
        control = ControlSocket(control_path(cfg), config=cfg.path, robots=cfg.robots,
                                command_timeout=cfg.file.command_timeout)
        print(f"qbot station: {len(cfg.robots)} robots, radio {cfg.file.radio}, log {log_path}", file=out, flush=True)

        def tick():
            control.poll(station)
            if view is not None:
                view.tick()

        if start:
            try:
                summary = run_trial(station, duration if duration is not None else cfg.scenario.sim.duration,
                                    estop_at=estop_at, tick=tick, out=out)
            except KeyboardInterrupt:  # an unattended trial interrupted: the team stops with it
                stop = station.stop()
                _wait(station, lambda: stop.done, cfg.file.command_timeout + 1.0, tick)
                raise
            print(json.dumps({"station": summary, "notes": [t for _, t in station.notes]}), flush=True)
            return 0
        keys = Keys()
        if not keys.active:
            print("qbot station: not an interactive terminal: keys off (qbot estop stops the team)", file=out)
        print("keys: a arm  s start  h hold  r restart  d disarm  e/space E-STOP  q quit", file=out, flush=True)
        next_draw = 0.0
        end = None if duration is None else time.monotonic() + duration
        while end is None or time.monotonic() < end:
            station.step()
            tick()
            for ch in keys.read():
                if not on_key(station, ch):
                    return 0
            now = time.monotonic()
            if now >= next_draw:
                next_draw = now + 0.5
                text = render_table(station)
                if keys.active:
                    print("\033[H\033[J" + text, file=out, flush=True)
                else:
                    print(text + "\n", file=out, flush=True)
            time.sleep(PERIOD)
        return 0
    except KeyboardInterrupt:
        return 130
    finally:
        if keys is not None:
            keys.close()
        if control is not None:
            control.close()
        if view is not None:
            view.close()
        if radio is not None:
            try:
                radio.close()
            except Exception:  # noqa: BLE001
                pass
        log.close()


# -- qbot estop -------------------------------------------------------------------------------
def peek_system_id(path: str | Path) -> int | None:
    """The station file's ``system_id`` without a YAML parser (the estop path stays lean): the
    value of its one top-level ``system_id:`` line, 250 (the default) when a plain block mapping
    has none, None when the file is not that simple (the caller parses it fully)."""
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read(1 << 16)
    except (OSError, UnicodeDecodeError):
        return None
    found = []
    for line in text.splitlines():
        body = line.split(" #", 1)[0].rstrip()
        if not body or body.lstrip().startswith("#") or line[0] in " \t-":
            continue  # blank, comment, nested value or list item
        if body == "---":  # the document's start
            continue
        name, colon, value = body.partition(":")
        if not colon or not name.replace("_", "a").isalnum():
            return None  # a flow mapping, a quoted key, an anchor...: not for this reader
        if name == "system_id":
            found.append(value.strip())
    if not found:
        return 250
    if len(found) == 1 and found[0].isdigit() and found[0].isascii():
        return int(found[0])
    return None


class _Outcome:
    """What ``qbot estop`` knows for sure: acknowledgements it can trust, from either path."""

    def __init__(self, robots=None):
        self.robots: list[int] | None = None if robots is None else sorted(robots)
        self.results: dict[int, str] = {}
        self.ended: set[int] = set()
        self.steps: list[dict] = []

    def merge(self, results: dict) -> None:
        for k, v in results.items():
            if self.results.get(int(k)) != "done":
                self.results[int(k)] = v

    @property
    def missing(self) -> list[int]:
        return sorted(r for r in (self.robots or []) if self.results.get(r) != "done")

    @property
    def ok(self) -> bool:
        return self.robots is not None and not self.missing


def _ids(ids) -> str:
    ids = sorted(ids)
    return ("robot " if len(ids) == 1 else "robots ") + ", ".join(map(str, ids))


def _describe(results: dict[int, str], robots: list[int], ended=(), after: float | None = None) -> str:
    done = [r for r in robots if results.get(r) == "done"]
    other = {r: v for r, v in results.items() if v != "done" and r in robots}
    ended = [r for r in robots if r in set(ended) and r not in results]
    silent = [r for r in robots if r not in results and r not in ended]
    if done and not other and not ended and not silent:
        return f"STOP acknowledged by every robot ({', '.join(map(str, done))})" + \
            ("" if after is None else f" in {after:.3f} s")
    parts = []
    if done:
        parts.append(f"acknowledged by {_ids(done)}")
    parts += [f"robot {r} answered {v}" for r, v in sorted(other.items())]
    if ended:
        parts.append(f"{_ids(ended)}: run ended, no acknowledgement")
    if silent:
        parts.append(f"NO ANSWER from {_ids(silent)}" + ("" if after is None else f" after {after:.1f} s"))
    return "; ".join(parts)


def _ask_station(sock_path: Path, station_file: Path, timeout: float | None, outcome: _Outcome, say) -> bool:
    """Through the running station. True when it was verified and took the STOP (its
    acknowledgements are in ``outcome``); False when the radio must be used."""
    if not os.path.lexists(sock_path):
        say(f"no station runs for {station_file} (no control socket {sock_path.name})")
        return False
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        sock.settimeout(ACCEPT_TIMEOUT)
        try:
            sock.connect(str(sock_path))
        except (ConnectionRefusedError, FileNotFoundError):
            say(f"no station listens at {sock_path.name} (a file left by a station that ended)")
            return False
        except TimeoutError:
            say(f"the station's socket {sock_path.name} took no connection within {ACCEPT_TIMEOUT:g} s: is it hung?")
            return False
        except OSError as exc:
            say(f"{sock_path.name} is not a station's control socket ({exc.strerror or exc})")
            return False
        why = _untrusted(sock, sock_path, station_file)
        if why is not None:
            try:
                pid, uid, _ = peer_cred(sock)
            except OSError:
                pid, uid = None, None
            if uid is not None and _trusted_uid(uid):  # one of ours, maybe a station we cannot verify: asked, never believed
                try:
                    sock.send(b"estop")
                except OSError:
                    pass
            say(f"cannot trust {sock_path.name}: {why}; its answers are not counted")
            outcome.steps.append({"path": "station", "verified": False, "pid": pid, "uid": uid, "reason": why})
            return False
        pid = peer_cred(sock)[0]
        t0, asked_utc = time.monotonic(), time.time()
        sock.send(b"estop")
        try:
            accepted = json.loads(sock.recv(4096).decode())
        except (OSError, ValueError):
            accepted = {}
        if not accepted.get("accepted"):
            say(f"the station (pid {pid}) did not take the e-stop within {ACCEPT_TIMEOUT:g} s: is it hung?")
            outcome.steps.append({"path": "station", "verified": True, "pid": pid, "accepted": False})
            return False
        robots = sorted(int(r) for r in accepted.get("robots", []))
        outcome.robots = robots
        wait = float(accepted.get("command_timeout", 3.0)) if timeout is None else timeout
        step = {"path": "station", "verified": True, "pid": pid, "accepted": True, "seq": accepted.get("seq"),
                "asked_utc": asked_utc, "sent_utc": accepted.get("sent_utc")}
        outcome.steps.append(step)
        end = t0 + wait
        results, ended, last = {}, [], None
        while True:
            left = end - time.monotonic()
            if left <= 0:
                break
            sock.settimeout(left)
            try:
                data = sock.recv(65536)
            except (TimeoutError, socket.timeout):
                break
            except OSError:
                data = b""
            if not data:
                say(f"the station (pid {pid}) went away before every robot answered")
                break
            try:
                last = json.loads(data.decode())
            except ValueError:
                continue
            results = {int(k): v for k, v in last.get("results", {}).items()}
            ended = last.get("ended", [])
            if last.get("done"):
                break
        outcome.merge(results)
        outcome.ended |= set(ended)
        step.update(results={str(k): v for k, v in sorted(results.items())}, ended=sorted(ended),
                    copies=None if last is None else last.get("copies"))
        say(f"through the station (pid {pid}): "
            + _describe(results, robots, ended, time.monotonic() - t0 if results and outcome.ok else wait))
        return True
    finally:
        sock.close()


def _untrusted(sock: socket.socket, sock_path: Path, station_file: Path) -> str | None:
    """Why the process listening on ``sock`` is not surely the station of ``station_file`` (None: it is)."""
    try:
        pid, uid, _ = peer_cred(sock)
    except OSError as exc:
        return f"cannot read who listens ({exc.strerror or exc})"
    if not _trusted_uid(uid):
        return f"it is held by uid {uid}, neither you nor root"
    rec = record_path(sock_path)
    try:
        fd = os.open(rec, os.O_RDONLY | os.O_NOFOLLOW)
    except FileNotFoundError:
        return f"no station record ({rec.name}) says who should listen there"
    except OSError as exc:
        return f"cannot read the station record {rec.name} ({exc.strerror or exc})"
    with os.fdopen(fd, encoding="utf-8") as fh:
        st = os.fstat(fh.fileno())
        if not _trusted_uid(st.st_uid) or st.st_mode & 0o022:
            return f"the station record {rec.name} is not yours alone (uid {st.st_uid}, mode {st.st_mode & 0o777:o})"
        try:
            doc = json.load(fh)
            want_pid, want_start, want_uid = int(doc["pid"]), doc["start"], int(doc["uid"])
            want_config = doc["config"]
        except (ValueError, KeyError, TypeError):
            return f"the station record {rec.name} is not one"
    if pid != want_pid:
        return f"pid {pid} listens there, the station recorded pid {want_pid}"
    if uid != want_uid:
        return f"pid {pid} runs as uid {uid}, the station recorded uid {want_uid}"
    start = proc_start(pid)
    if want_start is None or start != want_start:
        return f"pid {pid} is not the process that recorded itself (it started at another time)"
    if want_config != os.path.realpath(station_file):
        return f"the station there runs {want_config}"
    return None


def cmd_estop(station_file: str | Path, *, timeout: float | None = None, out=sys.stdout, as_json: bool = False) -> int:
    """STOP to all: through the running station when it is surely the station, and else (or for
    the robots it did not get an answer from) over the radio itself. 0 when every robot acknowledged."""
    station_file = Path(station_file)
    outcome = _Outcome()
    lines = sys.stderr if as_json else out

    def say(text: str) -> None:
        print(f"qbot estop: {text}", file=lines, flush=True)

    tried = None
    sid = peek_system_id(station_file)
    if sid is not None:
        tried = socket_path(station_file, sid)
        _ask_station(tried, station_file, timeout, outcome, say)
    if not outcome.ok:
        _radio_estop(station_file, tried, timeout, outcome, say)
    if as_json:
        print(json.dumps({"ok": outcome.ok, "robots": outcome.robots,
                          "results": {str(k): v for k, v in sorted(outcome.results.items())},
                          "missing": outcome.missing, "steps": outcome.steps}), file=out, flush=True)
    return 0 if outcome.ok else 1


def _radio_estop(station_file: Path, tried: Path | None, timeout: float | None, outcome: _Outcome, say) -> None:
    """STOP over the radio as the station's id (component 2), to the robots not yet acknowledged."""
    from qbot_runtime.config.station_file import load_station_config

    cfg = load_station_config(station_file)  # every check of the station file: this path is on its own
    path = control_path(cfg)
    if path != tried:  # the lean reader could not tell the system id: the station, now we know where
        if _ask_station(path, station_file, timeout, outcome, say) and outcome.ok:
            return
    if outcome.robots is None:
        outcome.robots = sorted(cfg.robots)
    targets = [r for r in cfg.robots if outcome.results.get(r) != "done"]
    from qbot_runtime.device_url import open_device
    from qbot_runtime.tools.station import ESTOP_COMPONENT, Station, station_codec

    timeout = cfg.file.command_timeout if timeout is None else timeout
    codec = station_codec(cfg, component_id=ESTOP_COMPONENT)
    try:
        radio = open_device("radio", cfg.file.radio)
    except (QbotError, OSError) as exc:
        took = any(s.get("path") == "station" and s.get("accepted") for s in outcome.steps)
        asked = any(s.get("path") == "station" for s in outcome.steps)
        say(f"cannot open the radio {cfg.file.radio} to send STOP myself: {exc}"
            + (" (the station holds its port: it goes on sending STOP to every robot that did not answer)" if took
               else " (a station holds its port? it was asked to stop the team and did not confirm)" if asked
               else " (does a station, hung or not, hold its port?)"))
        outcome.steps.append({"path": "radio", "opened": False, "error": str(exc)})
        return
    try:
        station = Station(cfg, radio, codec, heartbeat=False, command_timeout=timeout)
        t0 = time.monotonic()
        p = station.stop(None if len(targets) == len(cfg.robots) else targets)
        sent_utc = p.issued_utc
        _wait(station, lambda: p.done, timeout)
        after = time.monotonic() - t0
    finally:
        radio.close()
    results = p.results()
    outcome.merge(results)
    outcome.ended |= set(p.ended)
    outcome.steps.append({"path": "radio", "opened": True, "seq": p.cmd.seq, "sent_utc": sent_utc,
                          "targets": targets, "results": {str(k): v for k, v in results.items()},
                          "ended": sorted(p.ended), "copies": p.copies})
    say(f"on the radio ({cfg.file.radio}), as the station's id {cfg.file.system_id}: "
        + _describe(results, targets, p.ended, after if not p.missing else timeout))
