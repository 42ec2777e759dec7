"""Identity on the air (issue 9, items 4 and 5): replays to a robot that started later, its own
frames sent back, two robots with one id (over UDP and over XBee), the status line's warning,
and `qbot preflight`'s listening step. Loopback and ptys only."""

from __future__ import annotations

import hashlib
import re
import threading
import time

import numpy as np
import pytest

from qbot_runtime.device_url import open_device
from qbot_runtime.runtime.failsafe import Mode
from qbot_runtime.runtime.loop import status_line
from qbot_runtime.comm.mavlink_codec import MavlinkCodec
from qbot_runtime.runtime.node import RobotNode
from qbot_runtime.comm.packets import StateMessage
from qbot_runtime.tools.preflight import format_reports, listen, run_preflight
from qbot_runtime.config.robot_file import load_robot_config
from sim_backend.inprocess.world import World
from sim_backend.emulators.xbee_emulator import XBeeAir, XBeeModuleEmulator

from .conftest import CONFIG, short_case1
from .test_udp_radio import group  # noqa: F401 - the multicast URL fixture

KEY = hashlib.sha256(b"identity test key").digest()
T0 = 1_760_000_000.0
WAIT = 10.0


class Wall:
    def __init__(self, t=T0):
        self.t = t

    def __call__(self):
        return self.t


def state(sender, seq, pos=(1.0, 1.0)):
    return StateMessage(sender, seq * 0.01, pos, (0.0, 0.0), (2.0, 2.0), seq, seq)


def _robot1(radio, wall, start=T0 - 1.0):
    """Robot 1 of a short case 1 behind simulated mocap, sensor and base, on ``radio``; its
    codec started at ``start`` (None: now, by ``wall``)."""
    w = World(short_case1(), 1)
    n = w.nodes[0]
    return RobotNode(n.core, n.mocap, n.sensor, n.base, radio,
                     MavlinkCodec(1, key=KEY, clock=wall, team=(1, 2, 3), start=start))


def _drain(node, expect, t0=0.0):
    """sense() until ``expect`` frames went through the codec; the messages it took."""
    got, k, end = [], 0, time.monotonic() + WAIT
    c = node.codec.counters
    while c.accepted + c.dropped < expect and time.monotonic() < end:
        got += node.sense(t0 + k * 0.001).messages
        k += 1
        time.sleep(0.0005)
    return got


# -- two senders with one id -------------------------------------------------------------------
def test_two_robots_with_one_id_and_one_with_the_receivers_id_over_udp(group):
    wall = Wall()
    names = ("rx", "first2", "second2", "three", "other1")
    radios = {n: open_device("radio", group) for n in names}
    try:
        node = _robot1(radios["rx"], wall)
        senders = {"first2": MavlinkCodec(2, key=KEY, clock=wall), "second2": MavlinkCodec(2, key=KEY, clock=wall),
                   "three": MavlinkCodec(3, key=KEY, clock=wall), "other1": MavlinkCodec(1, key=KEY, clock=wall)}
        plan = []
        for i in range(20):  # the two robots 2 interleaved, 1 m apart
            plan += [("first2", state(2, i, (1.0, 1.0))), ("second2", state(2, i, (2.0, 1.0)))]
            if i % 4 == 0:
                plan += [("three", state(3, i, (1.0, 2.0))), ("other1", state(1, i))]
        for name, msg in plan:
            wall.t += 0.001
            radios[name].send(senders[name].encode(msg))
        got = _drain(node, len(plan))
        addr = {n: "%s:%d" % radios[n].address for n in names}
        c = node.codec.counters
        assert (c.accepted, c.conflict, c.own_id, c.dropped) == (25, 20, 5, 25)
        assert sorted({m.sender for m in got}) == [2, 3]
        assert all(m.position == (1.0, 1.0) for m in got if m.sender == 2)  # the first robot 2 only
        conflicts = node.conflicts
        assert sorted(conflicts) == [1, 2]
        assert conflicts[2].bound == addr["first2"] and conflicts[2].sources[addr["second2"]] == 20
        assert conflicts[1].bound == "" and conflicts[1].sources == {addr["other1"]: 5}
        assert conflicts[2].first_seen == pytest.approx(T0 + 0.002)
        assert node.conflict_count == 25
        flags = node.conflict_flags()
        assert flags == "CONFLICT ids 1,2"
        line = status_line(Mode.RUN, 999.9, 0, {"sensing": 20.0}, neighbours=2, warn=flags)
        assert line.startswith("RUN") and " | CONFLICT ids 1,2 | p99 us sens 20 | nbrs 2" in line
        assert status_line(Mode.RUN, 999.9, 0, warn="") == status_line(Mode.RUN, 999.9, 0)
        wall.t += 10.0  # nothing heard for long: the warning goes, the record stays
        assert node.conflict_flags() == "" and sorted(node.conflicts) == [1, 2]
    finally:
        for r in radios.values():
            r.close()


def test_two_xbee_modules_sending_as_one_robot_are_a_conflict():
    wall = Wall()
    a_rx, a_one, a_two = 0x0013A20040000001, 0x0013A20040000002, 0x0013A200400000F2
    opened = []
    try:
        air = XBeeAir(np.random.default_rng(0), queue_limit=64)
        opened.append(air)
        mods = {}
        for name, addr, xy in (("rx", a_rx, (0.0, 0.0)), ("one", a_one, (1.0, 0.0)), ("two", a_two, (0.0, 1.0))):
            mods[name] = XBeeModuleEmulator(air, lambda xy=xy: xy, addr).start()
            opened.append(mods[name])
        radios = {n: open_device("radio", f"xbee://{m.port}") for n, m in mods.items()}
        opened += list(radios.values())
        node = _robot1(radios["rx"], wall)
        codecs = {"one": MavlinkCodec(2, key=KEY, clock=wall), "two": MavlinkCodec(2, key=KEY, clock=wall)}
        for i in range(6):
            for name, pos in (("one", (1.0, 1.0)), ("two", (2.0, 1.0))):
                wall.t += 0.001
                radios[name].send(codecs[name].encode(state(2, i, pos)))
                time.sleep(0.012)  # one frame's time on the UART, so the air keeps their order
        got = _drain(node, 12)
        c = node.codec.counters
        assert c.accepted + c.dropped == 12 and c.accepted >= 5 and c.conflict >= 5
        assert all(m.position == (1.0, 1.0) for m in got)
        rec = node.conflicts[2]
        assert rec.bound == f"{a_one:016X}" and rec.sources[f"{a_two:016X}"] == c.conflict
    finally:
        for thing in reversed(opened):
            thing.close()


# -- replays -----------------------------------------------------------------------------------
def test_a_capture_replayed_to_a_robot_started_later_and_its_own_frames_sent_back(group):
    """Robot 2's frames recorded off the air and sent again after robot 2 exited, to a robot 1
    that started after the recording: no ghost neighbour. Robot 1's own frames sent back to
    it: refused and flagged."""
    listener = open_device("radio", group)  # the attacker's ear
    robot2 = open_device("radio", group)
    try:
        codec2 = MavlinkCodec(2, key=KEY)
        for i in range(50):
            robot2.send(codec2.encode(state(2, i)))
            time.sleep(0.001)
        end = time.monotonic() + WAIT
        capture = []
        while len(capture) < 50 and time.monotonic() < end:
            capture += [data for data, _ in listener.poll()]
            time.sleep(0.001)
        assert len(capture) == 50
    finally:
        robot2.close()
    time.sleep(0.05)
    rx = open_device("radio", group)  # robot 1 starts after the recording
    try:
        node = _robot1(rx, time.time, start=None)  # it starts now
        for data in capture:
            listener.send(data)
        got = _drain(node, 50)
        assert got == [] and node.codec.counters.replayed == 50 and 2 not in node.core.neighbours
        # its own frames, recorded and sent back at once
        own = MavlinkCodec(1, key=KEY)
        mine = [own.encode(state(1, i)) for i in range(20)]
        for data in mine:
            listener.send(data)
        assert _drain(node, 70) == []
        assert node.codec.counters.own_id == 20
        assert node.conflicts[1].sources == {"%s:%d" % listener.address: 20}
    finally:
        rx.close()
        listener.close()


# -- preflight listens -------------------------------------------------------------------------
def _send_for(radio, codec, pos, stop, period=0.01):
    i = 0
    while not stop.is_set():
        radio.send(codec.encode(state(codec.system_id, i & 0xFF, pos)))
        i += 1
        stop.wait(period)


def test_listen_reports_senders_and_fails_on_two_sources_the_own_id_and_a_far_clock(group):
    radios = [open_device("radio", group) for _ in range(5)]
    rx, two_a, two_b, three, one = radios
    stop = threading.Event()
    try:
        def run(pairs, seconds=0.6, **codec_kw):
            stop.clear()
            threads = [threading.Thread(target=_send_for, args=(r, c, (1.0, 1.0), stop), daemon=True)
                       for r, c in pairs]
            for t in threads:
                t.start()
            codec = MavlinkCodec(1, key=KEY, team=(1, 2, 3), max_age_s=1.0, start=time.time() - 10.0, **codec_kw)
            report = listen(rx, codec, seconds)
            stop.set()
            for t in threads:
                t.join()
            while rx.poll():  # what was still on the way
                pass
            return report

        clean = run([(two_a, MavlinkCodec(2, key=KEY)), (three, MavlinkCodec(3, key=KEY))])
        assert clean.problems == []
        heard = {(h.robot_id, h.source): h for h in clean.heard}
        assert set(heard) == {(2, "%s:%d" % two_a.address), (3, "%s:%d" % three.address)}
        for h in heard.values():
            assert h.frames >= 10 and h.accepted == h.frames and h.stale == 0
            lo, hi = h.clock_offset_ms
            assert -5.0 < lo <= hi < 500.0  # one clock: the offset is the time on the way

        bad = run([(two_a, MavlinkCodec(2, key=KEY)), (two_b, MavlinkCodec(2, key=KEY)),
                   (one, MavlinkCodec(1, key=KEY)),
                   (three, MavlinkCodec(3, key=KEY, clock=lambda: time.time() + 2.5, max_age_s=1.0))])
        text = "\n".join(bad.problems)
        assert "robot 2 is heard from 2 sources" in text and "%s:%d" % two_b.address in text
        assert "own id 1 is on the air from %s:%d" % one.address in text
        assert "robot 3" in text and "max_age 1 s" in text
        # its clock 2.5 s ahead, less the time the frames took on the way (a ms or so on a loaded machine)
        offset = float(re.search(r"clock is (-?[0-9.]+) s", text).group(1))
        assert -2.6 < offset < -2.4
        assert len(bad.problems) == 3
        doc = bad.as_dict()
        assert {h["robot_id"] for h in doc["heard"]} == {1, 2, 3} and doc["problems"] == bad.problems
    finally:
        stop.set()
        for r in radios:
            r.close()


def test_listen_fails_on_a_robot_running_another_version(group):
    """QBOT_INFO carries a robot's qbot-runtime version: another one on the air fails the check."""
    from qbot_runtime.comm.station_messages import RobotInfo
    from qbot_runtime.runtime.robot_runtime import software_version

    rx, tx2, tx3 = (open_device("radio", group) for _ in range(3))
    try:
        two, three = MavlinkCodec(2, key=KEY), MavlinkCodec(3, key=KEY)
        stop = threading.Event()

        def send():  # as robots do: their QBOT_INFO every so often while preflight listens
            while not stop.is_set():
                tx2.send(two.encode(RobotInfo(2, 5, "9.9.9", "robot2.mcap")))
                tx3.send(three.encode(RobotInfo(3, 5, software_version()[:8], "robot3.mcap")))
                stop.wait(0.02)

        sender = threading.Thread(target=send, daemon=True)
        sender.start()
        try:
            report = listen(rx, MavlinkCodec(1, key=KEY, team=(1, 2, 3), start=time.time() - 10.0), 0.5)
        finally:
            stop.set()
            sender.join()
        versions = {h.robot_id: h.version for h in report.heard}
        assert versions == {2: "9.9.9", 3: software_version()[:8]}
        assert len(report.problems) == 1 and "robot 2" in report.problems[0] and "9.9.9" in report.problems[0]
    finally:
        for r in (rx, tx2, tx3):
            r.close()


def test_preflight_fails_when_two_robots_share_an_id_on_the_emulated_air(tmp_path):
    from sim_backend.emulators.emulate import Emulation

    with Emulation(CONFIG / "paper_experiment.yaml", tmp_path / "dev", seed=4,
                   overrides=["particle_filter.particles=500"]) as emu:
        rc = load_robot_config(emu.robot_files[1])
        key = (emu.out / "team.key").read_bytes()
        clean = run_preflight(rc, wait_s=1.0, listen_s=0.5)
        assert all(r.ok for r in clean), [(r.kind, r.error) for r in clean]
        assert clean[0].info["listen"]["heard"] == [] and "heard no robot" in format_reports(rc, clean)
        # two more modules on the same air, both configured as robot 2
        stop = threading.Event()
        impostors, threads = [], []
        try:
            for k, addr in enumerate((0x0013A20040000A02, 0x0013A20040000B02)):
                m = XBeeModuleEmulator(emu.air, lambda k=k: (1.0 + k, 0.6), addr).start()
                r = open_device("radio", f"xbee://{m.port}")
                impostors += [m, r]
                threads.append(threading.Thread(target=_send_for, args=(r, MavlinkCodec(2, key=key), (1.1, 0.6), stop,
                                                                        0.02), daemon=True))
            for t in threads:
                t.start()
            reports = run_preflight(rc, wait_s=1.0, listen_s=1.0)
        finally:
            stop.set()
            for t in threads:
                t.join()
            for thing in reversed(impostors):
                thing.close()
        radio = reports[0]
        assert radio.kind == "radio" and not radio.ok
        assert "robot 2 is heard from 2 sources: 0013A20040000A02" in radio.error
        assert all(r.ok for r in reports[1:])
        out = format_reports(rc, reports)
        assert "[FAIL] radio" in out and "robot 2 from 0013A20040000B02" in out and "missing or failing: radio" in out
