"""A station-run robot's side of the team layer: phases, commands, acks, the heartbeat.

With a ``station`` section in its robot file, ``qbot run`` does not move until the station
says so. :class:`StationLink` is the pure logic of that (no I/O, no clock of its own; the
wall clock is passed in), fed each tick with the station's messages the radio brought and
the failsafe's decision:

Phases (``QBOT_PHASE`` of the dialect)
--------------------------------------
``waiting``   motors at zero; the core is not stepped (the state estimator is, so the
              failsafe judges the pose and the sensor). ARM -> ``armed`` if no failsafe
              cause is active and the mode is not STOP (else refused, with the cause).
``armed``     motors at zero, ready. START -> ``starting`` (start time in UTC; 0 or a time
              already past: the next tick). DISARM, STOP, or the station's silence for
              ``failsafe.station_timeout`` -> ``waiting``.
``starting``  motors at zero until the first tick whose wall-clock time reaches the start
              time; then ``running``. STOP, DISARM, or silence -> ``waiting``.
``running``   the core runs and the failsafe decides (RUN / HOLD / STOP). HOLD -> the
              failsafe's ``station_hold`` (braked to rest) until RESTART; STOP -> ``station_stop``,
              latched; RESTART -> clears the hold and asks the failsafe to leave STOP (refused
              while a cause remains). Silence for ``station_timeout`` -> ``station_lost``
              (``failsafe.station_lost``: hold or stop), cleared by the next heartbeat.

Commands (QBOT_COMMAND) are carried out once per (session, seq, command): every resend of a
handled command is acknowledged again, with ``duplicate`` set and the first result, and
nothing is done again. A command is ``superseded`` (acknowledged, not carried out) when a
newer one of the same session that undoes it was already carried out for this robot, so a
copy that arrives late cannot undo what came after it: START and ARM by a newer STOP, DISARM
or START; RESTART by a newer STOP or HOLD; HOLD by a newer RESTART; DISARM by a newer ARM. A
STOP is never superseded. A START whose time passed more than ``start_late_max`` ago is
refused (``late``): a robot that heard only a late copy does not start out of step.

The heartbeat's ``state`` bit 1 says the station's e-stop is in force (from a STOP to all
until the next RESTART): a running robot that hears it and is not stopped by the station
stops (``station_stop``), so a robot that missed every copy of the STOP stops at the next
heartbeat it hears. Commands not addressed to this robot are ignored. Replayed frames never
get this far: the codec refuses them by their signing timestamp.

Wire codes of failsafe causes (QBOT_STATUS.cause, QBOT_COMMAND_ACK.cause): 0 for none, else
1 + the index in :data:`CAUSE_CODES` (append only; the order is the wire's).
"""

from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass, field

from qbot_runtime.comm.station_messages import (AckResult, Command, CommandAck, Phase, StationCommand,
                                                StationHeartbeat)

#: the wire order of causes; never reorder, only append
CAUSE_CODES = ("non_finite", "loop_stall", "geofence", "mocap_timeout", "base_lost", "base_timeout", "log_error",
               "mocap_lost", "mocap_stale", "tracking_invalid", "no_pose", "sensor_lost", "signal_timeout",
               "radio_lost", "hold_timeout", "cleared", "restart", "start", "station_stop", "station_lost",
               "station_hold", "not_armed", "running", "not_running", "station_silent", "late", "mocap_implausible")
_CODE = {name: i + 1 for i, name in enumerate(CAUSE_CODES)}
MODE_CODES = {"RUN": 0, "HOLD": 1, "STOP": 2}
SESSIONS_KEPT = 8  #: sessions (station starts, e-stop tools) whose commands are remembered
SEQS_KEPT = 512  #: handled commands remembered per session


def cause_code(cause) -> int:
    """The wire code of a cause (a Cause, its string, or None)."""
    return 0 if cause is None else _CODE.get(str(cause), 0)


def cause_name(code: int) -> str | None:
    """The cause of a wire code; None for 0, ``"code N"`` for a code this version does not know."""
    if not code:
        return None
    return CAUSE_CODES[code - 1] if 0 < code <= len(CAUSE_CODES) else f"code {code}"


@dataclass
class StationInputs:
    """What the station asks of this tick."""

    running: bool  #: the core runs and the failsafe's command may reach the base
    stop: bool = False  #: carry out a STOP on this tick (Observation.station_stop)
    hold: bool = False  #: the station's HOLD is in force
    lost: bool = False  #: running, and the station silent for station_timeout
    restart: bool = False  #: ask the failsafe to leave STOP on this tick


#: what each command is undone by: a copy older than a carried-out one of these is superseded
UNDONE_BY = {Command.START: (Command.STOP, Command.DISARM, Command.START),
             Command.ARM: (Command.STOP, Command.DISARM),
             Command.RESTART: (Command.STOP, Command.HOLD),
             Command.HOLD: (Command.RESTART,),
             Command.DISARM: (Command.ARM,),
             Command.STOP: ()}
ESTOP_BIT = 0x02  #: QBOT_STATION_HEARTBEAT.state: the station's e-stop is in force


@dataclass
class _Session:
    acks: collections.OrderedDict = field(default_factory=collections.OrderedDict)  # (seq, command) -> CommandAck
    done: dict = field(default_factory=dict)  #: command -> newest seq carried out (DONE) for this robot


class StationLink:
    """The robot's side of the station protocol (see the module docstring).

    Parameters
    ----------
    robot_id
        this robot.
    station_id
        the station's system id (messages of other senders are ignored).
    station_timeout
        seconds of silence that count as a lost station.
    wall
        wall-clock seconds since the Unix epoch (``time.time``): start times are UTC.
    """

    def __init__(self, robot_id: int, station_id: int, station_timeout: float, wall=time.time,
                 start_late_max: float = 0.5):
        self.robot_id, self.station_id = int(robot_id), int(station_id)
        self.timeout = float(station_timeout)
        self.start_late_max = float(start_late_max)
        self.estop_in_force = False  #: the newest heartbeat says the station's e-stop holds
        self._estop_obeyed = False  # this robot stopped for it (a command or the heartbeat)
        self.wall = wall
        self.phase = Phase.WAITING
        self.hold = False
        self.start_at: float | None = None  #: UTC start time of an accepted START
        self.started_t: float | None = None  #: loop time of the first running tick
        self.started_wall: float | None = None
        self.last_heard: float | None = None  #: loop time the station was last heard
        self.heard_session: int | None = None
        self.lost = False
        self.heartbeats = 0
        self.commands = 0  #: commands carried out or refused (first copies)
        self.duplicates = 0
        self.ignored = 0  #: commands for other robots
        self._sessions: collections.OrderedDict[int, _Session] = collections.OrderedDict()
        self._pending: list[StationCommand] = []
        self._acks: list[CommandAck] = []  # ready to send
        self._deferred: list[StationCommand] = []  # RESTARTs: result after the decision
        self._done: list[tuple[StationCommand, int, str | None]] = []  # results of this tick, for the acks
        self._events: list[dict] = []
        self._stop_now = False
        self._restart_now = False
        self._last_mode = "RUN"
        self._last_active: tuple = ()
        self._last_cause = None

    # -- input ---------------------------------------------------------------------------
    def receive(self, messages, t: float) -> None:
        """The station's messages of this tick (other messages are skipped)."""
        for msg in messages:
            if getattr(msg, "sender", None) != self.station_id:
                continue
            if isinstance(msg, StationHeartbeat):
                self.heartbeats += 1
                self._heard(t, msg.session)
                self.estop_in_force = bool(msg.state & ESTOP_BIT)
                if not self.estop_in_force:
                    self._estop_obeyed = False
            elif isinstance(msg, StationCommand):
                self._heard(t, msg.session)
                if not msg.addressed_to(self.robot_id):
                    self.ignored += 1
                    continue
                session = self._sessions.get(msg.session)
                first = session.acks.get((msg.seq, msg.command)) if session is not None else None
                if first is not None or any((c.session, c.seq, c.command) == (msg.session, msg.seq, msg.command)
                                            for c in self._pending):
                    self.duplicates += 1
                    if first is not None:
                        self._acks.append(CommandAck(self.robot_id, first.session, first.seq, first.command,
                                                     first.result, True, MODE_CODES.get(self._last_mode, 0),
                                                     int(self.phase), first.cause))
                    continue
                self._pending.append(msg)

    def _heard(self, t: float, session: int) -> None:
        if self.lost:
            self._event(t, "station_heard", "the station's heartbeat is back")
        self.lost = False
        self.last_heard = t
        self.heard_session = session

    # -- the tick ------------------------------------------------------------------------
    def before_decide(self, t: float) -> StationInputs:
        """Carry out the commands received; the inputs of this tick's failsafe step."""
        self._stop_now = self._restart_now = False
        pending, self._pending = sorted(self._pending, key=lambda c: (c.session, c.seq)), []
        for cmd in pending:
            self._carry_out(cmd, t)
        if self.estop_in_force and not self._estop_obeyed and self.phase is Phase.RUNNING:
            self._estop_obeyed = True  # missed every copy of the STOP, but hears the heartbeat say so
            self._stop_now, self.hold = True, False
            self._event(t, "estop_heartbeat", "the station's heartbeat says its e-stop is in force: stopped")
        silent = self.last_heard is not None and not t - self.last_heard < self.timeout
        if silent and not self.lost:
            self.lost = True
            self._event(t, "station_lost", f"no heartbeat for {t - self.last_heard:.3f} s")
            if self.phase in (Phase.ARMED, Phase.STARTING):
                self._set_phase(t, Phase.WAITING, "station_silent")
        if self.phase is Phase.STARTING and self.wall() >= self.start_at:
            self._set_phase(t, Phase.RUNNING, "start")
            self.started_t, self.started_wall = t, self.wall()
        running = self.phase is Phase.RUNNING
        return StationInputs(running, stop=self._stop_now and running, hold=self.hold and running,
                             lost=self.lost and running, restart=self._restart_now)

    def _carry_out(self, cmd: StationCommand, t: float) -> None:
        session = self._sessions.get(cmd.session)
        if session is None:
            session = self._sessions[cmd.session] = _Session()
            while len(self._sessions) > SESSIONS_KEPT:
                self._sessions.popitem(last=False)
        self._sessions.move_to_end(cmd.session)  # the least recently used session is forgotten first
        self.commands += 1
        c, phase = cmd.command, self.phase
        if any(session.done.get(u, 0) > cmd.seq for u in UNDONE_BY[c]):
            self._result(cmd, t, AckResult.SUPERSEDED, None)
            return
        if c is Command.STOP:
            self.hold = False
            if phase is Phase.RUNNING:
                self._stop_now = True
                self._estop_obeyed = True
            elif phase is not Phase.WAITING:
                self._set_phase(t, Phase.WAITING, "station_stop")
            self._result(cmd, t, AckResult.DONE, "station_stop")
        elif c is Command.HOLD:
            if phase is Phase.RUNNING:
                self.hold = True
                self._result(cmd, t, AckResult.DONE, "station_hold")
            else:
                self._result(cmd, t, AckResult.REFUSED, "not_running")
        elif c is Command.RESTART:
            self.hold = False
            self._restart_now = True
            self._deferred.append(cmd)
        elif c is Command.ARM:
            if phase is Phase.RUNNING:
                self._result(cmd, t, AckResult.REFUSED, "running")
            elif self._last_mode == "STOP" or self._last_active:
                why = self._last_cause if self._last_mode == "STOP" else self._last_active[0]
                self._result(cmd, t, AckResult.REFUSED, str(why))
            else:
                if phase is Phase.WAITING:
                    self._set_phase(t, Phase.ARMED, "arm")
                self._result(cmd, t, AckResult.DONE, None)
        elif c is Command.START:
            late = self.wall() - cmd.start_time if cmd.start_time > 0 else 0.0
            if phase in (Phase.ARMED, Phase.STARTING) and late > self.start_late_max:
                self._result(cmd, t, AckResult.REFUSED, "late")
            elif phase in (Phase.ARMED, Phase.STARTING):
                self.start_at = cmd.start_time if cmd.start_time > 0 else self.wall()
                self._set_phase(t, Phase.STARTING, "start", start_time=self.start_at)
                self._result(cmd, t, AckResult.DONE, None)
            else:
                self._result(cmd, t, AckResult.REFUSED, "running" if phase is Phase.RUNNING else "not_armed")
        elif c is Command.DISARM:
            if phase is Phase.RUNNING:
                self._result(cmd, t, AckResult.REFUSED, "running")
            else:
                if phase is not Phase.WAITING:
                    self._set_phase(t, Phase.WAITING, "disarm")
                self._result(cmd, t, AckResult.DONE, None)

    def after_decide(self, t: float, mode: str, cause, active: tuple = ()) -> None:
        """The failsafe's decision of this tick: the results of RESTARTs, and every ack's mode."""
        for cmd in self._deferred:  # a RESTART is done when the robot is out of STOP after it
            if mode == "STOP":
                self._result(cmd, t, AckResult.REFUSED, str(active[0]) if active else (str(cause) if cause else None))
            else:
                self._result(cmd, t, AckResult.DONE, None)
        self._deferred = []
        mode_code = MODE_CODES.get(mode, 0)
        for cmd, result, why in self._done:
            session = self._sessions.get(cmd.session)
            if result == AckResult.DONE and session is not None:
                session.done[cmd.command] = max(session.done.get(cmd.command, 0), cmd.seq)
            ack = CommandAck(self.robot_id, cmd.session, cmd.seq, int(cmd.command), int(result), False, mode_code,
                             int(self.phase), cause_code(why))
            if session is not None:
                session.acks[(cmd.seq, cmd.command)] = ack
                while len(session.acks) > SEQS_KEPT:
                    session.acks.popitem(last=False)
            self._acks.append(ack)
        self._done = []
        self._last_mode, self._last_cause, self._last_active = mode, cause, tuple(active)

    def _result(self, cmd: StationCommand, t: float, result: AckResult, why: str | None) -> None:
        self._done.append((cmd, result, why))
        ev = {"t": t, "event": "command", "command": str(cmd.command), "session": cmd.session, "seq": cmd.seq,
              "targets": "all" if cmd.targets is None else sorted(cmd.targets), "result": str(result),
              "cause": why, "phase": str(self.phase)}
        if cmd.command is Command.START:
            ev["start_time"] = cmd.start_time
            ev["late_s"] = self.wall() - cmd.start_time if cmd.start_time > 0 else 0.0
        self._events.append(ev)

    def _set_phase(self, t: float, phase: Phase, why: str, **extra) -> None:
        if phase is self.phase and not extra:
            return
        self._events.append({"t": t, "event": "phase", "from": str(self.phase), "to": str(phase), "phase": str(phase),
                             "cause": why, "utc": self.wall(), **extra})
        self.phase = phase
        if phase is not Phase.RUNNING:
            self.hold = False

    def note(self, t: float, event: str, **fields) -> None:
        """An event of the runtime's for the same channel (e.g. the first moving tick)."""
        self._events.append({"t": t, "event": event, "phase": str(self.phase), **fields})

    def _event(self, t: float, event: str, detail: str) -> None:
        self._events.append({"t": t, "event": event, "detail": detail, "phase": str(self.phase)})

    # -- output --------------------------------------------------------------------------
    def take_acks(self) -> list[CommandAck]:
        acks, self._acks = self._acks, []
        return acks

    def take_events(self) -> list[dict]:
        """What happened since the last call, for the trial log's ``/station`` channel."""
        events, self._events = self._events, []
        return events

    def counters(self) -> dict:
        return {"phase": str(self.phase), "heartbeats": self.heartbeats, "commands": self.commands,
                "duplicates": self.duplicates, "ignored": self.ignored, "lost": self.lost,
                "started_t": self.started_t, "started_wall": self.started_wall,
                "last_heard": self.last_heard if self.last_heard is None or math.isfinite(self.last_heard) else None}
