"""NatNet mocap: the parser on hand-built packets, the planar conversion, fuzzing, and the
driver against the loopback NatNet server (unicast and multicast, NatNet 3.x and 4.x)."""

from __future__ import annotations

import math
import socket
import struct
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import natnet_protocol as nn
from drivers.natnet import NatNetMocap, planar_pose
from qbot_runtime.device_url import open_device, parse_url
from qbot_runtime.errors import DeviceInitError, PacketError
from sim_backend.emulators.natnet_server import NatNetServer, planar_to_motive

S45 = math.sqrt(0.5)
WAIT = 5.0  # generous deadline for bytes on a loaded machine, s
GROUP = "239.255.42.99"


def wait_for(pred, timeout=WAIT, step=0.005):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(step)
    return pred()


# --------------------------------------------------------------------------- hand-built packets

def header(msg_id, payload):
    return struct.pack("<HH", msg_id, len(payload)) + payload


def rb(body_id, pos, quat, err, params):
    return struct.pack("<i3f4ffh", body_id, *pos, *quat, err, params)


RB3 = rb(3, (1.0, 0.5, 2.0), (0.0, S45, 0.0, S45), 0.001, 1)
RB5 = rb(5, (-0.25, 0.0, 0.75), (0.0, 0.0, 0.0, 1.0), 0.002, 0)


def hand_frame_31():
    p = struct.pack("<i", 1234)
    p += struct.pack("<i", 1) + b"qbot1\0" + struct.pack("<i", 2) + struct.pack("<6f", 1, 2, 3, 4, 5, 6)
    p += struct.pack("<i", 1) + struct.pack("<3f", 7, 8, 9)  # legacy other markers
    p += struct.pack("<i", 2) + RB3 + RB5
    p += struct.pack("<i", 1) + struct.pack("<ii", 9, 1) + rb(90, (0, 0, 0), (0, 0, 0, 1), 0.0, 1)
    p += struct.pack("<i", 1) + struct.pack("<i3ffhf", (3 << 16) | 1, 1, 2, 3, 0.014, 0, 0.0001)
    p += struct.pack("<i", 1) + struct.pack("<iii2f", 11, 1, 2, 0.5, 0.25)  # force plate
    p += struct.pack("<i", 0)  # devices
    p += struct.pack("<IIdQQQh", 7, 8, 12.5, 100, 200, 300, 2)
    return header(7, p)


def sized(count, items):
    return struct.pack("<iI", count, len(items)) + items


def hand_frame_41():
    p = struct.pack("<i", 99)
    p += sized(1, b"all\0" + struct.pack("<i", 1) + struct.pack("<3f", 1, 2, 3))
    p += sized(0, b"")
    p += sized(2, RB3 + RB5)
    p += sized(0, b"")
    p += sized(1, struct.pack("<iii", 4, 0, 0))  # one asset with no bodies or markers
    p += sized(1, struct.pack("<i3ffhf", 7, 1, 2, 3, 0.014, 0, 0.0001))
    p += sized(0, b"")
    p += sized(1, struct.pack("<iii3f", 2, 1, 3, 1, 2, 3))  # a device, one channel of 3
    p += struct.pack("<IIdQQQIIh", 1, 2, 3.25, 10, 20, 30, 40, 50, 3)
    return header(7, p)


def check_bodies(frame):
    assert [b.id for b in frame.rigid_bodies] == [3, 5]
    b3, b5 = frame.rigid_bodies
    assert b3.position == pytest.approx((1.0, 0.5, 2.0))
    assert b3.orientation == pytest.approx((0.0, S45, 0.0, S45), abs=1e-7)
    assert b3.mean_error == pytest.approx(0.001)
    assert b3.valid is True and b5.valid is False
    assert b5.position == pytest.approx((-0.25, 0.0, 0.75))
    assert frame.body(5) is b5 and frame.body(4) is None


def test_frame_31_by_hand():
    msg_id, payload = nn.split_packet(hand_frame_31())
    assert msg_id == nn.NAT_FRAMEOFDATA
    f = nn.parse_frame(payload, (3, 1))
    assert f.frame_number == 1234
    check_bodies(f)
    assert (f.timecode, f.timecode_sub, f.timestamp) == (7, 8, 12.5)
    assert (f.stamp_mid_exposure, f.stamp_data_received, f.stamp_transmit) == (100, 200, 300)
    assert f.precision_timestamp is None
    assert f.params == 2 and f.models_changed


def test_frame_41_by_hand():
    f = nn.parse_frame(nn.split_packet(hand_frame_41())[1], (4, 1))
    assert f.frame_number == 99
    check_bodies(f)
    assert f.timestamp == 3.25 and f.stamp_transmit == 30
    assert f.precision_timestamp == (40, 50)
    assert f.params == 3 and f.models_changed


def test_frame_trailing_end_of_data_tag_is_ignored():
    pkt = hand_frame_31()
    payload = nn.split_packet(pkt)[1] + b"\0\0\0\0"
    assert nn.parse_frame(payload, (3, 1)).timestamp == 12.5


def test_frame_41_section_size_must_match():
    good = hand_frame_41()
    # the same frame but the rigid body section's byte size covers a third body its count omits
    bad = good.replace(sized(2, RB3 + RB5), struct.pack("<iI", 2, 3 * 38) + RB3 + RB5 + RB5)
    assert len(bad) == len(good) + 38
    bad = struct.pack("<HH", 7, len(bad) - 4) + bad[4:]
    with pytest.raises(PacketError, match="rigid body section"):
        nn.parse_frame(nn.split_packet(bad)[1], (4, 1))


def test_frame_in_the_wrong_framing_is_a_packet_error():
    with pytest.raises(PacketError):
        nn.parse_frame(nn.split_packet(hand_frame_41())[1], (3, 1))


def test_split_packet_checks_the_byte_count():
    with pytest.raises(PacketError):
        nn.split_packet(b"\x07\x00")
    with pytest.raises(PacketError):
        nn.split_packet(struct.pack("<HH", 7, 10) + b"123")
    assert nn.split_packet(struct.pack("<HH", 7, 3) + b"12345") == (7, b"123")


def test_server_info_by_hand():
    payload = b"Motive".ljust(256, b"\0") + bytes([3, 1, 2, 0]) + bytes([4, 1, 0, 0])
    info = nn.parse_server_info(payload + struct.pack("<QHB4B", 10_000_000, 1511, 1, 239, 255, 42, 99))
    assert info.app_name == "Motive"
    assert info.app_version == (3, 1, 2, 0) and info.natnet_version == (4, 1, 0, 0)
    assert (info.clock_frequency, info.data_port, info.multicast, info.multicast_group) == (
        10_000_000, 1511, True, GROUP)
    old = nn.parse_server_info(payload)
    assert old.natnet_version == (4, 1, 0, 0) and old.data_port is None
    with pytest.raises(PacketError):
        nn.parse_server_info(payload[:263])


def rb_desc(name, body_id, markers, v4):
    out = name.encode() + b"\0" + struct.pack("<ii3f", body_id, -1, 0, 0, 0) + struct.pack("<i", len(markers))
    out += b"".join(struct.pack("<3f", *m) for m in markers) + b"".join(struct.pack("<i", k) for k in range(len(markers)))
    if v4:
        out += b"".join(f"m{k}".encode() + b"\0" for k in range(len(markers)))
    return out


def test_model_def_31_by_hand():
    items = [struct.pack("<i", 0) + b"qbot1\0" + struct.pack("<i", 2) + b"a\0b\0",
             struct.pack("<i", 1) + rb_desc("qbot1", 7, [(0.1, 0, 0), (0, 0.1, 0)], False),
             struct.pack("<i", 2) + b"skel\0" + struct.pack("<ii", 30, 1) + rb_desc("bone", 31, [], False),
             struct.pack("<i", 5) + b"cam\0" + struct.pack("<7f", 0, 0, 0, 0, 0, 0, 1),
             struct.pack("<i", 1) + rb_desc("qbot2", 8, [(0.1, 0, 0)], False)]
    model = nn.parse_model_def(struct.pack("<i", len(items)) + b"".join(items), (3, 1))
    assert model.rigid_bodies == {7: "qbot1", 8: "qbot2"} and model.complete
    # an unknown description type cannot be skipped before 4.1: what was read so far is kept
    items.insert(2, struct.pack("<i", 42) + b"????")
    model = nn.parse_model_def(struct.pack("<i", len(items)) + b"".join(items), (3, 1))
    assert model.rigid_bodies == {7: "qbot1"} and not model.complete


def test_model_def_41_by_hand():
    def desc(kind, body):
        return struct.pack("<iI", kind, len(body)) + body
    items = [desc(0, b"qbot1\0" + struct.pack("<i", 1) + b"a\0"),
             desc(1, rb_desc("qbot1", 7, [(0.1, 0, 0)], True)),
             desc(6, b"asset\0" + b"\x00" * 12),
             desc(42, b"unknown but sized"),
             desc(1, rb_desc("qbot2", 8, [], True))]
    model = nn.parse_model_def(struct.pack("<i", len(items)) + b"".join(items), (4, 1))
    assert model.rigid_bodies == {7: "qbot1", 8: "qbot2"} and model.complete


def test_connect_request_layout():
    pkt = nn.connect_request((4, 1, 0, 0))
    assert struct.unpack_from("<HH", pkt) == (0, 271) and len(pkt) == 275
    assert pkt[4:8] == b"Ping" and pkt[4 + 265:4 + 269] == bytes([4, 1, 0, 0])
    assert nn.request(nn.NAT_KEEPALIVE) == b"\x0a\x00\x00\x00"


def test_versions():
    assert nn.parse_version("4.1") == (4, 1, 0, 0)
    assert nn.parse_version("3.0.0.0") == (3, 0, 0, 0)
    for bad in ("2.10", "x", "4.1.0.0.0", "5.0", "4.300"):
        with pytest.raises(PacketError):
            nn.parse_version(bad)


@pytest.mark.parametrize("version", [(3, 0), (3, 1), (4, 0), (4, 1)])
def test_emulator_frames_parse(version):
    srv = NatNetServer(lambda: [], natnet_version=version)
    try:
        bodies = [(1, "qbot1", 1.25, -0.5, 0.75, True), (2, "qbot2", 0.0, 2.0, -3.0, False)]
        f = nn.parse_frame(nn.split_packet(srv.frame(bodies, 17, 4.5))[1], version)
        assert f.frame_number == 17 and f.timestamp == 4.5
        assert f.body(1).position == pytest.approx((1.25, 0.0, 0.5)) and f.body(1).valid
        assert not f.body(2).valid
        assert (f.precision_timestamp is not None) == (version[0] == 4)
        model = nn.parse_model_def(nn.split_packet(srv.model_def(bodies))[1], version)
        assert model.rigid_bodies == {1: "qbot1", 2: "qbot2"} and model.complete
    finally:
        srv.close()


# --------------------------------------------------------------------------- planar pose

def test_y_up_hand_computed():
    # 90 deg about +Y turns the body's +X to -Z, which is planar +y: yaw = +pi/2
    assert planar_pose((1.0, 0.3, 2.0), (0.0, S45, 0.0, S45), "y") == pytest.approx((1.0, -2.0, math.pi / 2, True))
    x, y, yaw, ok = planar_pose((0, 0, 0), (0.0, 1.0, 0.0, 0.0), "y")  # 180 deg
    assert abs(yaw) == pytest.approx(math.pi) and ok
    s, c = math.sin(math.pi / 8), math.cos(math.pi / 8)  # -45 deg about +Y
    assert planar_pose((0, 0, 0), (0.0, -s, 0.0, c), "y")[2] == pytest.approx(-math.pi / 4)
    assert planar_pose((0, 0, 0), (0.0, 2.0, 0.0, 2.0), "y")[2] == pytest.approx(math.pi / 2)  # not unit
    # a roll about the body's own X axis does not move the heading
    s, c = math.sin(math.radians(10)), math.cos(math.radians(10))
    assert planar_pose((0, 0, 0), (s, 0.0, 0.0, c), "y")[2] == pytest.approx(0.0, abs=1e-12)
    # q = q_y(90 deg) * q_x(20 deg) = (c1 s2, s1 c2, -s1 s2, c1 c2): heading still planar +y
    s1 = c1 = S45
    assert planar_pose((0, 0, 0), (c1 * s, s1 * c, -s1 * s, c1 * c), "y")[2] == pytest.approx(math.pi / 2)


def test_z_up_hand_computed():
    s, c = math.sin(math.radians(15)), math.cos(math.radians(15))  # 30 deg about +Z
    assert planar_pose((1.0, 2.0, 0.3), (0.0, 0.0, s, c), "z") == pytest.approx((1.0, 2.0, math.pi / 6, True))
    # q = q_z(90 deg) * q_x(20 deg) = (c1 s2, s1 s2, s1 c2, c1 c2): heading world +Y
    s2, c2 = math.sin(math.radians(10)), math.cos(math.radians(10))
    q = (S45 * s2, S45 * s2, S45 * c2, S45 * c2)
    assert planar_pose((0, 0, 0), q, "z")[2] == pytest.approx(math.pi / 2)
    # the same quaternion read as Y-up is a different yaw: the axis matters
    assert planar_pose((0, 0, 0), q, "y")[2] != pytest.approx(math.pi / 2)


def test_degenerate_poses_are_not_valid_and_not_nan():
    assert planar_pose((1, 2, 3), (0, 0, 0, 0), "y") == (1.0, -3.0, 0.0, False)
    x, y, yaw, ok = planar_pose((float("nan"), 0, 1), (0, 0, 0, 1), "y")
    assert not ok and (x, y, yaw) == (0.0, -1.0, 0.0)
    assert planar_pose((0, 0, 0), (float("inf"), 0, 0, 1), "z")[3] is False


def test_emulator_quaternions_hand_computed():
    pos, q = planar_to_motive(1.0, 2.0, math.pi / 2, "y", 0.1)
    assert pos == pytest.approx((1.0, 0.1, -2.0)) and q == pytest.approx((0.0, S45, 0.0, S45))
    pos, q = planar_to_motive(1.0, 2.0, math.pi / 2, "z")
    assert pos == pytest.approx((1.0, 2.0, 0.0)) and q == pytest.approx((0.0, 0.0, S45, S45))


@given(x=st.floats(-50, 50), y=st.floats(-50, 50), yaw=st.floats(-math.pi + 1e-6, math.pi - 1e-6),
       up=st.sampled_from(["y", "z"]))
def test_emulator_and_driver_conventions_agree(x, y, yaw, up):
    pos, q = planar_to_motive(x, y, yaw, up, 0.2)
    px, py, pyaw, ok = planar_pose(pos, q, up)
    assert ok and px == pytest.approx(x) and py == pytest.approx(y)
    assert math.remainder(pyaw - yaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


# --------------------------------------------------------------------------- fuzzing the parser

VERSIONS = [(3, 0), (3, 1), (4, 0), (4, 1)]


@given(data=st.binary(max_size=400), version=st.sampled_from(VERSIONS))
def test_random_bytes_only_raise_packet_error(data, version):
    for parse in (nn.parse_frame, nn.parse_model_def, nn.parse_server_info):
        try:
            parse(data, version) if parse is not nn.parse_server_info else parse(data)
        except PacketError:
            pass
    try:
        nn.split_packet(data)
    except PacketError:
        pass


def emulator_packets(version):
    srv = NatNetServer(lambda: [], natnet_version=version)
    try:
        bodies = [(1, "qbot1", 1.25, -0.5, 0.75, True), (2, "qbot2", 0.0, 2.0, -3.0, True)]
        return srv.frame(bodies, 5, 2.0), srv.model_def(bodies)
    finally:
        srv.close()


PACKETS = {v: emulator_packets(v) for v in VERSIONS}


@pytest.mark.parametrize("version", [(3, 1), (4, 1)])
def test_every_truncation_of_a_frame_is_rejected(version):
    frame, model = PACKETS[version]
    payload = nn.split_packet(frame)[1]
    for cut in range(len(payload)):
        with pytest.raises(PacketError):
            nn.parse_frame(payload[:cut], version)
    for cut in range(len(frame)):  # cut datagrams fail on the byte count already
        with pytest.raises(PacketError):
            nn.split_packet(frame[:cut])


@given(version=st.sampled_from(VERSIONS), which=st.integers(0, 1), data=st.data())
def test_bit_flips_only_raise_packet_error(version, which, data):
    pkt = bytearray(PACKETS[version][which])
    for bit in data.draw(st.lists(st.integers(0, len(pkt) * 8 - 1), min_size=1, max_size=4)):
        pkt[bit // 8] ^= 1 << (bit % 8)
    try:
        msg_id, payload = nn.split_packet(bytes(pkt))
        nn.parse_frame(payload, version)
        nn.parse_model_def(payload, version)
    except PacketError:
        pass


# --------------------------------------------------------------------------- driver on loopback

class FakeClock:
    def __init__(self, t=100.0):
        self.t = t

    def now(self):
        return self.t

    def sleep_until(self, deadline):
        self.t = max(self.t, deadline)


class World:
    """Two robots whose poses and tracking the tests change."""

    def __init__(self):
        self.robots = {1: ["qbot1", 1.25, -0.5, 0.75, True], 2: ["qbot2", -2.0, 0.5, -2.5, True]}

    def __call__(self):
        return [(i, *r) for i, r in self.robots.items()]


def url_for(srv, body, **extra):
    opts = {"rigid_body": body, "command_port": srv.command_port, "local": "127.0.0.1", "timeout": 2.0}
    if srv.multicast:
        opts.update(multicast=srv.multicast, data_port=srv.data_port)
    opts.update(extra)
    return "natnet://127.0.0.1?" + "&".join(f"{k}={v}" for k, v in opts.items())


@pytest.fixture(params=[(3, 1, None), (4, 1, None), (3, 1, GROUP), (4, 1, GROUP)],
                ids=["3.1-unicast", "4.1-unicast", "3.1-multicast", "4.1-multicast"])
def server(request):
    major, minor, group = request.param
    world = World()
    with NatNetServer(world, natnet_version=(major, minor), rate_hz=200.0, multicast=group,
                      app_name="Motive", app_version=(3, 1, 0, 0)) as srv:
        srv.world = world
        yield srv


def test_handshake_and_pose_by_name(server):
    clock = FakeClock(42.0)
    with open_device("mocap", url_for(server, "qbot2"), clock=clock) as mocap:
        assert isinstance(mocap, NatNetMocap)
        info = mocap.info()
        assert info["server_app"] == "Motive" and info["server_app_version"] == "3.1.0.0"
        assert info["natnet_version"] == ".".join(map(str, server.version))
        assert info["rigid_bodies"] == {1: "qbot1", 2: "qbot2"}
        assert info["rigid_body"] == {"id": 2, "name": "qbot2"}
        assert info["transport"] == ("multicast" if server.multicast else "unicast")
        assert info["server_multicast"] == (server.multicast is not None)
        assert info["server_data_port"] == server.data_port
        sample = wait_for(mocap.latest)
        assert sample is not None
        assert (sample.x, sample.y) == pytest.approx((-2.0, 0.5)) and sample.yaw == pytest.approx(-2.5, abs=1e-6)
        assert sample.valid and sample.t == 42.0
        assert mocap.info()["tracked"] is True
        first_ts = mocap.last_server_timestamp
        assert first_ts is not None and first_ts >= 0.0
        assert wait_for(lambda: mocap.last_server_timestamp > first_ts)
        assert server.requests[nn.NAT_CONNECT] >= 1 and server.requests[nn.NAT_REQUEST_MODELDEF] >= 1
        assert mocap.counters.dropped == 0


def test_pose_by_streaming_id_follows_the_world(server):
    with NatNetMocap.from_url(parse_url(url_for(server, "1"))) as mocap:
        assert (mocap.body_id, mocap.body_name) == (1, "qbot1")
        s = wait_for(mocap.latest)
        assert (s.x, s.y, s.yaw) == pytest.approx((1.25, -0.5, 0.75), abs=1e-6)
        server.world.robots[1][1:4] = [3.0, 1.5, 3.0]
        s = wait_for(lambda: (p := mocap.latest()) is not None and p.x == pytest.approx(3.0) and p)
        assert s and (s.y, s.yaw) == pytest.approx((1.5, 3.0), abs=1e-6)


def test_tracking_valid_flag(server):
    with open_device("mocap", url_for(server, "qbot1")) as mocap:
        assert wait_for(lambda: (p := mocap.latest()) is not None and p.valid)
        server.world.robots[1][4] = False
        lost = wait_for(lambda: (p := mocap.latest()) is not None and not p.valid and p)
        assert lost and not lost.valid
        assert mocap.info()["tracked"] is True  # it has been seen valid
        server.world.robots[1][4] = True
        assert wait_for(lambda: (p := mocap.latest()) is not None and p.valid)


def test_never_tracked_body_is_reported_invalid(server):
    server.world.robots[2][4] = False
    with open_device("mocap", url_for(server, "qbot2")) as mocap:
        sample = wait_for(mocap.latest)
        assert sample is not None and not sample.valid
        assert mocap.info()["tracked"] is False


def test_frames_stream_at_the_configured_rate(server):
    with open_device("mocap", url_for(server, "qbot1")) as mocap:
        # the reader thread counts a frame before its pose: wait for both (read at once, the pose
        # count can be one behind, which failed once on a loaded machine)
        assert wait_for(lambda: mocap.counters.frames >= 20 and mocap.counters.poses >= 20)
        assert mocap.counters.missing == 0
        assert server.frames_sent >= mocap.counters.frames > 0
        assert mocap.counters.messages[nn.NAT_FRAMEOFDATA] == mocap.counters.frames


def test_unknown_body_name_lists_the_known_ones(server):
    with pytest.raises(DeviceInitError) as err:
        open_device("mocap", url_for(server, "robot9"))
    text = str(err.value)
    assert "robot9" in text and "'qbot1' (id 1)" in text and "'qbot2' (id 2)" in text
    with pytest.raises(DeviceInitError):
        open_device("mocap", url_for(server, "7"))  # no such streaming id either


def test_no_server_answering():
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))  # a port that takes the connect and never answers
    silent.settimeout(WAIT)
    try:
        url = f"natnet://127.0.0.1?rigid_body=qbot1&command_port={silent.getsockname()[1]}&local=127.0.0.1&timeout=0.3"
        with pytest.raises(DeviceInitError) as err:
            open_device("mocap", url)
        assert url in str(err.value) and "NAT_SERVERINFO" in str(err.value)
        assert silent.recv(1024)[:2] == b"\x00\x00"  # it did send a NAT_CONNECT
    finally:
        silent.close()


def test_bad_options():
    for url in ("natnet://127.0.0.1?rigid_body=a&up=x", "natnet://127.0.0.1", "natnet://127.0.0.1?rigid_body=a&bogus=1",
                "natnet://127.0.0.1?rigid_body=a&version=2.9", "natnet://?rigid_body=a",
                "natnet://127.0.0.1?rigid_body=a&command_port=abc"):
        with pytest.raises(DeviceInitError):
            open_device("mocap", url)


def test_unicast_keepalive_and_clean_close():
    world = World()
    with NatNetServer(world, natnet_version=(4, 1), rate_hz=100.0) as srv:
        mocap = NatNetMocap("127.0.0.1", "qbot1", command_port=srv.command_port, local="127.0.0.1",
                            keepalive_interval=0.02)
        with mocap:
            assert wait_for(lambda: srv.requests[nn.NAT_KEEPALIVE] >= 3)
            assert mocap.counters.keepalives >= 3 and len(srv.clients) == 1
        assert not mocap._thread.is_alive()
        mocap.close()  # idempotent


def test_garbage_on_the_wire_is_dropped_and_counted(server):
    with open_device("mocap", url_for(server, "qbot1")) as mocap:
        assert wait_for(mocap.latest)
        good = PACKETS[server.version[:2]][0]
        bad = [b"\x07", good[:30], good[:-1], struct.pack("<HH", 7, 500) + good[4:40],
               struct.pack("<HH", 7, 8) + struct.pack("<ii", 1, -5)]
        for pkt in bad:
            server.send_raw(pkt)
        assert wait_for(lambda: mocap.counters.dropped >= len(bad))
        assert mocap.counters.dropped == len(bad)
        assert not any("parser bug" in k for k in mocap.counters.errors)
        mocap.latest()
        frames = mocap.counters.frames
        assert wait_for(lambda: mocap.counters.frames > frames + 3)
        assert wait_for(mocap.latest).valid


@pytest.mark.parametrize("version", VERSIONS)
def test_driver_parses_each_framing(version):
    world = World()
    with NatNetServer(world, natnet_version=version, rate_hz=200.0, up="z") as srv:
        with open_device("mocap", url_for(srv, "qbot2", up="z")) as mocap:
            assert mocap.version[:2] == version
            s = wait_for(mocap.latest)
            assert (s.x, s.y, s.yaw) == pytest.approx((-2.0, 0.5, -2.5), abs=1e-6)


def test_forced_version_is_used():
    with NatNetServer(World(), natnet_version=(4, 1)) as srv:
        with open_device("mocap", url_for(srv, "qbot1", version="4.1")) as mocap:
            assert mocap.version == (4, 1, 0, 0) and wait_for(mocap.latest)
        # a 4.1 model definition read with 3.1 framing does not parse: caught when opening
        with pytest.raises(DeviceInitError, match="NAT_MODELDEF"):
            open_device("mocap", url_for(srv, "qbot1", version="3.1"))


# --------------------------------------------------------------------------- driver-level fuzzing

@pytest.fixture(scope="module")
def closed_drivers():
    """Drivers whose reader thread has stopped, fed datagrams by hand (no race on counters)."""
    out = {}
    for version in [(3, 1), (4, 1)]:
        with NatNetServer(World(), natnet_version=version) as srv:
            mocap = open_device("mocap", url_for(srv, "qbot1"), clock=FakeClock(7.0))
            mocap.close()
            out[version] = mocap
    return out


def test_latest_returns_each_pose_once(closed_drivers):
    mocap = closed_drivers[(4, 1)]
    srv = NatNetServer(lambda: [], natnet_version=(4, 1))
    try:
        mocap.latest()
        assert mocap.latest() is None
        mocap.handle_datagram(srv.frame([(1, "qbot1", 1.0, 1.0, 0.0, True)], 1, 0.1))
        mocap.handle_datagram(srv.frame([(1, "qbot1", 2.0, 1.0, 0.0, True)], 2, 0.2))
        s = mocap.latest()
        assert s.x == pytest.approx(2.0) and s.t == 7.0 and mocap.last_frame_number == 2
        assert mocap.latest() is None
        mocap.handle_datagram(srv.frame([(2, "qbot2", 1.0, 1.0, 0.0, True)], 3, 0.3))
        assert mocap.latest() is None and mocap.counters.missing >= 1
    finally:
        srv.close()


@settings(max_examples=150, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(version=st.sampled_from([(3, 1), (4, 1)]), kind=st.sampled_from(["random", "truncated", "flipped"]),
       data=st.data())
def test_driver_never_raises_and_counts_every_datagram(closed_drivers, version, kind, data):
    mocap = closed_drivers[version]
    good = PACKETS[version][0]
    if kind == "random":
        bad = data.draw(st.binary(max_size=300))
    elif kind == "truncated":
        bad = good[:data.draw(st.integers(0, len(good) - 1))]
    else:
        pkt = bytearray(good)
        for bit in data.draw(st.lists(st.integers(0, len(pkt) * 8 - 1), min_size=1, max_size=6)):
            pkt[bit // 8] ^= 1 << (bit % 8)
        bad = bytes(pkt)
    c = mocap.counters
    before = (c.datagrams, c.dropped, sum(c.messages.values()))
    mocap.handle_datagram(bad)
    assert c.datagrams == before[0] + 1
    assert (c.dropped - before[1]) + (sum(c.messages.values()) - before[2]) == 1  # counted exactly once
    if kind == "truncated":
        assert c.dropped == before[1] + 1
    assert not any("parser bug" in k for k in c.errors)
    # a good frame after the bad one still parses into the right pose
    mocap.latest()
    mocap.handle_datagram(good)
    s = mocap.latest()
    assert s is not None and s.valid and (s.x, s.y, s.yaw) == pytest.approx((1.25, -0.5, 0.75), abs=1e-6)


# --------------------------------------------------------------------------- only the configured server

def test_frames_from_a_foreign_source_are_never_used(closed_drivers):
    mocap = closed_drivers[(4, 1)]
    srv = NatNetServer(lambda: [], natnet_version=(4, 1))
    try:
        server_ip, command_port = mocap._server
        data_port = mocap.server_info.data_port
        mocap.latest()
        before = mocap.counters.foreign
        fake = srv.frame([(1, "qbot1", 99.0, 99.0, 0.0, True)], 10**6, 0.1)
        for source in (("127.0.0.2", data_port), ("127.0.0.1", data_port + 1), ("10.1.2.3", command_port)):
            mocap.handle_datagram(fake, source)
        assert mocap.latest() is None and mocap.last_frame_number != 10**6
        assert mocap.counters.foreign == before + 3
        assert mocap.counters.foreign_sources["127.0.0.2:%d" % data_port] >= 1
        # the same frame from the server's data port, or its command port, is a pose
        for source in ((server_ip, data_port), (server_ip, command_port)):
            mocap.handle_datagram(fake, source)
            s = mocap.latest()
            assert s is not None and (s.x, s.y) == pytest.approx((99.0, 99.0))
        assert mocap.counters.foreign == before + 3
    finally:
        srv.close()


def test_a_foreign_sender_on_the_wire_is_counted_and_the_server_still_heard(server):
    """Frames with the robot at (99, 99) sent to the driver's socket (unicast) or into the
    group (multicast) from another socket: counted as foreign, never the robot's pose."""
    with open_device("mocap", url_for(server, "qbot1")) as mocap:
        assert wait_for(mocap.latest)
        fake = server.frame([(1, "qbot1", 99.0, 99.0, 0.0, True)], 10**6, 0.0)
        if server.multicast:
            dest = (server.multicast, server.data_port)
        else:
            dest = mocap._cmd.getsockname()
        intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            intruder.bind(("127.0.0.1", 0))
            name = "127.0.0.1:%d" % intruder.getsockname()[1]
            if server.multicast:
                intruder.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
                intruder.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            seen = []
            for _ in range(50):
                intruder.sendto(fake, dest)
                if (s := mocap.latest()) is not None:
                    seen.append(s)
                time.sleep(0.002)
            assert wait_for(lambda: mocap.counters.foreign >= 50)
        finally:
            intruder.close()
        assert mocap.counters.foreign_sources[name] >= 50
        assert seen and all(s.x == pytest.approx(1.25) for s in seen)  # the server's pose only
        assert mocap.last_frame_number != 10**6 and mocap.info()["foreign"] >= 50
