"""``qbot station``: the team layer on the lab laptop (docs/design.md section 10).

:class:`Station` speaks the station side of the protocol over one radio (XBee or UDP), with
the project's codec, signed with the station key:

- a heartbeat (QBOT_STATION_HEARTBEAT) at ``heartbeat_rate``; robots act on its loss;
- commands (QBOT_COMMAND: arm, start at a time, hold, stop, restart, disarm; to all robots or
  a set of ids), each sent at once and then every ``resend_interval`` until every addressed
  robot acknowledged it, or ``command_timeout`` says which did not;
- what it hears: each robot's QBOT_STATUS / QBOT_INFO, its acks, and the state broadcasts
  (QBOT_STATE) that the event trigger sends, which is how the station sees each event as it
  happens.

Everything it sends and hears goes into its own MCAP log (wall-clock log times, like the
robots'): ``/station/command`` (issued, every copy sent, done or timed out), ``/station/ack``,
``/station/heartbeat`` (once a second), ``/robot<ID>/status``, ``/robot<ID>/info`` and
``/robot<ID>/state``. :meth:`Station.step` is one pass of its loop; it never blocks. A listener
(``on_message(kind, robot, message)``) sees everything too: the live view uses it.

Sessions: a station's session is a random 32-bit number drawn from the operating system when
it starts (an identity, not a simulation draw), so two stations, or a station and ``qbot
estop``, never share one; a robot carries out each (session, seq, command) once. ``qbot
estop`` speaks as the same system id with its own component id (2), so its signing stream
is its own too.

A STOP is never given up: it is resent until every addressed robot acknowledged it (or its
run ended), and after ``command_timeout`` the station says which robots have not. A STOP to
all also sets the heartbeat's e-stop bit until the next RESTART, so a robot that missed every
copy stops at the first heartbeat it hears. A START is not resent after its start time (a
robot refuses a late START anyway).
"""

from __future__ import annotations

import hmac
import math
import os
import time
from collections import deque
from dataclasses import dataclass, field

from qbot_runtime.comm.mavlink_codec import MavlinkCodec, load_key
from qbot_runtime.comm.packets import StateMessage
from qbot_runtime.comm.station_messages import (AckResult, Command, CommandAck, MODES, Phase, RobotInfo,
                                                RobotStatus, StationCommand, StationHeartbeat)
from qbot_runtime.config.station_file import StationConfig
from qbot_runtime.errors import ConfigError, PacketError, QbotError
from qbot_runtime.runtime.station_link import ESTOP_BIT, cause_name

ESTOP_COMPONENT = 2


@dataclass
class RobotView:
    """What the station knows of one robot."""

    id: int
    status: RobotStatus | None = None
    info: RobotInfo | None = None
    last_heard: float | None = None  #: station clock
    state: StateMessage | None = None  #: newest state broadcast heard
    broadcasts: int = 0
    path: deque = field(default_factory=lambda: deque(maxlen=2000))

    @property
    def ended(self) -> bool:
        return self.status is not None and self.status.phase == Phase.ENDED

    @property
    def mode(self) -> str:
        if self.status is None:
            return "?"
        return MODES[self.status.mode] if 0 <= self.status.mode < len(MODES) else str(self.status.mode)

    @property
    def phase(self) -> str:
        if self.status is None:
            return "?"
        try:
            return str(Phase(self.status.phase))
        except ValueError:
            return str(self.status.phase)

    @property
    def cause(self) -> str | None:
        return None if self.status is None else cause_name(self.status.cause)


@dataclass
class Pending:
    """A command and who has acknowledged it."""

    cmd: StationCommand
    robots: frozenset
    issued: float  #: station clock
    issued_utc: float
    acks: dict = field(default_factory=dict)  #: robot -> first CommandAck
    copies: int = 0
    next_send: float = 0.0
    finished: float | None = None
    timed_out: bool = False
    overdue: bool = False  #: a STOP still unanswered after command_timeout (it is still sent)
    ended: frozenset = frozenset()  #: addressed robots whose run ended before they acknowledged

    @property
    def missing(self) -> list[int]:
        return sorted(self.robots - set(self.acks))

    @property
    def done(self) -> bool:
        return self.finished is not None

    def results(self) -> dict[int, str]:
        return {r: str(AckResult(a.result)) if a.result in AckResult._value2member_map_ else str(a.result)
                for r, a in sorted(self.acks.items())}


def station_codec(cfg: StationConfig, component_id: int = 1) -> MavlinkCodec:
    """The station's codec: signs with the station key, verifies the robots with the team key."""
    sf = cfg.file
    team_key = load_key(cfg.resolve(sf.team_key_file)) if sf.team_key_file else None
    own = load_key(cfg.resolve(sf.key_file))
    if team_key is not None and hmac.compare_digest(own, team_key):
        raise ConfigError("the station key is the team key: make one apart (robots refuse it)",
                          source=str(cfg.resolve(sf.key_file)), key="key_file")
    robots = cfg.robots
    return MavlinkCodec(sf.system_id, key=own, link_id=sf.link_id, allow_unsigned=sf.allow_unsigned,
                        max_age_s=sf.max_age, team=robots, component_id=component_id,
                        station_id=sf.system_id,
                        sender_keys={r: team_key for r in robots} if team_key is not None else None)


class Station:
    """The station's protocol over an open radio (see the module docstring)."""

    def __init__(self, cfg: StationConfig, radio, codec: MavlinkCodec | None = None, *, log=None,
                 clock=time.monotonic, wall=time.time, session: int | None = None, heartbeat: bool = True,
                 on_message=None, command_timeout: float | None = None):
        self.cfg, self.radio = cfg, radio
        self.codec = codec if codec is not None else station_codec(cfg)
        self.sid = cfg.file.system_id
        self.log, self.clock, self.wall = log, clock, wall
        self.session = (int.from_bytes(os.urandom(4), "little") or 1) if session is None else int(session)
        self.estop_in_force = False  #: a STOP to all was issued and no RESTART since (the heartbeat says so)
        self.callback_errors = 0
        self.heartbeat = heartbeat
        self.command_timeout = cfg.file.command_timeout if command_timeout is None else float(command_timeout)
        self.on_message = on_message
        self.robots = {rid: RobotView(rid) for rid in cfg.robots}
        self.seq = 0
        self.commands: list[Pending] = []
        self.trial_running = False
        self.heartbeats = 0
        self.bad_frames = 0
        self.unsent = 0
        self.notes: deque = deque(maxlen=200)  #: (station time, text): what the operator should read
        self.note_count = 0  #: notes so far (the deque keeps the newest)
        self._next_heartbeat = -math.inf
        self._next_hb_log = -math.inf
        self._ack_time: dict[tuple[int, int], float] = {}  # (seq, robot) -> station time of its first ack
        self._radio_note = -math.inf

    # -- sending -------------------------------------------------------------------------
    def _send(self, msg) -> bool:
        try:
            self.radio.send(self.codec.encode(msg))
            return True
        except QbotError:
            self.unsent += 1
            return False

    def command(self, command: Command, targets=None, start_time: float = 0.0) -> Pending:
        """Issue a command (sent at once; resent by :meth:`step` until acknowledged)."""
        command = Command(command)
        team = set(self.robots)
        if command is Command.STOP and targets is None:
            self.estop_in_force = True
        elif command is Command.RESTART:
            self.estop_in_force = False
        if targets is not None:
            targets = frozenset(int(t) for t in targets)
            unknown = sorted(targets - team)
            if unknown:
                raise ConfigError(f"robot{'s' if len(unknown) > 1 else ''} {unknown} not in the team {sorted(team)}")
        self.seq += 1
        cmd = StationCommand(self.sid, self.session, self.seq, command, targets, float(start_time))
        now = self.clock()
        ended = {rid for rid, v in self.robots.items() if v.ended}
        p = Pending(cmd, frozenset((team if targets is None else targets) - ended), now, self.wall())
        self.commands.append(p)
        self._log("/station/command", now, {"event": "issued", "seq": cmd.seq, "command": str(command),
                                            "targets": "all" if targets is None else sorted(targets),
                                            "start_time": cmd.start_time, "utc": p.issued_utc})
        self._note(now, f"{cmd.describe()} issued")
        self._send_copy(p, now)
        return p

    def _send_copy(self, p: Pending, now: float) -> None:
        p.copies += 1
        p.next_send = now + self.cfg.file.resend_interval
        sent = self._send(p.cmd)
        if p.cmd.command is Command.STOP:  # an e-stop must not wait a resend interval for one lost frame
            for _ in range(self.cfg.file.stop_burst - 1):
                sent = self._send(p.cmd) and sent
        self._log("/station/command", now, {"event": "sent", "seq": p.cmd.seq, "command": str(p.cmd.command),
                                            "copy": p.copies, "sent": sent, "utc": self.wall(),
                                            "missing": p.missing})

    def arm(self, targets=None) -> Pending:
        return self.command(Command.ARM, targets)

    def start(self, delay: float | None = None, targets=None) -> Pending:
        """START at now + ``delay`` (``start_delay`` of the station file) on the wall clock."""
        delay = self.cfg.file.start_delay if delay is None else float(delay)
        self.trial_running = True
        return self.command(Command.START, targets, self.wall() + delay)

    def hold(self, targets=None) -> Pending:
        return self.command(Command.HOLD, targets)

    def stop(self, targets=None) -> Pending:
        return self.command(Command.STOP, targets)

    def restart(self, targets=None) -> Pending:
        return self.command(Command.RESTART, targets)

    def disarm(self, targets=None) -> Pending:
        return self.command(Command.DISARM, targets)

    # -- the loop ------------------------------------------------------------------------
    def step(self) -> None:
        """One pass: read the radio, heartbeat, resend, time out. Never blocks."""
        now = self.clock()
        self._receive(now)
        if self.heartbeat and now >= self._next_heartbeat:
            self._next_heartbeat = now + 1.0 / self.cfg.file.heartbeat_rate
            last = self.seq & 0xFFFF
            state = (1 if self.trial_running else 0) | (ESTOP_BIT if self.estop_in_force else 0)
            self._send(StationHeartbeat(self.sid, now, self.session, last, state))
            self.heartbeats += 1
            if now >= self._next_hb_log:
                self._next_hb_log = now + 1.0
                self._log("/station/heartbeat", now, {"session": self.session, "sent": self.heartbeats,
                                                      "last_seq": last, "utc": self.wall()})
        for p in self.commands:
            if p.done:
                continue
            if not p.missing:
                self._finish(p, now, False)
            elif p.cmd.command is Command.STOP:  # never given up: resent until answered, said when overdue
                if not p.overdue and now - p.issued >= self.command_timeout:
                    p.overdue = True
                    self._note(now, f"{p.cmd.describe()}: no answer yet from robot{'s' if len(p.missing) > 1 else ''} "
                                    f"{', '.join(map(str, p.missing))}; still sending")
                if now >= p.next_send:
                    self._send_copy(p, now)
            elif now - p.issued >= self.command_timeout or (
                    p.cmd.command is Command.START and p.cmd.start_time and self.wall() >= p.cmd.start_time):
                self._finish(p, now, True)
            elif now >= p.next_send:
                self._send_copy(p, now)

    def _finish(self, p: Pending, now: float, timed_out: bool) -> None:
        p.finished, p.timed_out = now, timed_out
        latency = {str(r): round(self._ack_time.get((p.cmd.seq, r), now) - p.issued, 6) for r in sorted(p.acks)}
        self._log("/station/command", now, {"event": "timed_out" if timed_out else "done", "seq": p.cmd.seq,
                                            "command": str(p.cmd.command), "copies": p.copies,
                                            "results": {str(k): v for k, v in p.results().items()},
                                            "missing": p.missing, "ended": sorted(p.ended), "ack_after_s": latency,
                                            "utc": self.wall()})
        if timed_out:
            self._note(now, f"{p.cmd.describe()}: no answer from robot{'s' if len(p.missing) > 1 else ''} "
                            f"{', '.join(map(str, p.missing))} after {p.copies} copies")
        else:
            refused = {r: a for r, a in p.acks.items() if a.result != AckResult.DONE}
            if refused:
                why = "; ".join(f"robot {r}: {AckResult(a.result)!s}"
                                f"{' (' + cause_name(a.cause) + ')' if a.cause else ''}" for r, a in sorted(refused.items()))
                self._note(now, f"{p.cmd.describe()}: {why}")
            else:
                self._note(now, f"{p.cmd.describe()}: done by all")

    def _receive(self, now: float) -> None:
        try:
            frames = self.radio.poll()
        except QbotError as exc:
            if now - self._radio_note >= 5.0:  # a lost radio: said every 5 s, not every pass
                self._radio_note = now
                self._note(now, f"radio: {exc}")
            return
        for payload, meta in frames:
            try:
                msg = self.codec.decode(payload, meta.source)
            except PacketError:
                self.bad_frames += 1
                continue
            view = self.robots.get(getattr(msg, "sender", None))
            if view is None:
                continue
            view.last_heard = now
            rid = view.id
            if isinstance(msg, StateMessage):
                view.state = msg
                view.broadcasts += 1
                view.path.append(msg.position)
                self._log(f"/robot{rid}/state", now, {"time": msg.time, "x": msg.position[0], "y": msg.position[1],
                                                      "vx": msg.velocity[0], "vy": msg.velocity[1],
                                                      "px": msg.estimate[0], "py": msg.estimate[1],
                                                      "events": msg.events, "seq": msg.seq})
                kind = "state"
            elif isinstance(msg, RobotStatus):
                view.status = msg
                if msg.phase == Phase.ENDED:
                    self._ended(rid, now)
                self._log(f"/robot{rid}/status", now, status_record(msg))
                kind = "status"
            elif isinstance(msg, RobotInfo):
                view.info = msg
                self._log(f"/robot{rid}/info", now, {"uptime_s": msg.uptime_s, "version": msg.version,
                                                     "log_name": msg.log_name})
                kind = "info"
            elif isinstance(msg, CommandAck):
                self._on_ack(msg, now)
                kind = "ack"
            else:
                continue
            if self.on_message is not None:
                try:
                    self.on_message(kind, rid, msg)
                except Exception as exc:  # noqa: BLE001 - the live view must never stop the heartbeat
                    self.callback_errors += 1
                    if self.callback_errors == 1 or self.callback_errors % 1000 == 0:
                        self._note(now, f"live view error ({self.callback_errors}): {type(exc).__name__}: {exc}")

    def _ended(self, rid: int, now: float) -> None:
        """A robot's run ended: it answers no more commands (each pending one is told so)."""
        for p in self.commands:
            if not p.done and rid in p.robots and rid not in p.acks:
                p.robots = p.robots - {rid}
                p.ended = p.ended | {rid}
        self._note(now, f"robot {rid}: run ended")

    def _on_ack(self, ack: CommandAck, now: float) -> None:
        self._log("/station/ack", now, {"robot": ack.sender, "session": ack.session, "seq": ack.seq,
                                        "command": ack.command, "result": ack.result, "duplicate": ack.duplicate,
                                        "mode": ack.mode, "phase": ack.phase, "cause": cause_name(ack.cause),
                                        "utc": self.wall()})
        if ack.session != self.session:
            return
        for p in self.commands:
            if (p.cmd.seq == ack.seq and int(p.cmd.command) == ack.command and ack.sender in p.robots
                    and ack.sender not in p.acks):
                p.acks[ack.sender] = ack
                self._ack_time[(ack.seq, ack.sender)] = now
                break

    # -- reading -------------------------------------------------------------------------
    def _note(self, now: float, text: str) -> None:
        self.notes.append((now, text))
        self.note_count += 1

    def _log(self, channel: str, t: float, record: dict) -> None:
        if self.log is not None:
            self.log.write(channel, t, {"t": t, **record})

    def silent(self, view: RobotView, now: float | None = None) -> bool:
        now = self.clock() if now is None else now
        return view.last_heard is None or now - view.last_heard > self.cfg.file.robot_timeout

    def table(self, now: float | None = None) -> list[dict]:
        """One row per robot: what the terminal shows."""
        now = self.clock() if now is None else now
        rows = []
        for rid, v in sorted(self.robots.items()):
            s = v.status
            rows.append({
                "robot": rid, "phase": v.phase, "mode": v.mode, "cause": v.cause or "",
                "heard": None if v.last_heard is None else now - v.last_heard,
                "pose": None if s is None else s.pose, "estimate": None if s is None else s.estimate,
                "fre": None if s is None else s.fre, "events": None if s is None else s.events,
                "overruns": None if s is None else s.overruns,
                "battery_v": None if s is None or not s.battery_mv else s.battery_mv / 1000.0,
                "log": None if v.info is None else v.info.log_name,
                "version": None if v.info is None else v.info.version})
        return rows

    def all_heard(self) -> bool:
        return all(not self.silent(v) and v.status is not None for v in self.robots.values())


def status_record(s: RobotStatus) -> dict:
    """A QBOT_STATUS as the station's log writes it (NaN as null by the log's encoder)."""
    return {"x": s.pose[0], "y": s.pose[1], "yaw": s.pose[2], "px": s.estimate[0], "py": s.estimate[1],
            "events": s.events, "overruns": s.overruns, "fre": s.fre, "battery_mv": s.battery_mv,
            "mode": MODES[s.mode] if 0 <= s.mode < len(MODES) else str(s.mode),
            "phase": str(Phase(s.phase)) if s.phase in Phase._value2member_map_ else str(s.phase),
            "cause": cause_name(s.cause), "flags": s.flags, "neighbours": s.neighbours, "time": s.time}
