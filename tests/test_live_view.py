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
