"""The ``qbot station`` and ``qbot estop`` commands around :class:`~qbot_runtime.tools.station.Station`.

``qbot station CONFIG`` opens the station's radio and log and runs the station's loop
(100 passes a second) until ``q`` or Ctrl-C, drawing the team's table twice a second and
taking single keys when the terminal is interactive:

    a arm all    s start all (at now + start_delay)    h hold all    r restart all
    d disarm     e or space: E-STOP all                q quit (stops nobody)

``--start --duration S`` runs a trial unattended (scripts, ``qbot sil``): wait until every robot
is heard, ARM (every robot must accept), START, S seconds, STOP; the exit status says whether
every step was acknowledged. ``--estop-at S`` sends a STOP to all S seconds after the start.

``qbot estop CONFIG`` is the one-shot emergency stop from any shell: it asks the running
station through its control socket (``.qbot-station-<system id>.sock`` beside the station
file) to send STOP to all; the station answers "accepted" at once and the result when every
robot answered (or when ``command_timeout`` passed, while it goes on sending). When no station
answers within :data:`ACCEPT_TIMEOUT` (none runs, or it hangs), the tool opens the radio itself
and sends STOP to all as the station's system id (component 2: its own signing stream and
session) until every robot acknowledged it or ``--timeout`` passed. (A hung station on the same
XBee holds its serial port; on a second radio, or over UDP, the robots hear the tool.)
"""

from __future__ import annotations

import json
import os
import select
import socket
import sys
import time
from pathlib import Path

from qbot_runtime.comm.station_messages import AckResult, Command
from qbot_runtime.config.station_file import StationConfig
from qbot_runtime.device_url import open_device
from qbot_runtime.errors import ConfigError, QbotError
from qbot_runtime.runtime.station_link import cause_name
from qbot_runtime.tools.station import ESTOP_COMPONENT, Pending, Station, station_codec

PERIOD = 0.01  #: s between two passes of the station's loop
ACCEPT_TIMEOUT = 0.5  #: s qbot estop waits for the running station to take its e-stop


def control_path(cfg: StationConfig) -> Path:
    return cfg.path.parent / f".qbot-station-{cfg.file.system_id}.sock"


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
    """The station's local control socket: ``qbot estop`` sends ``estop`` and gets the result."""

    def __init__(self, path: Path):
        self.path = path
        try:
            path.unlink()
        except FileNotFoundError:
            pass
        except OSError as exc:
            raise ConfigError(f"cannot use the control socket: {exc.strerror or exc}", source=str(path)) from None
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        os.chmod(path, 0o600)  # only this user may stop the team from here
        self.sock.setblocking(False)
        self.waiting: list[tuple[Pending, str]] = []
        self.told_overdue: set[int] = set()  #: STOPs whose tool was told that a robot is still silent

    def poll(self, station: Station) -> None:
        while True:
            try:
                data, peer = self.sock.recvfrom(256)
            except (BlockingIOError, InterruptedError):
                break
            if data.strip() == b"estop" and peer:
                p = station.stop()
                self.waiting.append((p, peer))
                self._reply(peer, {"accepted": True, "seq": p.cmd.seq})  # at once: the tool knows we live
        for item in list(self.waiting):
            p, peer = item
            if p.done:
                self.waiting.remove(item)
                self._reply(peer, {"seq": p.cmd.seq, "results": {str(k): v for k, v in p.results().items()},
                                   "missing": p.missing, "copies": p.copies})
            elif p.overdue and p.cmd.seq not in self.told_overdue:  # a silent robot: say so, keep sending
                self.told_overdue.add(p.cmd.seq)
                self._reply(peer, {"seq": p.cmd.seq, "results": {str(k): v for k, v in p.results().items()},
                                   "missing": p.missing, "copies": p.copies, "still_sending": True})

    def _reply(self, peer, doc: dict) -> None:
        try:
            self.sock.sendto(json.dumps(doc).encode(), peer)
        except OSError:
            pass

    def close(self) -> None:
        self.sock.close()
        try:
            self.path.unlink()
        except OSError:
            pass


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


KEYMAP = {"a": Command.ARM, "s": Command.START, "h": Command.HOLD, "r": Command.RESTART, "d": Command.DISARM,
          "e": Command.STOP, " ": Command.STOP}


def on_key(station: Station, ch: str) -> bool:
    """Act on one key; False to quit."""
    ch = ch.lower()
    if ch == "q":
        return False
    c = KEYMAP.get(ch)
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
    bad = {r: a for r, a in p.acks.items() if a.result != AckResult.DONE}
    parts = [f"robot {r}: {AckResult(a.result)}{' (' + cause_name(a.cause) + ')' if a.cause else ''}"
             for r, a in sorted(bad.items())]
    if p.missing:
        parts.append(f"no answer from {', '.join(map(str, p.missing))}")
    return "; ".join(parts)


def run_trial(station: Station, duration: float, *, estop_at: float | None = None, heard_timeout: float = 60.0,
              tick=None, out=sys.stderr) -> dict:
    """Arm, start, run ``duration`` s, stop; raises TrialFailed naming the robots that did not follow."""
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
    from qbot_runtime.runtime.reopen import wrap

    fs = cfg.scenario.failsafe
    opener = lambda: open_device("radio", cfg.file.radio)  # noqa: E731
    return wrap("radio", opener(), opener, backoff=fs.reopen_backoff, backoff_max=fs.reopen_max)


def _interrupt(*_):
    raise KeyboardInterrupt


def cmd_station(cfg: StationConfig, *, start: bool = False, duration: float | None = None,
                estop_at: float | None = None, web: int | None = None, log_path: Path | None = None,
                out=sys.stderr) -> int:
    import signal

    previous = {}
    for sig in (signal.SIGTERM, signal.SIGHUP):  # like Ctrl-C: the terminal is restored, the log closed
        try:
            previous[sig] = signal.signal(sig, _interrupt)
        except (ValueError, OSError):  # not the main thread
            pass
    try:
        return _station(cfg, start, duration, estop_at, web, log_path, out)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _station(cfg, start, duration, estop_at, web, log_path, out) -> int:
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

            view = LiveView(cfg, port=web)
        station = Station(cfg, radio, codec, log=log, on_message=None if view is None else view.on_message)
        if view is not None:
            view.attach(station)
            print(f"qbot station: live view on ws://127.0.0.1:{view.port} (Foxglove: open a connection, "
                  f"layout docs/foxglove-station-layout.json)", file=out, flush=True)
        control = ControlSocket(control_path(cfg))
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


def cmd_estop(cfg: StationConfig, *, timeout: float | None = None, out=sys.stdout) -> int:
    """STOP to all: through the running station, else over the radio directly. 0 when every robot acknowledged."""
    timeout = cfg.file.command_timeout if timeout is None else timeout
    path = control_path(cfg)
    if path.exists():
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        me = path.with_name(f".qbot-estop-{os.getpid()}.sock")
        try:
            sock.bind(str(me))
            sock.settimeout(ACCEPT_TIMEOUT)  # a live station says "accepted" at once; a hung one does not
            sock.sendto(b"estop", str(path))
            accepted = json.loads(sock.recv(4096).decode())
            if accepted.get("accepted"):
                sock.settimeout(timeout + 2.0)
                reply = json.loads(sock.recv(4096).decode())
                print(json.dumps({"via": "station", **reply}), file=out, flush=True)
                return 0 if not reply["missing"] else 1
        except (OSError, ValueError):
            pass  # no station behind the socket (a stale file, a hung station): speak over the radio
        finally:
            sock.close()
            try:
                me.unlink()
            except OSError:
                pass
    radio = open_device("radio", cfg.file.radio)
    try:
        station = Station(cfg, radio, station_codec(cfg, component_id=ESTOP_COMPONENT), heartbeat=False,
                          command_timeout=timeout)
        p = station.stop()
        _wait(station, lambda: p.done, timeout + 0.5)
        print(json.dumps({"via": "radio", "seq": p.cmd.seq, "results": {str(k): v for k, v in p.results().items()},
                          "missing": p.missing, "copies": p.copies}), file=out, flush=True)
        return 0 if not p.missing else 1
    finally:
        radio.close()
