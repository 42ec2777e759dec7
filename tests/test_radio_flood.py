"""A radio flood (issue 9, item 3): the loop reads a bounded number of frames a tick, the rest
is dropped and counted, nothing of the flood is accepted, and real neighbours still get in.

Loopback only (127.0.0.1); the flood comes from a separate process. Nothing here asserts a
time: that the loop keeps its rate under a flood is shown by
``python -m qbot_runtime.tools.bench_loop --flood forged|random``. The flood is started and
stopped by the loop's ticks, not by the clock: on a loaded machine the loop can start seconds
after the flooder is ready (the full collection of ``quiet_gc`` over a big test process), and a
flood timed from "ready" could then be over before the loop read anything fresh (issue 22).
"""

from __future__ import annotations

import bisect
import dataclasses
import hashlib
import json
import socket
import subprocess
import sys
import threading
import time

import pytest

from qbot_runtime.runtime.failsafe import Mode
from qbot_runtime.comm.mavlink_codec import MavlinkCodec, load_key
from qbot_runtime.runtime.node import RobotNode
from qbot_runtime.comm.packets import StateMessage
from qbot_runtime.ports import Radio, RadioCounters, RadioMeta
from qbot_runtime.config.robot_file import dump_robot_file, load_robot_config
from qbot_runtime.runtime.robot_runtime import RobotRuntime
from sim_backend.inprocess.world import SIM_SIGNING_START, World

from .conftest import CONFIG, short_case1
from .test_udp_radio import free_port

KEY = hashlib.sha256(b"flood test key").digest()
WRONG = hashlib.sha256(b"the attacker's key").digest()


class ListRadio(Radio):
    """A radio whose poll() takes no limit and hands out everything queued (as the in-process
    simulator's does)."""

    def __init__(self):
        self.queue: list = []
        self.counters = RadioCounters()

    def send(self, payload: bytes) -> None:
        self.counters.sent += 1

    def poll(self):
        out, self.queue = self.queue, []
        return out

    @property
    def max_payload(self) -> int:
        return 84


def _node(radio, codec_wall):
    """Robot 1 of a short case 1 (3 robots, so the default budget is 2 + 2 = 4) behind
    its simulated mocap, sensor and base, on ``radio``."""
    w = World(short_case1(), 1)
    n = w.nodes[0]
    codec = MavlinkCodec(1, key=KEY, clock=codec_wall, team=(1, 2, 3), start=SIM_SIGNING_START - 1.0)
    return RobotNode(n.core, n.mocap, n.sensor, n.base, radio, codec)


def test_the_node_reads_at_most_its_budget_and_leaves_the_rest_to_the_radio():
    port, peer_port = free_port(), free_port()
    from drivers.udp_radio import UdpRadio

    radio = UdpRadio("127.0.0.1", port, peers=[("127.0.0.1", peer_port)])
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", peer_port))
    try:
        node = _node(radio, lambda: SIM_SIGNING_START + 1.0)
        assert node.rx_budget == 4
        forger = MavlinkCodec(3, key=WRONG, clock=lambda: SIM_SIGNING_START + 1.0)
        real = MavlinkCodec(2, key=KEY, clock=lambda: SIM_SIGNING_START + 1.0)
        frames = [forger.encode(StateMessage(3, 0.0, (9.0, 9.0), (0, 0), (0, 0), i, i)) for i in range(30)]
        frames.append(real.encode(StateMessage(2, 0.0, (4.0, 3.0), (0, 0), (15.0, 15.0), 1, 1)))
        for f in frames:
            peer.sendto(f, radio.address)
        time.sleep(0.05)
        inp = node.sense(0.0)
        assert radio.counters.received == 4 and node.codec.counters.bad_signature == 4 and not inp.messages
        ticks = 1
        while not inp.messages and ticks < 20:
            inp = node.sense(ticks * 0.001)
            ticks += 1
        assert ticks == 8  # 31 frames at 4 a tick: the real one comes out in the eighth
        assert [m.sender for m in inp.messages] == [2] and inp.messages[0].position == (4.0, 3.0)
        assert node.codec.counters.bad_signature == 30 and node.rx_over_budget == 0
    finally:
        radio.close()
        peer.close()


def test_from_a_radio_without_a_limit_the_frames_beyond_the_budget_are_dropped_and_counted():
    radio = ListRadio()
    wall = lambda: SIM_SIGNING_START + 1.0  # noqa: E731
    node = _node(radio, wall)
    real = MavlinkCodec(2, key=KEY, clock=wall)
    junk = [(bytes([0xFD]) + bytes(40), RadioMeta(0.0, "x")) for _ in range(20)]
    radio.queue = junk + [(real.encode(StateMessage(2, 0.0, (4.0, 3.0), (0, 0), (15.0, 15.0), 1, 1)),
                           RadioMeta(0.0, "robot2"))]
    inp = node.sense(0.0)
    assert node.rx_over_budget == 21 - 4 and node.bad_packets == 3  # the newest 4 were decoded
    assert [m.sender for m in inp.messages] == [2]


# -- the real runtime on the emulators, flooded from another process ---------------------------
FLOODER = r"""
import json, socket, sys, threading, time
import numpy as np
from qbot_runtime.comm.mavlink_codec import MavlinkCodec
from qbot_runtime.comm.packets import StateMessage

port, peer_port, key, x, y = int(sys.argv[1]), int(sys.argv[2]), bytes.fromhex(sys.argv[3]), \
    float(sys.argv[4]), float(sys.argv[5])
rng = np.random.default_rng(2024)
wrong = rng.bytes(32)
forgers = {i: MavlinkCodec(i, key=wrong) for i in (2, 3)}
pool = []
for k in range(512):
    sender = 2 + k % 2
    pool.append(forgers[sender].encode(StateMessage(sender, 0.0, (float(rng.uniform(0, 4)), float(rng.uniform(0, 4))),
                                                    (0.0, 0.0), (1.0, 1.0), k & 255, k & 255)))
    pool.append(rng.bytes(int(rng.integers(8, 85))))

def bound(p):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    s.bind(("127.0.0.1", p))
    return s

legit, flood = bound(peer_port), bound(peer_port)  # the flood spoofs robot 2's own address
codec = MavlinkCodec(2, key=key)
dest = ("127.0.0.1", port)
stop = threading.Event()

def commands():  # "stop" (or the test's end: EOF) ends the flood
    for line in sys.stdin:
        if line.strip() == "stop":
            break
    stop.set()

print("ready", flush=True)
if sys.stdin.readline().strip() != "go":
    sys.exit(0)
threading.Thread(target=commands, daemon=True).start()
sent = legit_sent = 0
t0 = time.monotonic()
i = 0
batch = 0
while not stop.is_set():  # one real frame of robot 2 among every 48 datagrams
    legit.sendto(codec.encode(StateMessage(2, 0.0, (x, y), (0.0, 0.0), (2.0, 2.0), legit_sent & 255,
                                           legit_sent & 255)), dest)
    legit_sent += 1
    for _ in range(47):
        flood.sendto(pool[i], dest)
        i = (i + 1) % len(pool)
        sent += 1
    batch += 1
    if batch % 10 == 0:  # 480 datagrams per 4 ms: 120 000 a second, 60 times what the loop reads,
        ahead = t0 + batch * 0.0004 - time.monotonic()  # without taking a whole core of the two
        if ahead > 0:
            time.sleep(ahead)
print(json.dumps({"sent": sent, "legit_sent": legit_sent, "seconds": time.monotonic() - t0}), flush=True)
"""
#: the flood's schedule in the loop's ticks (500 Hz here): it starts once the loop runs, lasts
#: FLOOD_TICKS, and the loop goes on for DRAIN_TICKS after the flooder stopped, to read what
#: the kernel still holds (78 datagrams at 4 a tick: 20 ticks) and with it the kernel's last
#: drop count
WARMUP_TICKS, FLOOD_TICKS, DRAIN_TICKS = 50, 1000, 100
#: the controller gives up (and the test fails) if a step takes longer than this, s
STEP_TIMEOUT = 120.0


@pytest.fixture
def emulation(tmp_path):
    """The emulators in a process of their own (``qbot emulate``), as on a robot, where the mocap
    server and the air are other machines and their threads do not share the robot's GIL.
    The run keeps the default failsafe timeouts: a one-tick mocap_stale HOLD at the first tick
    (1 run in 3 here, from the garbage collection just before the loop) was the runtime's own,
    fixed by RobotRuntime.SETTLE.

    Yields the folder of the robot files ``qbot emulate`` wrote."""
    import signal

    out = tmp_path / "dev"
    proc = subprocess.Popen([sys.executable, "-m", "qbot_runtime.tools.cli", "emulate",
                             str(CONFIG / "paper_experiment.yaml"), "--out", str(out), "--seed", "3",
                             "--set", "sim.dt=0.002", "--set", "particle_filter.particles=1000",
                             "--set", "failsafe.watchdog_timeout=1.0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        line = ""
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if line.strip() == "ready" or not line:
                break
        assert line.strip() == "ready", proc.stderr.read() if proc.poll() is not None else line
        yield out
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _mocap_gaps(frames, transitions) -> list[dict]:
    """For each HOLD, the mocap frames around it: how long the robot's driver went without one
    (``received``) and how long the emulated mocap server went without sending (``sent``), s."""
    frames = sorted(frames)
    out = []
    for tr in transitions:
        i = bisect.bisect_left(frames, (tr.t,))
        if 0 < i < len(frames):
            (r1, s1), (r2, s2) = frames[i - 1], frames[i]
            out.append({"cause": str(tr.cause), "pose_age": round(tr.t - r1, 4), "received": round(r2 - r1, 4),
                        "sent": round(s2 - s1, 4)})
    return out


def test_the_runtime_keeps_running_under_a_flood_and_accepts_none_of_it(emulation, tmp_path):
    port, peer_port = free_port(), free_port()
    rc = load_robot_config(emulation / "robot1.yaml")
    devices = dataclasses.replace(rc.file.devices, radio=f"udp://127.0.0.1:{port}?peers=127.0.0.1:{peer_port}")
    path = rc.path.with_name("robot1-udp.yaml")
    path.write_text(dump_robot_file(dataclasses.replace(rc.file, devices=devices)))
    rc = load_robot_config(path)
    r2 = next(r for r in rc.scenario.robots if r.id == 2)
    key = load_key(rc.resolve(rc.file.security.key_file))
    rt = RobotRuntime(rc, status=False)
    with rt:
        accepted = []
        decode = rt.codec.decode

        def recording(data, source=""):
            msg = decode(data, source)
            accepted.append(msg)
            return msg

        rt.codec.decode = recording  # what the node took, frame by frame
        ticks = [0]
        tick = rt.tick

        def counting(k, deadline):
            ticks[0] += 1
            return tick(k, deadline)

        rt.tick = counting  # the loop is built in run(), from this attribute
        # (received, server time) of every mocap frame, so that a HOLD says where the gap was:
        # at the emulated mocap server or in this process (the NatNet driver's internals: if they
        # change, the failure message only goes without it)
        frames: list = []
        mocap = getattr(rt.devices["mocap"], "_dev", rt.devices["mocap"])
        on_frame, now = getattr(mocap, "_on_frame", None), getattr(mocap, "_now", None)
        if on_frame is not None and now is not None:
            def recording_frames(frame):
                frames.append((now(), frame.timestamp))
                return on_frame(frame)

            mocap._on_frame = recording_frames
        flooder = subprocess.Popen([sys.executable, "-c", FLOODER, str(port), str(peer_port), key.hex(),
                                    repr(r2.position[0]), repr(r2.position[1])],
                                   stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        schedule: dict = {}

        def wait_ticks(n):
            end = time.monotonic() + STEP_TIMEOUT
            while ticks[0] < n:
                if time.monotonic() > end or rt.stop_event.is_set():
                    raise TimeoutError(f"the loop did not reach tick {n} (at {ticks[0]})")
                time.sleep(0.005)

        def control():  # go, FLOOD_TICKS of flood, stop, DRAIN_TICKS, end of the loop
            try:
                wait_ticks(WARMUP_TICKS)
                schedule["go"] = ticks[0]
                flooder.stdin.write("go\n")
                flooder.stdin.flush()
                wait_ticks(schedule["go"] + FLOOD_TICKS)
                flooder.stdin.write("stop\n")
                flooder.stdin.flush()
                schedule["report"] = flooder.stdout.readline()  # written once the flood has ended
                schedule["stopped"] = ticks[0]
                wait_ticks(schedule["stopped"] + DRAIN_TICKS)
            except BaseException as exc:  # noqa: BLE001 - reported by the test below
                schedule["error"] = repr(exc)
            finally:
                rt.stop_event.set()

        guard = threading.Timer(4 * STEP_TIMEOUT, rt.stop_event.set)  # whatever happens, the loop ends
        try:
            assert flooder.stdout.readline().strip() == "ready", flooder.stderr.read()
            controller = threading.Thread(target=control, daemon=True)
            controller.start()
            guard.start()
            rt.run(duration=None)
            controller.join(timeout=STEP_TIMEOUT)
            _out, err = flooder.communicate(timeout=30)
        finally:
            guard.cancel()
            rt.stop_event.set()  # the controller's waits end with it
            if flooder.poll() is None:
                flooder.kill()
        radio = rt.devices["radio"]
        kernel_drops = radio.kernel_drops
        node, codec, st = rt.node, rt.codec, rt.stats
    assert "error" not in schedule and schedule.get("report"), (schedule, err)
    sent = json.loads(schedule["report"])
    c = codec.counters
    assert st.ticks > 0 and sent["sent"] > 10 * st.ticks  # the flood was far more than the loop could read
    # it completed and stayed in RUN throughout
    assert rt.mode is Mode.RUN and rt.supervisor.failsafe.transition_count == 0, \
        (rt.supervisor.failsafe.transitions, _mocap_gaps(frames, rt.supervisor.failsafe.transitions))
    # the flood reached the decoder and none of it was taken
    assert c.bad_signature > 0 and c.malformed > 0
    assert 0 < c.accepted == len(accepted) <= sent["legit_sent"] and c.unsigned_accepted == 0
    assert {m.sender for m in accepted} == {2}  # only forged frames claimed robot 3
    assert all(m.position == pytest.approx(r2.position, abs=1e-6) for m in accepted)  # robot 2's real state
    # a bounded amount of work a tick, and every datagram beyond it dropped and counted
    decoded = c.accepted + c.dropped
    assert node.rx_budget == (3 - 1) + 2 and decoded <= st.ticks * node.rx_budget
    # every datagram of the flooder was read or dropped by the kernel, and counted. The flood ended
    # DRAIN_TICKS before the loop, so the kernel's count came with the last frames; what it cannot
    # count are the drops after the last datagram it queued, while the loop was stalled as the
    # flood ended: 0.0-0.8 % measured (0.8 % with both cores busy), so 5 % is the margin
    total = sent["sent"] + sent["legit_sent"]
    assert node.rx_over_budget == 0 and decoded == radio.counters.received
    assert 0.95 * total <= kernel_drops + radio.counters.received <= total
