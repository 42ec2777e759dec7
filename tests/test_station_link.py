"""A station-run robot's phases and command handling (StationLink), and the failsafe's station causes."""

from __future__ import annotations

import pytest

from qbot_runtime.comm.station_messages import AckResult, Command, Phase, StationCommand, StationHeartbeat
from qbot_runtime.config.scenario import FailsafeConfig
from qbot_runtime.runtime.failsafe import Cause, Failsafe, Mode, Observation
from qbot_runtime.runtime.station_link import CAUSE_CODES, StationLink, cause_code, cause_name

SID = 250
SESSION = 1_800_000_000


class Wall:
    def __init__(self, t=1_800_000_100.0):
        self.t = t

    def __call__(self):
        return self.t


def cmd(seq, command, targets=None, start=0.0, session=SESSION):
    return StationCommand(SID, session, seq, command, None if targets is None else frozenset(targets), start)


def tick(link, t, messages=(), mode="RUN", cause=None, active=()):
    """One tick of the runtime's use of the link: receive, before, (failsafe), after."""
    link.receive(list(messages), t)
    si = link.before_decide(t)
    link.after_decide(t, mode, cause, active)
    return si, link.take_acks()


def test_waits_until_armed_and_started_at_the_commanded_utc_time():
    wall = Wall()
    link = StationLink(1, SID, 1.0, wall)
    si, acks = tick(link, 0.0, [StationHeartbeat(SID, 0.0, SESSION)])
    assert not si.running and link.phase is Phase.WAITING and acks == []
    si, acks = tick(link, 0.01, [cmd(1, Command.START, start=wall() + 1)])  # START before ARM: refused
    assert [a.result for a in acks] == [AckResult.REFUSED] and cause_name(acks[0].cause) == "not_armed"
    si, acks = tick(link, 0.02, [cmd(2, Command.ARM)])
    assert link.phase is Phase.ARMED and acks[0].result == AckResult.DONE and acks[0].phase == Phase.ARMED
    start = wall() + 0.5
    si, acks = tick(link, 0.03, [cmd(3, Command.START, start=start)])
    assert link.phase is Phase.STARTING and not si.running and acks[0].result == AckResult.DONE
    wall.t = start - 1e-4
    assert not tick(link, 0.5, [StationHeartbeat(SID, 0.5, SESSION)])[0].running
    wall.t = start + 2e-4  # the first tick whose wall clock reached the start time
    si, _ = tick(link, 0.501)
    assert si.running and link.phase is Phase.RUNNING and link.started_t == 0.501
    events = [e for e in link.take_events() if e["event"] == "phase"]
    assert [(e["from"], e["to"]) for e in events] == [("waiting", "armed"), ("armed", "starting"), ("starting", "running")]


def test_arm_is_refused_while_a_failsafe_cause_holds_or_after_a_stop():
    link = StationLink(1, SID, 1.0, Wall())
    tick(link, 0.0, mode="HOLD", cause="no_pose", active=("no_pose",))  # the failsafe's last decision
    _, acks = tick(link, 0.01, [cmd(1, Command.ARM)], mode="HOLD", cause="no_pose", active=("no_pose",))
    assert acks[0].result == AckResult.REFUSED and cause_name(acks[0].cause) == "no_pose"
    assert link.phase is Phase.WAITING
    tick(link, 0.02, mode="STOP", cause="hold_timeout")
    _, acks = tick(link, 0.03, [cmd(2, Command.ARM)], mode="STOP", cause="hold_timeout")
    assert acks[0].result == AckResult.REFUSED and cause_name(acks[0].cause) == "hold_timeout"


def _running(wall=None):
    wall = wall or Wall()
    link = StationLink(1, SID, 1.0, wall)
    tick(link, 0.0, [cmd(1, Command.ARM)])
    tick(link, 0.01, [cmd(2, Command.START)])  # start time 0: at once
    si, _ = tick(link, 0.02)
    assert si.running
    link.take_events()
    return link, wall


def test_resends_are_acknowledged_again_and_carried_out_once():
    link, _ = _running()
    stop = cmd(3, Command.STOP)
    si, acks = tick(link, 0.1, [stop, stop])  # two copies in one tick
    assert si.stop and [a.duplicate for a in acks] == [False]
    si, acks = tick(link, 0.2, [stop], mode="STOP", cause="station_stop")
    assert not si.stop and [(a.duplicate, a.result) for a in acks] == [(True, AckResult.DONE)]
    restart = cmd(4, Command.RESTART)
    si, acks = tick(link, 0.3, [restart], mode="RUN")  # the failsafe left STOP on this tick
    assert si.restart and acks[0].result == AckResult.DONE
    si, acks = tick(link, 0.4, [stop, restart])  # late copies of both: nothing is done again
    assert not si.stop and not si.restart and all(a.duplicate for a in acks) and len(acks) == 2
    assert link.commands == 4 and link.duplicates == 4


def test_a_late_start_cannot_undo_a_stop_but_a_late_stop_is_still_obeyed():
    link, _ = _running()
    tick(link, 0.1, [cmd(6, Command.HOLD)])
    assert link.hold
    _, acks = tick(link, 0.2, [cmd(5, Command.RESTART)])  # older than the HOLD carried out
    assert acks[0].result == AckResult.SUPERSEDED and link.hold
    si, acks = tick(link, 0.3, [cmd(4, Command.STOP)])  # older too, but a STOP
    assert si.stop and acks[0].result == AckResult.DONE and not link.hold


def test_restart_refused_while_the_failsafe_stays_in_stop():
    link, _ = _running()
    tick(link, 0.1, [cmd(3, Command.STOP)], mode="STOP", cause="station_stop")
    _, acks = tick(link, 0.2, [cmd(4, Command.RESTART)], mode="STOP", cause="station_stop",
                   active=("mocap_stale",))
    assert acks[0].result == AckResult.REFUSED and cause_name(acks[0].cause) == "mocap_stale"


def test_commands_for_other_robots_are_ignored_and_not_acknowledged():
    link, _ = _running()
    si, acks = tick(link, 0.1, [cmd(3, Command.STOP, targets={2, 3})])
    assert not si.stop and acks == [] and link.ignored == 1
    si, acks = tick(link, 0.2, [cmd(4, Command.STOP, targets={1})])
    assert si.stop and len(acks) == 1


def test_other_senders_are_not_the_station():
    link, _ = _running()
    impostor = StationCommand(2, SESSION, 9, Command.STOP)  # the codec would already drop it
    si, acks = tick(link, 0.1, [impostor])
    assert not si.stop and acks == []


def test_the_station_silent_holds_a_running_robot_and_disarms_a_waiting_one():
    link, _ = _running()
    tick(link, 0.5, [StationHeartbeat(SID, 0.5, SESSION)])
    assert not tick(link, 1.49)[0].lost
    si, _ = tick(link, 1.5)
    assert si.lost and link.lost
    si, _ = tick(link, 1.6, [StationHeartbeat(SID, 1.6, SESSION)])
    assert not si.lost
    assert [e["event"] for e in link.take_events()] == ["station_lost", "station_heard"]
    armed = StationLink(1, SID, 1.0, Wall())
    tick(armed, 0.0, [cmd(1, Command.ARM)])
    tick(armed, 1.0)
    assert armed.phase is Phase.WAITING and not tick(armed, 1.1)[0].lost  # before the start: no failsafe cause


def test_a_new_session_is_its_own_sequence():
    link, _ = _running()
    tick(link, 0.1, [cmd(9, Command.HOLD)])
    _, acks = tick(link, 0.2, [cmd(1, Command.RESTART, session=SESSION + 60)])  # a station restarted
    assert acks[0].result == AckResult.DONE and not link.hold


def test_cause_codes_are_stable_and_cover_the_failsafe():
    assert cause_code(None) == 0 and cause_name(0) is None
    for c in Cause:
        assert cause_name(cause_code(c)) == c.value
    assert CAUSE_CODES[:3] == ("non_finite", "loop_stall", "geofence")  # the wire's order: append only
    assert cause_name(250) == "code 250"


@pytest.mark.parametrize("action, mode", [("hold", Mode.HOLD), ("stop", Mode.STOP)])
def test_failsafe_station_causes(action, mode):
    fs = Failsafe(FailsafeConfig(station_lost=action, hold_timeout=3.0))
    ok = dict(pose_age=0.01, signal_age=0.01, position=(1.0, 1.0), arena=(0, 10, 0, 10))
    assert fs.step(Observation(0.0, **ok)).mode is Mode.RUN
    lost = fs.step(Observation(0.1, station_lost=True, **ok))
    assert lost.mode is mode and lost.cause is Cause.STATION_LOST
    back = fs.step(Observation(0.2, **ok, restart_requested=True))
    assert back.mode is Mode.RUN
    d = fs.step(Observation(0.3, station_hold=True, **ok))
    assert d.mode is Mode.HOLD and d.cause is Cause.STATION_HOLD
    assert fs.step(Observation(3.31, station_hold=True, **ok)).cause is Cause.HOLD_TIMEOUT  # a long hold stops
    fs2 = Failsafe(FailsafeConfig())
    fs2.step(Observation(0.0, **ok))
    d = fs2.step(Observation(0.1, station_stop=True, **ok))
    assert d.mode is Mode.STOP and d.cause is Cause.STATION_STOP
    assert fs2.step(Observation(0.2, **ok)).mode is Mode.STOP  # latched after the one tick
    assert fs2.step(Observation(0.3, restart_requested=True, **ok)).mode is Mode.RUN


def test_a_refused_command_does_not_make_an_earlier_one_look_old():
    link, _ = _running()
    hold = cmd(5, Command.HOLD)
    link.receive([cmd(6, Command.ARM)], 0.1)  # refused: running; its seq must not supersede the HOLD
    link.before_decide(0.1)
    link.after_decide(0.1, "RUN", None)
    assert link.take_acks()[0].result == AckResult.REFUSED
    _, acks = tick(link, 0.2, [hold])
    assert acks[0].result == AckResult.DONE and link.hold


def test_restart_heard_with_a_stop_in_one_tick_is_refused_not_claimed_done():
    link, _ = _running()
    si, acks = tick(link, 0.1, [cmd(5, Command.STOP), cmd(6, Command.RESTART)], mode="STOP", cause="station_stop")
    assert si.stop and {a.command: AckResult(a.result) for a in acks} == {int(Command.STOP): AckResult.DONE,
                                                                         int(Command.RESTART): AckResult.REFUSED}


def test_a_start_heard_too_late_is_refused():
    wall = Wall()
    link = StationLink(1, SID, 1.0, wall, start_late_max=0.5)
    tick(link, 0.0, [cmd(1, Command.ARM)])
    _, acks = tick(link, 0.1, [cmd(2, Command.START, start=wall() - 0.8)])
    assert acks[0].result == AckResult.REFUSED and cause_name(acks[0].cause) == "late" and link.phase is Phase.ARMED
    _, acks = tick(link, 0.2, [cmd(3, Command.START, start=wall() - 0.2)])  # a little late: starts at once
    assert acks[0].result == AckResult.DONE and tick(link, 0.3)[0].running


def test_the_heartbeat_estop_bit_stops_a_robot_that_missed_every_stop():
    link, _ = _running()
    si, _ = tick(link, 0.1, [StationHeartbeat(SID, 0.1, SESSION, 3, 1 | 2)])
    assert si.stop and [e["event"] for e in link.take_events()] == ["estop_heartbeat"]
    si, _ = tick(link, 0.3, [StationHeartbeat(SID, 0.3, SESSION, 3, 1 | 2)], mode="STOP", cause="station_stop")
    assert not si.stop  # once; the STOP latches in the failsafe
    tick(link, 0.4, [cmd(4, Command.RESTART), StationHeartbeat(SID, 0.4, SESSION, 4, 1)])
    si, _ = tick(link, 0.5, [StationHeartbeat(SID, 0.5, SESSION, 4, 1)])
    assert not si.stop  # the station's RESTART cleared the bit


def test_sessions_in_use_are_kept_over_the_least_recently_used():
    link, _ = _running()
    tick(link, 0.1, [cmd(9, Command.HOLD)])
    for k in range(20):  # many e-stop tools' sessions
        tick(link, 0.2 + k * 0.01, [cmd(1, Command.STOP, session=5000 + k)])
        tick(link, 0.2 + k * 0.01 + 0.005, [cmd(10 + k, Command.RESTART)], mode="RUN")  # the station's session in use
    _, acks = tick(link, 1.0, [cmd(9, Command.HOLD)])
    assert acks[0].duplicate  # the live session's memory survived
