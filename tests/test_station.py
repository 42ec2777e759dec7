"""The station's protocol logic on a fake clock: resends until acked, timeouts naming the silent
robots, robots whose run ended, the heartbeat, the table and the keys."""

from __future__ import annotations

import math
import time

import pytest

from qbot_runtime.comm.mavlink_codec import MavlinkCodec
from qbot_runtime.comm.station_messages import Command, CommandAck, Phase, RobotStatus, StationCommand
from qbot_runtime.errors import ConfigError
from qbot_runtime.ports import RadioMeta
from qbot_runtime.tools.station import Station
from qbot_runtime.tools.station_app import on_key, render_table

from .test_live_view import ListRadio, station_files  # noqa: F401 - the fixture


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


@pytest.fixture
def rig(station_files):  # noqa: F811
    cfg, team_key = station_files
    clock, wall = Clock(), time.time  # the station's loop on a fake clock; signing times are wall-clock
    radio = ListRadio()
    st = Station(cfg, radio, log=None, clock=clock, wall=wall)
    robots = {r: MavlinkCodec(r, key=team_key, clock=wall) for r in cfg.robots}
    robot_side = MavlinkCodec(1, key=team_key, team=cfg.robots, station_id=250,
                              sender_keys={250: (cfg.path.parent / "station.key").read_bytes()}, clock=wall,
                              new_stream_window_s=None)
    return st, radio, robots, clock, wall, robot_side


def _commands_sent(radio, robot_side):
    out = []
    for frame in radio.sent:
        msg = robot_side.decode(frame, "station")
        if isinstance(msg, StationCommand):
            out.append(msg)
    radio.sent.clear()
    return out


def _ack(robots, rid, cmd, result=0):
    return (robots[rid].encode(CommandAck(rid, cmd.session, cmd.seq, int(cmd.command), result)), RadioMeta(0.0, f"r{rid}"))


def test_a_command_is_resent_until_every_addressed_robot_acknowledged_it(rig):
    st, radio, robots, clock, wall, rx = rig
    p = st.hold(targets=[1, 2])
    assert [c.seq for c in _commands_sent(radio, rx)] == [1]  # sent at once
    clock.t += 0.01
    st.step()
    assert _commands_sent(radio, rx) == []  # not before the resend interval
    clock.t += 0.05
    st.step()
    assert [c.command for c in _commands_sent(radio, rx)] == [Command.HOLD]
    radio.inbox.append(_ack(robots, 1, p.cmd))
    radio.inbox.append(_ack(robots, 3, p.cmd))  # robot 3 was not asked: its ack changes nothing
    clock.t += 0.05
    st.step()
    assert p.missing == [2] and not p.done
    radio.inbox.append(_ack(robots, 2, p.cmd, result=1))
    clock.t += 0.05
    st.step()
    assert p.done and not p.timed_out and p.results() == {1: "done", 2: "refused"}
    assert "robot 2: refused" in st.notes[-1][1]


def test_a_silent_robot_is_named_after_the_timeout(rig):
    st, radio, robots, clock, wall, rx = rig
    p = st.hold()
    radio.inbox += [_ack(robots, 1, p.cmd), _ack(robots, 2, p.cmd)]
    for _ in range(int(st.command_timeout / 0.05) + 2):
        clock.t += 0.05
        st.step()
    assert p.done and p.timed_out and p.missing == [3]
    assert "no answer from robot 3" in st.notes[-1][1]


def test_a_stop_goes_out_as_a_burst_and_a_silent_robot_is_named_while_it_is_resent(rig):
    st, radio, robots, clock, wall, rx = rig
    p = st.stop()
    assert [c.command for c in _commands_sent(radio, rx)] == [Command.STOP] * 3
    radio.inbox += [_ack(robots, 1, p.cmd), _ack(robots, 2, p.cmd)]
    for _ in range(int(st.command_timeout / 0.05) + 2):
        clock.t += 0.05
        st.step()
    assert not p.done and p.overdue and p.missing == [3]
    assert "no answer yet from robot 3; still sending" in st.notes[-1][1]
    radio.inbox.append(_ack(robots, 3, p.cmd))
    clock.t += 0.05
    st.step()
    assert p.done and not p.timed_out


def test_a_robot_whose_run_ended_is_not_waited_for(rig):
    st, radio, robots, clock, wall, rx = rig
    p = st.stop()
    radio.inbox.append(_ack(robots, 1, p.cmd))
    for rid in (2, 3):
        radio.inbox.append((robots[rid].encode(RobotStatus(rid, 1.0, (1.0, 1.0, 0.0), (math.nan, math.nan), 5, 0, 1.0,
                                                           0, 2, int(Phase.ENDED), 0)), RadioMeta(0.0, f"r{rid}")))
    clock.t += 0.01
    st.step()
    clock.t += 0.01
    st.step()
    assert p.done and not p.timed_out and p.ended == {2, 3} and p.missing == []
    later = st.arm()
    assert later.robots == {1}


def test_the_heartbeat_goes_out_at_its_rate(rig):
    st, radio, robots, clock, wall, rx = rig
    beats = 0
    for _ in range(100):  # 1 s in steps of 10 ms
        st.step()
        clock.t += 0.01
        beats += sum(1 for f in radio.sent if type(rx.decode(f, "station")).__name__ == "StationHeartbeat")
        radio.sent.clear()
    assert beats == 5


def test_unknown_targets_are_refused_before_anything_is_sent(rig):
    st, radio, *_ = rig
    with pytest.raises(ConfigError, match="not in the team"):
        st.stop(targets=[1, 7])
    assert radio.sent == []


def test_the_table_and_the_keys(rig):
    st, radio, robots, clock, wall, rx = rig
    radio.inbox.append((robots[2].encode(RobotStatus(2, 1.0, (1.25, 2.5, 0.5), (2.9, 3.1), 17, 3, 7.5, 16200, 1, 3, 21)),
                        RadioMeta(0.0, "r2")))
    st.step()
    text = render_table(st)
    row2 = next(line for line in text.splitlines() if line.strip().startswith("2 "))
    assert "running" in row2 and "HOLD" in row2 and "station_hold" in row2 and "1.25,2.50,0.50" in row2
    assert "16.2" in row2  # battery, V
    row1 = next(line for line in text.splitlines() if line.strip().startswith("1 "))
    assert "never" in row1
    assert on_key(st, "e") and st.commands[-1].cmd.command is Command.STOP and st.commands[-1].cmd.targets is None
    assert on_key(st, "s") and st.commands[-1].cmd.command is Command.START
    assert st.commands[-1].cmd.start_time == pytest.approx(wall() + st.cfg.file.start_delay, abs=0.5)
    assert not on_key(st, "q")


def test_a_stop_is_never_given_up_and_the_heartbeat_says_the_estop_holds(rig):
    st, radio, robots, clock, wall, rx = rig
    p = st.stop()
    radio.sent.clear()
    for _ in range(int(3 * st.command_timeout / 0.05)):
        clock.t += 0.05
        st.step()
    sent = [rx.decode(f, "station") for f in radio.sent]
    stops = [m for m in sent if isinstance(m, StationCommand)]
    beats = [m for m in sent if type(m).__name__ == "StationHeartbeat"]
    assert not p.done and p.overdue and len(stops) > 100  # still sending after three timeouts
    assert all(b.state & 2 for b in beats) and "still sending" in " ".join(n for _, n in st.notes)
    st.restart()
    radio.sent.clear()
    clock.t += 0.3
    st.step()
    assert not any(m.state & 2 for m in (rx.decode(f, "station") for f in radio.sent)
                   if type(m).__name__ == "StationHeartbeat")


def test_a_start_is_not_resent_after_its_time(rig):
    st, radio, robots, clock, wall, rx = rig
    p = st.start(delay=0.0)
    clock.t += 0.1
    st.step()
    assert p.done and p.timed_out and p.copies == 1


def test_a_failing_live_view_does_not_stop_the_station(rig):
    st, radio, robots, clock, wall, rx = rig

    def broken(kind, rid, msg):
        raise RuntimeError("a view that fails")

    st.on_message = broken
    radio.inbox.append((robots[1].encode(RobotStatus(1, 1.0, (1.0, 1.0, 0.0), (1.0, 1.0), 1, 0, 1.0, 0, 0, 3, 0)),
                        RadioMeta(0.0, "r1")))
    st.step()
    assert st.callback_errors == 1 and st.robots[1].status is not None
    radio.sent.clear()
    clock.t += 0.3
    st.step()
    assert radio.sent  # the heartbeat goes on


def test_two_stations_never_share_a_session(rig):
    st, radio, *_ = rig
    other = Station(st.cfg, ListRadio(), log=None)
    assert st.session != other.session


def test_a_station_key_equal_to_the_team_key_is_refused_on_both_sides(station_files, tmp_path):  # noqa: F811
    from qbot_runtime.config.robot_file import load_robot_config
    from qbot_runtime.config.station_file import load_station_config
    from qbot_runtime.runtime.robot_runtime import station_key_for
    from qbot_runtime.tools.station import station_codec

    cfg, team_key = station_files
    folder = cfg.path.parent
    (folder / "robot1.yaml").write_text(
        "robot_id: 1\nscenario: scenario.yaml\ndevices: {radio: 'udp://127.0.0.1:1', mocap: 'natnet://127.0.0.1', "
        "sensor: 'serial-sensor:///dev/null', base: 'kobuki:///dev/null'}\nsecurity: {key_file: team.key}\n"
        "station: {key_file: team.key}\n")
    rc = load_robot_config(folder / "robot1.yaml")
    with pytest.raises(ConfigError, match="the station key is the team key"):
        station_key_for(rc, team_key)
    (folder / "station.yaml").write_text(cfg.path.read_text().replace("key_file: station.key", "key_file: team.key"))
    with pytest.raises(ConfigError, match="the station key is the team key"):
        station_codec(load_station_config(folder / "station.yaml"))
    (folder / "robot2.yaml").write_text((folder / "robot1.yaml").read_text().replace("robot_id: 1", "robot_id: 2")
                                        .replace("station: {key_file: team.key}", "station: {}"))
    with pytest.raises(ConfigError, match="station.key_file"):  # no station key at all: a clear error
        load_robot_config(folder / "robot2.yaml")


def test_web_origin_without_web_is_one_line_and_exit_2(station_files, capsys):  # noqa: F811
    from qbot_runtime.tools.cli import main

    cfg, _ = station_files
    assert main(["station", str(cfg.path), "--web-origin", "https://app.foxglove.dev"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--web-origin needs --web" in err[0]
