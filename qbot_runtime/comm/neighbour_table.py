"""Who this robot hears: the last state of each neighbour and the link's loss statistics.

:class:`NeighbourTable` keeps, per sender id, the newest :class:`~qbot_runtime.comm.packets.StateMessage`,
when it arrived (the runtime's clock), how many packets came and how many were lost. Loss is
read from the sender's sequence number (MAVLink's 8-bit ``seq``, ``StateMessage.seq``): a
step of ``d = (seq - last) mod 256`` means ``d - 1`` packets were lost. A step of 0 is a
duplicate, and a step of 128 or more is a late (reordered) packet, counted but not
stored and not counted as loss, so a packet that overtakes another is not read as 255
losses; unless its sender time is newer than the stored state's, which means the sender
was out of earshot for 128 packets or more: that state is taken (a resync, counted). Runs of 256 or more lost packets cannot be seen in an 8-bit counter; a silence long
enough to expire the entry also resets its sequence tracking.

With ``timeout_s > 0`` a neighbour not heard for longer than the timeout is removed by
:meth:`NeighbourTable.expire` (docs/design.md section 7: it leaves the graph); 0 means never.
Pure computation, no I/O, no clock of its own: every method that needs the time takes ``now``.
"""

from __future__ import annotations

from dataclasses import dataclass

from qbot_runtime.comm.packets import StateMessage

_SEQ_MOD = 256
_REORDER = _SEQ_MOD // 2


@dataclass
class NeighbourEntry:
    """What is known about one sender."""

    sender: int
    msg: StateMessage  #: newest message (by sequence number)
    received: float  #: receive time of ``msg`` or of a duplicate of it, s (expiry counts from it)
    state_received: float  #: receive time of ``msg`` itself (a duplicate leaves it), s
    packets: int = 1  #: packets received, duplicates and late ones included
    lost: int = 0  #: packets missing from the sequence
    duplicates: int = 0
    late: int = 0  #: packets that arrived after a newer one
    resyncs: int = 0  #: newer states after a sequence jump of 128 or more (a long silence)

    def age(self, now: float) -> float:
        """Seconds since ``msg`` arrived."""
        return now - self.received

    @property
    def loss_ratio(self) -> float:
        """lost / (lost + in-sequence packets): the fraction of the sender's packets missed."""
        delivered = self.packets - self.duplicates - self.late
        total = delivered + self.lost
        return self.lost / total if total else 0.0


class NeighbourTable:
    """Per-sender last state, receive time, packet and loss counts, expiry.

    Parameters
    ----------
    timeout_s : float
        Seconds without a packet after which a neighbour expires; 0 = never.
    """

    def __init__(self, timeout_s: float):
        timeout_s = float(timeout_s)
        if not timeout_s >= 0.0:  # also refuses NaN
            raise ValueError(f"timeout_s must be >= 0, got {timeout_s}")
        self.timeout = timeout_s
        self._entries: dict[int, NeighbourEntry] = {}
        self.expired = 0  #: neighbours removed by expiry so far

    def update(self, msg: StateMessage, now: float) -> NeighbourEntry:
        """Record ``msg`` received at ``now``; returns the sender's entry.

        An entry that has timed out but not yet been removed by :meth:`expire` starts again.
        """
        entry = self._entries.get(msg.sender)
        if entry is not None and self.timeout > 0 and now - entry.received > self.timeout:
            del self._entries[msg.sender]
            self.expired += 1
            entry = None
        if entry is None:
            entry = self._entries[msg.sender] = NeighbourEntry(msg.sender, msg, now, now)
            return entry
        entry.packets += 1
        step = (msg.seq - entry.msg.seq) % _SEQ_MOD
        if step == 0:
            entry.duplicates += 1
            entry.received = now
        elif step >= _REORDER and msg.time <= entry.msg.time:
            entry.late += 1
        elif step >= _REORDER:
            # a newer state whose sequence number jumped 128 or more: the sender was out of
            # earshot for a long run of packets; take it (the losses cannot be counted)
            entry.resyncs += 1
            entry.msg, entry.received, entry.state_received = msg, now, now
        else:
            entry.lost += step - 1
            entry.msg, entry.received, entry.state_received = msg, now, now
        return entry

    def expire(self, now: float) -> list[int]:
        """Remove neighbours silent for longer than the timeout; returns their ids."""
        if self.timeout <= 0:
            return []
        gone = [s for s, e in self._entries.items() if now - e.received > self.timeout]
        for s in gone:
            del self._entries[s]
        self.expired += len(gone)
        return gone

    def get(self, sender: int) -> NeighbourEntry | None:
        return self._entries.get(sender)

    def age(self, sender: int, now: float) -> float | None:
        """Seconds since ``sender`` was last heard, None if it is not in the table."""
        entry = self._entries.get(sender)
        return None if entry is None else entry.age(now)

    def messages(self) -> list[StateMessage]:
        """The newest message of every neighbour in the table, by sender id."""
        return [self._entries[s].msg for s in sorted(self._entries)]

    def senders(self) -> list[int]:
        return sorted(self._entries)

    def __contains__(self, sender: int) -> bool:
        return sender in self._entries

    def __len__(self) -> int:
        return len(self._entries)

    def __iter__(self):
        return iter([self._entries[s] for s in sorted(self._entries)])
