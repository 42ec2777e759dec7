"""The station's live view over the Foxglove WebSocket protocol: a client on loopback subscribes
to every channel and decodes and validates what it gets."""

from __future__ import annotations

import json
import shutil
import struct
import time

import numpy as np
import pytest
from jsonschema import Draft202012Validator
from websockets.sync.client import connect

from qbot_runtime.comm.mavlink_codec import MavlinkCodec
from qbot_runtime.comm.packets import StateMessage
from qbot_runtime.comm.station_messages import RobotStatus
from qbot_runtime.config.station_file import load_station_config
from qbot_runtime.ports import Radio, RadioCounters, RadioMeta
from qbot_runtime.tools.live_view import LiveView, live_channels, station_layout
from qbot_runtime.tools.station import Station

from .conftest import CONFIG

ROOT = CONFIG.parent


class ListRadio(Radio):
    """A radio whose air is a list: the test puts the robots' frames in, the station's come out."""

    def __init__(self):
        self.counters = RadioCounters()
        self.inbox: list = []
        self.sent: list = []

    def send(self, payload):
        self.sent.append(bytes(payload))

    def poll(self):
        out, self.inbox = self.inbox, []
        return out

    @property
    def max_payload(self):
        return 84


@pytest.fixture
def station_files(tmp_path):
    rng = np.random.default_rng(4)
    team, st = rng.bytes(32), rng.bytes(32)
    (tmp_path / "team.key").write_bytes(team)
    (tmp_path / "station.key").write_bytes(st)
    shutil.copyfile(CONFIG / "paper_experiment.yaml", tmp_path / "scenario.yaml")
    (tmp_path / "station.yaml").write_text("scenario: scenario.yaml\nradio: udp://239.255.42.100:15500?ttl=0\n"
                                           "key_file: station.key\nteam_key_file: team.key\n")
    return load_station_config(tmp_path / "station.yaml"), team


def test_a_websocket_client_subscribes_to_every_channel_and_decodes_each(station_files):
    cfg, team_key = station_files
    radio = ListRadio()
    view = LiveView(cfg, port=0)
    station = Station(cfg, radio, log=None, on_message=view.on_message)
    view.attach(station)
    robots = {r.id: MavlinkCodec(r.id, key=team_key) for r in cfg.scenario.robots}
    expected = live_channels(cfg.robots)
    got: dict[str, list] = {}
    validators, subscribed = {}, {}
    try:
        with connect(f"ws://127.0.0.1:{view.port}", subprotocols=["foxglove.sdk.v1"]) as ws:
            info = json.loads(ws.recv(timeout=5))
            assert info["op"] == "serverInfo" and info["name"] == "qbot station"
            deadline, k = time.monotonic() + 15, 0
            while time.monotonic() < deadline and set(got) < set(expected):
                k += 1
                for rid, codec in robots.items():  # each robot: a status and an event now and then
                    x, y = 1.0 + 0.01 * k + rid, 2.0 + 0.3 * rid
                    if k % 5 == 0:
                        radio.inbox.append((codec.encode(RobotStatus(rid, 0.01 * k, (x, y, 0.1), (2.9, 3.1), k, 0, 4.2,
                                                                     16200, 0, 3, 0, 0, 2)), RadioMeta(0.0, f"r{rid}")))
                    radio.inbox.append((codec.encode(StateMessage(rid, 0.01 * k, (x, y), (0.1, 0.0), (2.9, 3.1), k % 256,
                                                                  k % 256)), RadioMeta(0.0, f"r{rid}")))
                if k == 150:
                    station.arm()  # a note for the operator's channel
                station.step()
                view.tick()
                while True:
                    try:
                        m = ws.recv(timeout=0.01)
                    except TimeoutError:
                        break
                    if isinstance(m, str):
                        doc = json.loads(m)
                        if doc["op"] == "advertise":
                            subs = []
                            for ch in doc["channels"]:
                                assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
                                schema = json.loads(ch["schema"])
                                assert schema["title"] == ch["schemaName"] == expected[ch["topic"]]["title"]
                                validators[ch["id"]] = (ch["topic"], Draft202012Validator(schema))
                                subscribed[len(subscribed) + 1] = ch["id"]
                                subs.append({"id": len(subscribed), "channelId": ch["id"]})
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                        continue
                    assert m[0] == 1  # message data: opcode, subscription id, log time, payload
                    sub, log_time = struct.unpack_from("<IQ", m, 1)
                    topic, validator = validators[subscribed[sub]]
                    msg = json.loads(m[13:])
                    validator.validate(msg)
                    assert abs(log_time / 1e9 - time.time()) < 5.0  # wall-clock log times
                    got.setdefault(topic, []).append(msg)
                time.sleep(0.01)
    finally:
        view.close()
    assert set(got) == set(expected), sorted(set(expected) - set(got))
    scene = got["/robot2/scene"][-1]
    robot = next(e for e in scene["entities"] if e["id"] == "robot2")
    pos = robot["spheres"][0]["pose"]["position"]  # at a pose robot 2's status gave
    assert pos["y"] == pytest.approx(2.6, abs=1e-6) and pos["x"] > 3.0
    assert robot["lines"], "robot 2 is within radio range of the others: the graph's edges are drawn"
    status = got["/robot1/status"][-1]
    assert status["phase"] == "running" and status["le"] == pytest.approx(np.hypot(2.9 - 3.0, 3.1 - 3.0), abs=1e-6)
    assert {e["robot"] for e in got["/events"]} == {1, 2, 3}
    assert any("arm" in n["text"] for n in got["/station/notes"])
    assert len(got["/robot3/path"][-1]["poses"]) > 5


def test_the_station_layout_in_docs_is_the_generators():
    cfg = {"x_min": 0.0, "x_max": 4.0, "y_min": 0.0, "y_max": 4.0}  # the paper experiment's arena
    doc = json.loads((ROOT / "docs" / "foxglove-station-layout.json").read_text())
    assert doc == station_layout([1, 2, 3], cfg)
    plots = [v for k, v in doc["configById"].items() if k.startswith("Plot!")]
    assert all(p["paths"][0]["value"].startswith("/robot1/status.") for p in plots)


# -- who may connect (issue 22): the Origin rule in front of the sdk's server --------------------
def _head(origin=None, host="127.0.0.1:8765", extra=()):
    lines = ["GET / HTTP/1.1", f"Host: {host}" if host is not None else None, "Upgrade: websocket",
             "Connection: Upgrade", "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==", "Sec-WebSocket-Version: 13",
             "Sec-WebSocket-Protocol: foxglove.sdk.v1", None if origin is None else f"Origin: {origin}", *extra]
    return "\r\n".join(x for x in lines if x is not None).encode("latin-1")


@pytest.mark.parametrize("origin, host, allowed", [
    (None, "127.0.0.1:8765", True),  # not a browser: qbot live-view, Foxglove desktop
    (None, "attacker.example:8765", True),  # ... whatever Host it names (no page is involved)
    ("http://127.0.0.1:8765", "127.0.0.1:8765", True),  # same origin, loopback
    ("http://LOCALHOST:8765", "localhost:8765", True),
    ("http://view.localhost:8765", "view.localhost:8765", True),  # RFC 6761: never sent to DNS
    ("http://[::1]:8765", "[::1]:8765", True),
    ("http://127.0.0.1", "127.0.0.1", True),  # default port on both sides
    ("http://127.0.0.1:80", "127.0.0.1", True),
    ("https://app.foxglove.dev", "127.0.0.1:8765", True),  # allowed explicitly (the rule's origins)
    ("https://app.foxglove.dev:443", "127.0.0.1:8765", True),
    ("http://app.foxglove.dev", "127.0.0.1:8765", False),  # another scheme is another origin
    ("https://app.foxglove.dev.attacker.example", "127.0.0.1:8765", False),
    ("http://attacker.example", "127.0.0.1:8765", False),  # a foreign page
    ("http://attacker.example:8765", "attacker.example:8765", False),  # DNS rebinding: agrees, not loopback
    ("http://127.0.0.1:9000", "127.0.0.1:8765", False),  # another port is another origin
    ("https://127.0.0.1:8765", "127.0.0.1:8765", True),
    ("http://127.0.0.1:8765", None, False),  # an Origin and no Host
    ("null", "127.0.0.1:8765", False),  # a sandboxed page or a file
    ("file://", "127.0.0.1:8765", False),
    ("http://127.0.0.1:8765/path", "127.0.0.1:8765", False),
    ("http://station.lab:8765", "station.lab:8765", True),  # a name given in hosts
    ("http://10.0.0.5:8765", "10.0.0.5:8765", False),  # not loopback, not bound, not given
])
def test_the_origin_rule(origin, host, allowed):
    from qbot_runtime.tools.ws_front import OriginRule

    rule = OriginRule("127.0.0.1", origins=["https://App.Foxglove.dev/"], hosts=["station.lab"])
    verdict = rule.check(_head(origin, host))
    assert (verdict is None) is allowed, verdict
    if not allowed:
        assert verdict[0] == 403


def test_the_origin_rule_refuses_what_is_not_one_clean_upgrade():
    from qbot_runtime.tools.ws_front import OriginRule

    rule = OriginRule("192.168.7.2")  # bound to a lab address: a Host naming it is this station
    assert rule.check(_head("http://192.168.7.2:8765", "192.168.7.2:8765")) is None
    assert rule.check(_head("http://192.168.7.3:8765", "192.168.7.3:8765"))[0] == 403
    two = _head("http://127.0.0.1:8765", "127.0.0.1:8765", extra=["Origin: http://attacker.example"])
    assert rule.check(two)[0] == 403
    twice = _head("http://127.0.0.1:8765", "127.0.0.1:8765", extra=["Origin: http://127.0.0.1:8765"])
    assert rule.check(twice)[0] == 403
    hosts = _head("http://127.0.0.1:8765", "127.0.0.1:8765", extra=["Host: attacker.example:8765"])
    assert rule.check(hosts)[0] == 403
    legacy = _head(None, "127.0.0.1:8765", extra=["Sec-WebSocket-Origin: http://attacker.example"])
    assert rule.check(legacy)[0] == 403  # the old drafts' header counts as an Origin
    assert rule.check(_head().replace(b"Upgrade: websocket\r\n", b""))[0] == 400
    assert rule.check(_head().replace(b"GET / HTTP/1.1", b"POST / HTTP/1.1"))[0] == 400
    assert rule.check(_head(None) + b"\r\n folded")[0] == 400
    from qbot_runtime.errors import ConfigError

    for bad in ("null", "*", "https://app.foxglove.dev/layouts", "app.foxglove.dev"):
        with pytest.raises(ConfigError):
            OriginRule("127.0.0.1", origins=[bad])


def _first_ops(port, *, origin=None, name="127.0.0.1", seconds=10.0):
    """Connect as a client would whose URL names ``name`` (the socket goes to 127.0.0.1 whatever
    the name) and return the ops it got before the first advertise."""
    import socket

    sock = socket.create_connection(("127.0.0.1", port), timeout=seconds)
    ops = []
    with connect(f"ws://{name}:{port}", sock=sock, origin=origin, subprotocols=["foxglove.sdk.v1"],
                 proxy=None, open_timeout=seconds) as ws:
        end = time.monotonic() + seconds
        while time.monotonic() < end and "advertise" not in ops:
            m = ws.recv(timeout=max(0.01, end - time.monotonic()))
            if isinstance(m, str):
                ops.append(json.loads(m)["op"])
    return ops


def _refused(port, *, origin, name="127.0.0.1"):
    """The status a client got that was refused (the front's answer, read to the end)."""
    from websockets.exceptions import InvalidStatus

    with pytest.raises(InvalidStatus) as err:
        _first_ops(port, origin=origin, name=name)
    return err.value.response.status_code, err.value.response.body


def _raw(port, head: bytes) -> bytes:
    import socket

    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(head + b"\r\n\r\n")
        got = b""
        while True:
            part = s.recv(65536)
            if not part:
                return got
            got += part


def test_the_live_view_serves_clients_without_an_origin_or_of_its_own_and_refuses_pages(station_files):
    cfg, _ = station_files
    view = LiveView(cfg, port=0, origins=["https://app.foxglove.dev"])
    station = Station(cfg, ListRadio(), log=None, on_message=view.on_message)
    view.attach(station)
    view.tick()  # /arena and the robots' channels exist: a client let in is told of them
    port = view.port
    try:
        assert _first_ops(port)[:2] == ["serverInfo", "advertise"]  # qbot live-view, Foxglove desktop
        assert "advertise" in _first_ops(port, origin=f"http://127.0.0.1:{port}")  # same origin
        assert "advertise" in _first_ops(port, origin=f"http://localhost:{port}", name="localhost")
        assert "advertise" in _first_ops(port, origin="https://app.foxglove.dev")  # allowed explicitly
        assert view.front.relayed == 4 and view.front.refused == 0
        # a page of another site, and one whose name was re-pointed at 127.0.0.1 (DNS rebinding)
        assert _refused(port, origin="https://attacker.example")[0] == 403
        status, body = _refused(port, origin=f"http://attacker.example:{port}", name="attacker.example")
        assert status == 403 and b"rebinding" in body
        assert _refused(port, origin="null")[0] == 403
        # what a refused browser gets, byte for byte: the front's 403 and nothing of the sdk's
        got = _raw(port, _head("https://attacker.example", f"127.0.0.1:{port}"))
        assert got.startswith(b"HTTP/1.1 403 Forbidden\r\n")
        assert b"serverInfo" not in got and b"advertise" not in got and b"/arena" not in got
        assert _raw(port, b"GET / HTTP/1.1\r\nHost: 127.0.0.1").startswith(b"HTTP/1.1 400 ")  # not an upgrade
        assert view.front.relayed == 4 and view.front.refused == 5
        assert all(status in (400, 403) for status, _ in view.front.refusals)
        assert _first_ops(port)[:2] == ["serverInfo", "advertise"]  # the front goes on serving
    finally:
        view.close()


def test_the_foxglove_server_behind_the_front_takes_no_browser(station_files):
    import socket
    import ssl

    cfg, _ = station_files
    view = LiveView(cfg, port=0)
    try:
        back = view.backend_port
        assert back != view.port
        # a browser speaking plain ws:// to it gets no WebSocket (the server speaks TLS only) ...
        with pytest.raises(Exception) as plain:  # noqa: PT011 - a refused handshake, whichever way it ends
            with connect(f"ws://127.0.0.1:{back}", proxy=None, subprotocols=["foxglove.sdk.v1"], open_timeout=5):
                pass
        assert not isinstance(plain.value, AssertionError)
        # ... and no wss:// either: a browser checks the certificate, and nothing trusts this one
        with socket.create_connection(("127.0.0.1", back), timeout=5) as raw:
            with pytest.raises(ssl.SSLCertVerificationError):
                ssl.create_default_context().wrap_socket(raw, server_hostname="127.0.0.1")
    finally:
        view.close()
    import socket as s2

    with pytest.raises(OSError):  # closed: both ports are free again
        s2.create_connection(("127.0.0.1", view.port), timeout=2).close()
