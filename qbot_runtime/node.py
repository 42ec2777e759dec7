"""A robot wired to its ports: read the devices, run :class:`RobotCore`, write the outputs.

:class:`RobotNode` is the whole difference between the robot's brain and a robot: each
:meth:`RobotNode.tick` polls the mocap, the wheel encoders, the signal sensor and the radio,
decodes the packets (malformed ones are dropped and counted), runs one
:meth:`RobotCore.step`, commands the base and hands the packet to the radio without waiting.
"""

from __future__ import annotations

from .errors import PacketError
from .ports import Mocap, MotorBase, Radio, SignalSensor
from .robot import RobotCore, TickInput, TickOutput


class RobotNode:
    def __init__(self, core: RobotCore, mocap: Mocap, sensor: SignalSensor, base: MotorBase,
                 radio: Radio, codec):
        self.core = core
        self.mocap, self.sensor, self.base, self.radio = mocap, sensor, base, radio
        self.codec = codec  #: encode(StateMessage) -> bytes, decode(bytes) -> StateMessage
        self.bad_packets = 0
        self.unsent = 0
        self.last_rx: list = []  #: (raw bytes, decoded message) of the packets of the last sense()
        self.stopped = False  #: the base was told to stop and has had no command since

    def sense(self, t: float) -> TickInput:
        """Poll every port once; decode the packets (bad ones dropped and counted)."""
        messages = []
        self.last_rx = []
        for payload, _meta in self.radio.poll():
            try:
                msg = self.codec.decode(payload)
            except PacketError:
                self.bad_packets += 1
                continue
            messages.append(msg)
            self.last_rx.append((payload, msg))
        return TickInput(t, self.mocap.latest(), self.base.wheel_speeds(), self.sensor.read(), messages)

    def act(self, out: TickOutput, command: tuple[float, float] | None, broadcast: bool = True,
            hold: bool = False) -> bytes | None:
        """Command the base (None: stop it; ``hold``: the failsafe's HOLD torques) and send
        the packet of ``out``; returns its bytes."""
        if command is None:
            if not self.stopped:  # once on entering: the base itself holds zero (MotorBase.stop)
                self.base.stop()
                self.stopped = True
        else:
            if hold:
                self.base.hold(*command)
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
