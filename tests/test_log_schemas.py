"""Trial logs that the field's tools read: typed schemas, Foxglove's drawings, UTC times
and tables with named, typed columns.

A short simulated trial writes the same channels as a robot (``RobotLogger`` is shared);
the logs of ``qbot run`` on the emulated devices (failsafe, watchdog, timing channels) are
checked by the same helper in the tests that write them (test_run_faults).
"""

from __future__ import annotations

import json
import math

import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest
from jsonschema import Draft202012Validator
from mcap.reader import make_reader

from qbot_runtime.logs.export import export
from qbot_runtime.logs.log_reader import open_log
from qbot_runtime.logs.schemas import CHANNELS, schema_for
from sim_backend.inprocess.world import SIM_SIGNING_START, World

from .conftest import short_case1
from .log_checks import check_log_schemas


@pytest.fixture(scope="module")
def trial(tmp_path_factory):
    """Three robots for 3 s, every channel logged."""
    out = tmp_path_factory.mktemp("trial")
    sc = short_case1()
    World(sc, 5, log_dir=out).run()
    return sc, out


def test_every_channel_has_a_typed_schema_and_the_messages_validate(trial):
    sc, out = trial
    for r in sc.robots:
        counts = check_log_schemas(out / f"robot{r.id}.mcap")
        for channel in ("/tick", "/control", "/state", "/estimate", "/radio/tx", "/signal", "/scene", "/path",
                        "/summary"):
            assert counts[channel] > 0, (r.id, channel)


def test_the_schemas_refuse_what_the_robot_never_writes():
    def valid(channel, msg):
        return Draft202012Validator(json.loads(schema_for(channel)[1])).is_valid(msg)

    control = {"k": 1, "t": 0.1, "mode": "RUN", "command": [0.1, -0.1], "u": [0.0, 1.0], "g": 0.2, "fire": False}
    assert valid("/control", control)
    assert not valid("/control", {**control, "mode": "FLY"})
    assert not valid("/control", {**control, "u": [0.0]})  # a 2-vector is two numbers
    assert not valid("/control", {**control, "fire": "yes"})
    assert valid("/control", {**control, "command": None, "g": None})  # stopped base; NaN is written null
    state = {"t": 0.0, "pose": [1.0, 2.0, 0.5], "nu": 0.1, "omega": 0.0, "hand": [1.1, 2.0],
             "hand_velocity": [0.1, 0.0]}
    assert valid("/state", state) and not valid("/state", {**state, "pose": [1.0, 2.0]})
    assert not valid("/state", {k: v for k, v in state.items() if k != "hand"})
    assert not valid("/state", {**state, "extra": 1})  # every field is declared
    # a channel the project does not know still gets a (permissive) schema with its name
    name, data = schema_for("/my/notes")
    assert name == "/my/notes" and json.loads(data)["additionalProperties"] is True
    # every field of every channel carries a type
    for channel, schema in CHANNELS.items():
        Draft202012Validator.check_schema(schema)
        for key, prop in schema["properties"].items():
            assert set(prop) & {"type", "anyOf", "enum", "prefixItems"}, (channel, key)


def test_foxglove_sees_the_robots_the_source_the_estimates_and_the_links(trial):
    sc, out = trial
    with open(out / "robot1.mcap", "rb") as f:
        scenes, paths = [], []
        for schema, channel, message in make_reader(f).iter_messages(topics=["/scene", "/path"]):
            (scenes if channel.topic == "/scene" else paths).append((schema.name, message))
    assert {s for s, _ in scenes} == {"foxglove.SceneUpdate"} and {s for s, _ in paths} == {"foxglove.PosesInFrame"}
    assert 25 <= len(scenes) <= 35  # 10 Hz over 3 s
    last = json.loads(scenes[-1][1].data)
    entities = {e["id"]: e for e in last["entities"]}
    assert set(entities) == {"robot1", "source"}
    src = entities["source"]["spheres"][0]["pose"]["position"]
    assert (src["x"], src["y"]) == tuple(sc.source)
    robot = entities["robot1"]
    assert len(robot["spheres"]) == 3  # hand point, fused estimate, leader (robot 1 is informed)
    assert robot["lines"] and len(robot["lines"][0]["points"]) == 2 * 2  # links to robots 2 and 3
    assert robot["frame_id"] == "arena" and robot["texts"][0]["text"] == "robot 1"
    # the stamp is the message's UTC log time
    stamp = robot["timestamp"]
    assert stamp["sec"] * 10**9 + stamp["nsec"] == pytest.approx(scenes[-1][1].log_time, abs=1000)
    # the path (encoded incrementally) is what the reference builder writes, and it grows
    # and follows the hand point of /state
    from qbot_runtime.logs.schemas import poses_in_frame

    doc = json.loads(paths[-1][1].data)
    pts = [(p["position"]["x"], p["position"]["y"]) for p in doc["poses"]]
    assert doc == poses_in_frame(paths[-1][1].log_time / 1e9, pts)
    path = doc["poses"]
    assert len(path) > len(json.loads(paths[0][1].data)["poses"]) > 0
    hand = [m["hand"] for _, _, m in open_log(out / "robot1.mcap").messages(["/state"])]
    end = path[-1]["position"]
    assert min(math.hypot(end["x"] - h[0], end["y"] - h[1]) for h in hand) < 0.05


def test_log_time_is_utc_from_the_declared_epoch(trial):
    _sc, out = trial
    log = open_log(out / "robot2.mcap")
    assert log.metadata["software"]["log_time"] == "utc"
    for _ch, ts, msg in log.messages(["/estimate"]):
        assert ts == pytest.approx(SIM_SIGNING_START + msg["t"], abs=1e-6)


def test_csv_and_parquet_columns_are_named_typed_and_never_empty(trial, tmp_path):
    _sc, out = trial
    log_path = out / "robot1.mcap"
    counts = open_log(log_path).channels
    csv_res = export(log_path, "csv", tmp_path / "csv")
    pq_res = export(log_path, "parquet", tmp_path / "pq")
    assert "/scene" not in csv_res.files and "/path" not in pq_res.files  # drawings: on request only
    expect = {
        "/tick": {"utc": "double", "k": "int64", "t": "double", "pose_t": "double", "pose_x": "double",
                  "pose_y": "double", "pose_yaw": "double", "pose_valid": "bool", "wheels_left": "double",
                  "wheels_right": "double", "reading_value": "double", "rx": "string", "restart": "bool"},
        "/control": {"mode": "string", "command_tau_left": "double", "u_x": "double", "u_y": "double",
                     "fire": "bool"},
        "/state": {"pose_x": "double", "pose_y": "double", "pose_theta": "double", "hand_x": "double",
                   "hand_velocity_y": "double"},
        "/estimate": {"fused_x": "double", "leader_y": "double", "neighbours": "int64", "le": "double"},
        "/radio/tx": {"raw": "string", "decoded_sender": "int64", "decoded_px": "double", "decoded_seq": "int64"},
    }
    for channel, columns in expect.items():
        table = pq.read_table(pq_res.files[channel])
        types = {f.name: str(f.type) for f in table.schema}
        assert list(types)[:1] == ["utc"], channel
        for name, typ in columns.items():
            assert types.get(name) == typ, (channel, name, types.get(name))
        assert not any("." in n or n.split("_")[-1].isdigit() for n in types), (channel, list(types))
        assert table.num_rows == counts[channel]  # one row per message
        for name in table.column_names:  # no column is empty
            assert table.column(name).null_count < table.num_rows, (channel, name)
        # the CSV has the same columns, and a reader types them the same way
        csv_table = pacsv.read_csv(csv_res.files[channel])
        assert csv_table.column_names == table.column_names
        for name, typ in columns.items():
            if typ in ("double", "bool") and name not in ("rx",):
                assert str(csv_table.schema.field(name).type) == typ, (channel, name)
    tick = pq.read_table(pq_res.files["/tick"]).to_pylist()
    assert all(r["utc"] == pytest.approx(SIM_SIGNING_START + r["t"], abs=1e-6) for r in tick[:100])
    heard = [json.loads(r["rx"]) for r in tick if r["rx"] != "[]"]
    assert heard and len(heard[0][0]) == 11  # each packet: sender, time, x, y, vx, vy, px, py, events, seq, spread
    assert all(p[10] > 0 for rx in heard for p in rx)  # the spread each sender sent


def test_mavlogdump_and_mavutil_decode_the_exported_tlog_by_name(trial, tmp_path):
    """The README's commands: ``qbot log export --format tlog`` (which installs the tool
    dialect into pymavlink), then pymavlink's own ``mavlogdump.py --dialect qbot``."""
    import subprocess
    import sys
    from pathlib import Path

    _sc, out = trial
    tlog = tmp_path / "robot1.tlog"
    exp = subprocess.run([sys.executable, "-m", "qbot_runtime.tools.cli", "log", "export", str(out / "robot1.mcap"),
                          "--format", "tlog", "--out", str(tlog)], capture_output=True, text=True, timeout=120)
    assert exp.returncode == 0, exp.stderr
    assert f"mavlogdump.py --dialect qbot {tlog}" in exp.stdout
    sent = [m["decoded"] for _, _, m in open_log(out / "robot1.mcap").messages(["/radio/tx", "/radio/rx"])]
    dump = subprocess.run([sys.executable, str(Path(sys.executable).parent / "mavlogdump.py"), "--dialect", "qbot",
                           str(tlog)], capture_output=True, text=True, timeout=120)
    assert dump.returncode == 0, dump.stderr
    lines = dump.stdout.splitlines()
    assert len(lines) == len(sent) and all(": QBOT_STATE {" in ln for ln in lines)
    assert lines[0].startswith("2026-01-01 00:00:00")  # the simulated trial's declared epoch, UTC
    # mavutil, as an analysis script uses it (a fresh process: set_dialect is process-wide)
    script = ("import sys\nfrom pymavlink import mavutil\n"
              "c = mavutil.mavlink_connection(sys.argv[1], dialect='qbot')\n"
              "while (m := c.recv_match(type='QBOT_STATE')) is not None:\n"
              "    print(m.get_srcSystem(), m.x, m.y, m.px, m.events, round(m._timestamp, 3))\n")
    got = subprocess.run([sys.executable, "-c", script, str(tlog)], capture_output=True, text=True, timeout=120,
                         env={**__import__("os").environ, "MAVLINK20": "1"})
    assert got.returncode == 0, got.stderr
    rows = [ln.split() for ln in got.stdout.splitlines()]
    assert len(rows) == len(sent)
    for row, d in zip(rows[:200], sent):
        assert int(row[0]) == d["sender"] and float(row[1]) == pytest.approx(d["x"], abs=1e-5)
        assert float(row[3]) == pytest.approx(d["px"], abs=1e-5) and int(row[4]) == d["events"] % 256


def test_the_tool_dialect_includes_minimal_and_is_rebuilt_when_stale(tmp_path):
    import os

    from qbot_runtime.comm import tool_dialect

    with pytest.raises(Exception, match="minimal.xml"):
        tool_dialect.install(tmp_path)  # a folder without pymavlink's minimal.xml
    os.symlink(tool_dialect.pymavlink_dialect_dir() / "minimal.xml", tmp_path / "minimal.xml")
    folder, changed = tool_dialect.install(tmp_path)
    assert changed and tool_dialect.installed(tmp_path)
    assert "<include>minimal.xml</include>" in (tmp_path / "qbot.xml").read_text()
    assert tool_dialect.install(tmp_path) == (tmp_path, False)
    (tmp_path / "qbot.xml").write_text("<mavlink/>")  # stale or edited: rebuilt
    assert not tool_dialect.installed(tmp_path) and tool_dialect.install(tmp_path)[1]
    py = (tmp_path / "qbot.py").read_text()
    assert "MAVLINK_MSG_ID_QBOT_STATE = 42100" in py and "MAV_TYPE_FIXED_WING" in py


# -- one timeline: qbot log merge and the clock check -----------------------------------------

def shifted_copy(src, dst, shift_s: float) -> None:
    """``src`` as written by a robot whose clock was ``shift_s`` ahead: every log time moved."""
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        w = Writer(g)
        w.start()
        for rec in reader.iter_metadata():
            w.add_metadata(rec.name, rec.metadata)
        sids, cids = {}, {}
        for schema, channel, m in reader.iter_messages(log_time_order=False):
            if channel.topic not in cids:
                sids.setdefault(schema.id, w.register_schema(schema.name, schema.encoding, schema.data))
                cids[channel.topic] = w.register_channel(channel.topic, channel.message_encoding, sids[schema.id])
            ns = m.log_time + round(shift_s * 1e9)
            w.add_message(cids[channel.topic], log_time=ns, publish_time=ns, data=m.data)
        w.finish()


def test_merge_lays_the_robots_on_one_timeline_with_a_layout(trial, tmp_path):
    from qbot_runtime.logs.team import foxglove_layout, merge

    sc, out = trial
    res = merge(out, tmp_path / "team.mcap")
    assert set(res.robots) == {1, 2, 3} and not res.aligned and res.cut == []
    # one simulation clock: the radio traffic measures no offset, to within a tick or two
    for rid, o in res.clock.offsets.items():
        assert abs(o) <= res.clock.bounds[rid] <= 2 * sc.sim.dt + 1e-6
    assert res.clock.beyond_tolerance() == [] and res.clock.unmeasured == []
    counts = check_log_schemas(res.out)  # the merged file's channels have their schemas too
    for r in sc.robots:
        assert counts[f"/robot{r.id}/estimate"] == open_log(out / f"robot{r.id}.mcap").channels["/estimate"]
    assert counts["/arena"] == 1 and sum(counts.values()) == res.messages
    merged = open_log(res.out)
    assert merged.metadata["robot2/software"]["robot_id"] == "2" and "clock_check" in merged.metadata["merge"]
    times = [ts for _, ts, _ in merged.messages()]
    assert times == sorted(times)  # one timeline
    # the layout: a 3D panel showing every robot's scene and path over the arena, LE_i(t) plotted
    layout = json.loads(res.layout.read_text())
    assert layout == foxglove_layout([1, 2, 3], {"x_min": sc.arena.x_min, "x_max": sc.arena.x_max,
                                                 "y_min": sc.arena.y_min, "y_max": sc.arena.y_max})
    topics = layout["configById"]["3D!team"]["topics"]
    assert {"/arena", "/robot1/scene", "/robot3/path"} <= set(topics) and set(topics) <= set(counts)
    le = [p["value"] for p in layout["configById"]["Plot!le"]["paths"]]
    assert le == ["/robot1/estimate.le", "/robot2/estimate.le", "/robot3/estimate.le"]
    # merging again replaces the team log and skips it as an input
    again = merge(out, out / "team.mcap")
    assert set(again.robots) == {1, 2, 3}
    assert merge(out, tmp_path / "t2.mcap").robots == again.robots
    (out / "team.mcap").unlink()
    (out / "team.layout.json").unlink()


def test_a_robot_clock_that_is_off_is_detected_warned_and_aligned(trial, tmp_path, capsys):
    from qbot_runtime.logs.team import clock_check, find_team, merge
    from qbot_runtime.tools.cli import main

    sc, out = trial
    logs = tmp_path / "trial"
    logs.mkdir()
    for r in sc.robots:
        src = out / f"robot{r.id}.mcap"
        if r.id == 2:
            shifted_copy(src, logs / src.name, 0.25)  # robot 2's computer runs 250 ms ahead
        else:
            (logs / src.name).write_bytes(src.read_bytes())
    check = clock_check(find_team(logs))
    assert check.reference == 1
    assert abs(check.offsets[2] - 0.25) <= check.bounds[2] <= 2 * sc.sim.dt + 1e-6
    assert abs(check.offsets[3]) <= check.bounds[3]
    assert check.beyond_tolerance() == [2] and "WARNING: robot(s) 2 beyond the 50 ms" in check.describe()
    # within a larger tolerance, no warning
    assert clock_check(find_team(logs), tolerance=0.3).beyond_tolerance() == []
    # the report says so too
    assert main(["report", str(logs)]) == 0
    assert "WARNING: trial .:" in capsys.readouterr().out
    # --align moves robot 2 back onto robot 1's timeline
    raw = merge(logs, tmp_path / "raw.mcap")
    fixed = merge(logs, tmp_path / "fixed.mcap", align=True)
    assert fixed.aligned and not raw.aligned

    def first_estimate(path, rid):
        return next(ts for _, ts, _ in open_log(path).messages([f"/robot{rid}/estimate"]))

    t1 = first_estimate(tmp_path / "fixed.mcap", 1)
    assert first_estimate(tmp_path / "raw.mcap", 2) - t1 == pytest.approx(0.25, abs=1e-6)
    assert abs(first_estimate(tmp_path / "fixed.mcap", 2) - t1) <= fixed.clock.bounds[2]


def test_merge_refuses_what_is_not_one_trial(trial, tmp_path):
    from qbot_runtime.errors import ConfigError
    from qbot_runtime.logs.team import merge

    _sc, out = trial
    with pytest.raises(ConfigError, match="no .mcap logs"):
        merge(tmp_path, tmp_path / "t.mcap")
    nested = tmp_path / "trials" / "seed1"
    nested.mkdir(parents=True)
    (nested / "robot1.mcap").write_bytes((out / "robot1.mcap").read_bytes())
    with pytest.raises(ConfigError, match="1 trial folder"):
        merge(tmp_path / "trials", tmp_path / "t.mcap")
    (nested / "copy.mcap").write_bytes((out / "robot1.mcap").read_bytes())
    with pytest.raises(ConfigError, match="two logs of robot 1"):
        merge(nested, tmp_path / "t.mcap")
    with pytest.raises(ConfigError, match="one of the logs"):
        merge(out, out / "robot1.mcap")


def test_the_layout_in_docs_is_the_one_merge_writes_for_the_paper_experiment():
    from pathlib import Path

    from qbot_runtime.config.scenario import load_scenario
    from qbot_runtime.logs.team import foxglove_layout

    root = Path(__file__).resolve().parents[1]
    sc = load_scenario(root / "config" / "paper_experiment.yaml")
    a = sc.arena
    expected = foxglove_layout([r.id for r in sc.robots],
                               {"x_min": a.x_min, "x_max": a.x_max, "y_min": a.y_min, "y_max": a.y_max})
    assert json.loads((root / "docs" / "foxglove-layout.json").read_text()) == expected
    panels = expected["configById"]
    assert panels["3D!team"]["followTf"] == "arena" and "Plot!le" in panels
