"""The team layer's messages on the wire: sizes, round trips, who may send what, keys, replays."""

from __future__ import annotations

import math

import numpy as np
import pytest

from qbot_runtime.comm.mavlink_codec import (BadSignature, MalformedPacket, MavlinkCodec, ReplayedPacket,
                                             StalePacket, UnknownSender, WrongSender)
from qbot_runtime.comm.packets import StateMessage
from qbot_runtime.comm.station_messages import (Command, CommandAck, RobotInfo, RobotStatus, StationCommand,
                                                StationHeartbeat, bitmap_ids, target_bitmap)

RNG = np.random.default_rng(12)
TEAM_KEY, STATION_KEY, OTHER_KEY = (RNG.bytes(32) for _ in range(3))
TEAM = [1, 2, 3]
SID = 250


class Wall:
    def __init__(self, t=1_800_000_000.0):
        self.t = t

    def __call__(self):
        return self.t


def robot_codec(rid, wall, **kw):
    return MavlinkCodec(rid, key=TEAM_KEY, team=TEAM, station_id=SID, sender_keys={SID: STATION_KEY}, clock=wall,
                        start=wall() - 10, max_age_s=1.0, **kw)


def station(wall, key=STATION_KEY, component_id=1):
    return MavlinkCodec(SID, key=key, team=TEAM, station_id=SID, sender_keys={r: TEAM_KEY for r in TEAM},
                        clock=wall, start=wall() - 10, max_age_s=1.0, component_id=component_id)


def status(rid=1):
    return RobotStatus(rid, 12.345, (1.5, 2.5, -0.75), (14.9, 15.2), 321, 7, 7.93, 16200, 1, 3, 9, 2, 2)


def test_every_message_round_trips_and_fits_one_zigbee_frame():
    wall = Wall()
    st, r1 = station(wall), robot_codec(1, wall)
    cmd = StationCommand(SID, 1_799_999_000, 42, Command.START, frozenset({1, 3, 200}), 1_800_000_001.25)
    hb = StationHeartbeat(SID, 99.5, 1_799_999_000, 42, 1)
    for msg, codec, rx in ((cmd, st, r1), (hb, st, r1)):
        frame = codec.encode(msg)
        assert len(frame) <= 84
        assert rx.decode(frame, "station") == msg
    for msg in (status(), RobotInfo(1, 3600, "0.1.0", "robot1-20261215T105840Z.mcap"),
                CommandAck(1, 1_799_999_000, 42, 2, 0, True, 0, 3, 0)):
        frame = r1.encode(msg)
        assert len(frame) <= 84
        got = st.decode(frame, "robot1")
        if isinstance(msg, RobotStatus):  # fre travels in 0.01 %, times in ms
            assert got.fre == pytest.approx(msg.fre, abs=0.005) and got.pose == pytest.approx(msg.pose)
            assert (got.events, got.mode, got.phase, got.cause, got.battery_mv) == (321, 1, 3, 9, 16200)
        else:
            assert got == msg
    # the signed sizes the design notes give
    sizes = {type(m).__name__: len(c.encode(m)) for m, c in (
        (status(), r1), (RobotInfo(1, 1, "x" * 8, "y" * 32), r1), (hb, st),
        (StationCommand(SID, 1, 1, Command.STOP, frozenset({255})), st), (CommandAck(1, 1, 1, 1, 1, True, 1, 1, 1), r1))}
    assert sizes == {"RobotStatus": 66, "RobotInfo": 69, "StationHeartbeat": 36, "StationCommand": 73, "CommandAck": 37}


def test_a_nan_pose_travels_as_nan_and_long_texts_are_cut_whole():
    wall = Wall()
    st, r1 = station(wall), robot_codec(1, wall)
    s = RobotStatus(1, 0.0, (math.nan,) * 3, (math.nan, math.nan), 0, 0, 0.0, 0, 2, 0, 0)
    got = st.decode(r1.encode(s))
    assert all(math.isnan(v) for v in (*got.pose, *got.estimate))
    info = st.decode(r1.encode(RobotInfo(1, 5, "1.2.3-rc.4567", "é" * 40)))
    assert info.version == "1.2.3-rc" and info.log_name == "é" * 16  # 32 bytes of two-byte characters


def test_targets_bitmap_names_any_id_and_all_means_every_robot():
    assert bitmap_ids(target_bitmap({0, 1, 9, 254, 255})) == {0, 1, 9, 254, 255}
    with pytest.raises(ValueError):
        target_bitmap({256})
    c = StationCommand(SID, 1, 1, Command.HOLD, None)
    assert c.addressed_to(1) and c.addressed_to(77)
    c2 = StationCommand(SID, 1, 1, Command.HOLD, frozenset({2}))
    assert c2.addressed_to(2) and not c2.addressed_to(1)


def test_only_the_station_may_command_and_only_with_its_own_key():
    wall = Wall()
    r1 = robot_codec(1, wall)
    cmd = StationCommand(SID, 1, 1, Command.STOP)
    # the team key (what every robot and bench holds) does not make a station command
    forged = MavlinkCodec(SID, key=TEAM_KEY, clock=wall).encode(cmd)
    with pytest.raises(BadSignature):
        r1.decode(forged, "x")
    # a robot id sending a station message, even correctly signed with the team key
    r2 = MavlinkCodec(2, key=TEAM_KEY, clock=wall)
    with pytest.raises(WrongSender):
        r1.decode(r2.encode(StationCommand(2, 1, 1, Command.STOP)), "robot2")
    # the station's id sending a robot's message
    with pytest.raises(WrongSender):
        r1.decode(_state_from(SID, STATION_KEY, wall), "station")
    # a robot codec without a station configured drops the station as a stranger
    plain = MavlinkCodec(1, key=TEAM_KEY, team=TEAM, clock=wall)
    with pytest.raises(UnknownSender):
        plain.decode(station(wall).encode(cmd), "station")
    assert r1.counters.bad_signature == 1 and r1.counters.wrong_sender == 2 and r1.counters.accepted == 0


def _state_from(sysid, key, wall):
    """A QBOT_STATE frame under ``sysid``: the station's id may not send one."""
    c = MavlinkCodec(sysid, key=key, clock=wall)
    return c.encode(StateMessage(sysid, 0.0, (1.0, 1.0), (0.0, 0.0), (1.0, 1.0), 1))


def test_a_recorded_command_replayed_is_refused_by_its_signing_time():
    wall = Wall()
    st, r1 = station(wall), robot_codec(1, wall)
    frame = st.encode(StationCommand(SID, 1, 5, Command.START, None, wall() + 1))
    assert r1.decode(frame, "station").seq == 5
    with pytest.raises(ReplayedPacket):  # the same frame again (a capture played back at once)
        r1.decode(frame, "station")
    wall.t += 5.0  # later than max_age: refused whoever receives it
    fresh = robot_codec(2, wall)
    with pytest.raises(StalePacket):
        fresh.decode(frame, "station")


def test_estop_tool_speaks_in_its_own_signing_stream():
    wall = Wall()
    st, tool, r1 = station(wall), station(wall, component_id=2), robot_codec(1, wall)
    r1.decode(st.encode(StationHeartbeat(SID, 1.0, 1)), "station")
    wall.t -= 0.5  # the tool's clock a little behind the station's: still its own stream, accepted
    assert r1.decode(tool.encode(StationCommand(SID, 2, 1, Command.STOP)), "station").command is Command.STOP


def test_an_unknown_command_value_is_malformed():
    wall = Wall()
    st, r1 = station(wall), robot_codec(1, wall)
    msg_type = st._mod.mavlink_map[42104]
    m = msg_type(0, 1, 1, 99, 1, [0] * 32)  # command 99 is not in QBOT_COMMAND_ID
    frame = st._sign_and_pack(m, 0)
    with pytest.raises(MalformedPacket):
        r1.decode(frame, "station")


def test_commands_out_of_order_the_older_frame_is_refused_and_its_resend_is_superseded():
    from qbot_runtime.comm.station_messages import AckResult, Phase
    from qbot_runtime.runtime.station_link import StationLink

    wall = Wall()
    st, r1 = station(wall), robot_codec(1, wall)
    hold = st.encode(StationCommand(SID, 1, 1, Command.HOLD))
    wall.t += 0.01
    restart = st.encode(StationCommand(SID, 1, 2, Command.RESTART))
    link = StationLink(1, SID, 1.0, wall)
    link.phase = Phase.RUNNING  # a running robot
    link.receive([r1.decode(restart, "station")], 0.0)  # the newer arrives first
    link.before_decide(0.0)
    link.after_decide(0.0, "RUN", None)
    with pytest.raises(ReplayedPacket):  # the older frame, late: its signing time is behind the stream
        r1.decode(hold, "station")
    wall.t += 0.05  # the station resends the HOLD: a fresh frame, an old seq
    link.receive([r1.decode(st.encode(StationCommand(SID, 1, 1, Command.HOLD)), "station")], 0.1)
    link.before_decide(0.1)
    link.after_decide(0.1, "RUN", None)
    acks = link.take_acks()
    assert [a.result for a in acks] == [AckResult.DONE, AckResult.SUPERSEDED] and not link.hold


def test_unsigned_station_commands_are_refused_even_where_unsigned_robots_are_allowed():
    wall = Wall()
    r1 = robot_codec(1, wall, allow_unsigned=True)
    unsigned = MavlinkCodec(SID, key=None, clock=wall).encode(StationCommand(SID, 1, 1, Command.START))
    with pytest.raises(Exception) as exc:
        r1.decode(unsigned, "station")
    assert type(exc.value).__name__ == "UnsignedPacket"
    robot2 = MavlinkCodec(2, key=None, clock=wall)  # an unsigned robot state is still let through
    assert r1.decode(robot2.encode(StateMessage(2, 0.0, (1.0, 1.0), (0.0, 0.0), (1.0, 1.0), 1)), "r2").sender == 2


def test_the_estop_tool_from_another_radio_is_heard_while_the_station_speaks():
    wall = Wall()
    st, tool, r1 = station(wall), station(wall, component_id=2), robot_codec(1, wall)
    r1.decode(st.encode(StationHeartbeat(SID, 1.0, 1)), "station-radio")
    wall.t += 0.01
    got = r1.decode(tool.encode(StationCommand(SID, 77, 1, Command.STOP)), "laptop-2")  # another source, same id
    assert got.command is Command.STOP and r1.counters.conflict == 0
    wall.t += 0.01
    assert r1.decode(st.encode(StationHeartbeat(SID, 1.2, 1)), "station-radio").session == 1
