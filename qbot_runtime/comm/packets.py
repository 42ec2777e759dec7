"""State packets: what a robot broadcasts when its trigger fires.

One :class:`StateMessage` per radio frame: sender id, sender time, hand position x_i and
velocity v_i at the event, the source estimate, the sender's event counter, the link
sequence number and the spread of the sender's particle cloud (what the fusion weighs by).
On the air it is the MAVLink 2 message QBOT_STATE of the project dialect
(:mod:`qbot_runtime.comm.mavlink_codec`), signed.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class StateMessage:
    sender: int
    time: float
    position: tuple[float, float]
    velocity: tuple[float, float]
    estimate: tuple[float, float]
    events: int
    seq: int = 0
    spread: float | None = None  #: spread of the sender's cloud, m (None: not sent)
