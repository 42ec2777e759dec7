"""A robot wired to its ports: read the devices, run :class:`RobotCore`, write the outputs.

:class:`RobotNode` is the whole difference between the robot's brain and a robot: each
:meth:`RobotNode.tick` polls the mocap, the wheel encoders, the signal sensor and the radio,
decodes the packets (malformed ones are dropped and counted), runs one
:meth:`RobotCore.step`, commands the base and hands the packet to the radio without waiting.

Radio budget: :meth:`RobotNode.sense` reads and decodes at most :attr:`RobotNode.rx_budget`
frames a tick (the scenario's ``radio.rx_budget``, by default one per other robot plus 2), so
a flood on the radio costs the loop a bounded time. A radio whose ``poll`` takes a ``limit``
(the UDP and XBee drivers) leaves the rest queued, where its own bounds drop and count them;
from any other radio the frames beyond the budget are dropped here (the newest are kept) and
counted in :attr:`RobotNode.rx_over_budget`. Each frame goes to the codec with its link-layer
source (``RadioMeta.source``), which drops a robot id heard from two sources and the
robot's own id (:attr:`RobotNode.conflicts`).
"""

from __future__ import annotations

import inspect
import math

from qbot_runtime.errors import PacketError
from qbot_runtime.comm.packets import StateMessage
from qbot_runtime.ports import Mocap, MotorBase, Radio, SignalSensor
from qbot_runtime.algorithm.robot import RobotCore, TickInput, TickOutput


class RobotNode:
    RESTOP = 0.1  #: s between two stops told to a base in STOP
    def __init__(self, core: RobotCore, mocap: Mocap, sensor: SignalSensor, base: MotorBase,
                 radio: Radio, codec):
        self.core = core
        self.mocap, self.sensor, self.base, self.radio = mocap, sensor, base, radio
        self.codec = codec  #: encode(StateMessage) -> bytes, decode(bytes, source) -> StateMessage
        self.bad_packets = 0
        #: frames read and decoded per tick at most (``radio.rx_budget`` of the scenario)
        self.rx_budget = core.sc.radio.frame_budget(len(core.sc.robots))
        self.rx_over_budget = 0  #: frames a radio without a poll limit returned beyond the budget
        try:
            self._poll_takes_limit = "limit" in inspect.signature(radio.poll).parameters
        except (TypeError, ValueError):
            self._poll_takes_limit = False
        self.unsent = 0
        self.hold_decel = core.sc.failsafe.hold_decel  #: m/s^2 of the HOLD's brake
        self.last_rx: list = []  #: (raw bytes, decoded message) of the state packets of the last sense()
        self.other_rx: list = []  #: the team layer's messages of the last sense() (station, robot statuses)
        self.stopped = False  #: the base was told to stop and has had no command since
        self._stop_told = -math.inf  # when the base was last told to stop

    def sense(self, t: float) -> TickInput:
        """Poll every port once; decode at most :attr:`rx_budget` packets (bad ones dropped
        and counted)."""
        messages = []
        self.last_rx = []
        self.other_rx = []
        budget = self.rx_budget
        frames = self.radio.poll(limit=budget) if self._poll_takes_limit else self.radio.poll()
        if len(frames) > budget:
            self.rx_over_budget += len(frames) - budget
            frames = frames[-budget:]
        decode = self.codec.decode
        for payload, meta in frames:
            try:
                msg = decode(payload, meta.source)
            except PacketError:
                self.bad_packets += 1
                continue
            if type(msg) is StateMessage:
                messages.append(msg)
                self.last_rx.append((payload, msg))
            else:
                self.other_rx.append(msg)
        return TickInput(t, self.mocap.latest(), self.base.wheel_speeds(), self.sensor.read(), messages)

    @property
    def conflicts(self) -> dict:
        """Robot id -> :class:`~qbot_runtime.comm.mavlink_codec.IdConflict` (sources, frame counts,
        first and last seen): ids heard from two sources, and this robot's own id heard."""
        return getattr(self.codec, "conflicts", {})

    @property
    def conflict_count(self) -> int:
        """Frames dropped because of an id conflict (the own id included)."""
        c = getattr(self.codec, "counters", None)
        return getattr(c, "conflict", 0) + getattr(c, "own_id", 0)

    def conflict_flags(self, within_s: float = 5.0) -> str:
        """A warning for the status line, e.g. ``CONFLICT id 2``, while a conflicting frame was
        heard in the last ``within_s`` seconds; "" otherwise."""
        active = self.codec.active_conflicts(within_s) if hasattr(self.codec, "active_conflicts") else []
        if not active:
            return ""
        return f"CONFLICT id{'s' if len(active) > 1 else ''} {','.join(map(str, active))}"

    def act(self, out: TickOutput, command: tuple[float, float] | None, broadcast: bool = True,
            hold: bool = False, t: float | None = None) -> bytes | None:
        """Command the base (None: stop it; ``hold``: the failsafe's HOLD, a brake to rest at
        ``failsafe.hold_decel``, whatever ``command`` is) and send the packet of ``out``;
        returns its bytes.

        A stop is told on entering and, given the tick's time ``t``, again every
        :attr:`RESTOP` s while it lasts: the base itself holds zero (MotorBase.stop), and
        the repeat makes sure one lost stop message (a full socket to a guard) cannot leave
        the wheels at their last set-point.
        """
        if hold:
            self.base.brake(self.hold_decel)
            self.stopped = False  # a STOP after the HOLD is told at once
        elif command is None:
            if not self.stopped or (t is not None and t - self._stop_told >= self.RESTOP):
                self.base.stop()
                self.stopped = True
                self._stop_told = -math.inf if t is None else t
        else:
            self.base.command(*command)
            self.stopped = False
        if broadcast and out.broadcast is not None:
            try:
                data = self.codec.encode(out.broadcast)
                self.radio.send(data)
                return data
            except PacketError:
                self.unsent += 1
        return None

    def tick(self, t: float) -> TickOutput:
        """sense, RobotCore.step, act: one tick without failsafes (the in-process simulator)."""
        out = self.core.step(self.sense(t))
        self.act(out, out.tau if out.has_state else None)
        return out
