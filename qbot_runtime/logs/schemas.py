"""The JSON Schemas of the trial log's channels, and the Foxglove scene a log carries.

Every channel of a trial log is registered with one of these schemas (encoding
``jsonschema``), so MCAP tools and Foxglove know every field's type and meaning and can
plot it by name. Fixed-length arrays (a pose, a 2-vector) are described item by item with
``prefixItems``, each item titled (``x``, ``y``, ``yaw``...): the exports name their columns
after those titles (``pose_x``), and Foxglove plots them as ``.pose[1]``. JSON has no NaN:
a number the robot could not compute is ``null``, so numbers are ``number`` or ``null``.

``/scene`` and ``/path`` use Foxglove's well-known schemas: ``/scene`` is ``foxglove.SceneUpdate`` (JSON encoding: the
name is what Foxglove recognises): the robot, its fused estimate, its virtual leader and the
source as spheres in the frame ``arena`` (metres, z up), the links to the neighbours it hears
as lines, so the 3D panel shows the team without any configuration; ``/path`` is
``foxglove.PosesInFrame``, the hand point's path so far, which the 3D panel draws as a line.
"""

from __future__ import annotations

import json

NUM = {"type": ["number", "null"]}
INT = {"type": "integer"}
BOOL = {"type": "boolean"}
STR = {"type": "string"}


def _num(description: str) -> dict:
    return {**NUM, "description": description}


def _tuple(description: str, *titles: str, types: tuple | None = None, min_items: int | None = None) -> dict:
    items = []
    for i, title in enumerate(titles):
        item = dict(types[i]) if types else dict(NUM)
        item["title"] = title
        items.append(item)
    return {"type": "array", "description": description, "prefixItems": items,
            "minItems": len(titles) if min_items is None else min_items, "maxItems": len(titles)}


def _nullable(schema: dict) -> dict:
    return {"anyOf": [schema, {"type": "null"}], "description": schema.get("description", "")}


def _object(title: str, description: str, properties: dict, required=(), extra: bool = False) -> dict:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title,
            "description": description, "type": "object", "properties": properties,
            "required": list(required), "additionalProperties": extra}


T = _num("the loop's clock when the message was written, s (monotonic; the log time is UTC)")
MSG_FIELDS = ("sender", "time", "x", "y", "vx", "vy", "px", "py", "events", "seq", "spread")
_MSG_REQUIRED = MSG_FIELDS[:-1]  # logs written before the spread was sent have ten
_MSG_TYPES = (INT, NUM, NUM, NUM, NUM, NUM, NUM, NUM, INT, INT, NUM)
DECODED = _object("qbot.StateMessage", "a neighbour's broadcast state, as decoded",
                  {"sender": {**INT, "description": "robot id"}, "time": _num("sender time, s"),
                   "x": _num("hand position x_i, m"), "y": _num("hand position y_i, m"),
                   "vx": _num("hand velocity, m/s"), "vy": _num("hand velocity, m/s"),
                   "px": _num("source estimate p_s, m"), "py": _num("source estimate p_s, m"),
                   "events": {**INT, "description": "event counter mod 256"},
                   "seq": {**INT, "description": "MAVLink sequence number"},
                   "spread": _num("spread of the sender's particle cloud, m (null: not sent)")},
                  required=_MSG_REQUIRED)
DECODED.pop("$schema")

CHANNELS: dict[str, dict] = {
    "/tick": _object("qbot.Tick", "the exact inputs of one step, for qbot replay", {
        "k": {**INT, "description": "the tick's deadline index"}, "t": T,
        "pose": _nullable(_tuple("the newest mocap pose, if one came", "t", "x", "y", "yaw", "valid",
                                 types=(NUM, NUM, NUM, NUM, BOOL))),
        "wheels": _nullable(_tuple("the newest wheel speeds, rad/s, if they came", "t", "left", "right")),
        "reading": _nullable(_tuple("the newest signal reading o_r, if one came", "t", "value")),
        "rx": {"type": "array", "description": "the packets the step took (sender, time, x, y, vx, vy, px, py, "
                                               "events, seq, spread)",
               "items": _tuple("one packet", *MSG_FIELDS, types=_MSG_TYPES, min_items=len(_MSG_REQUIRED))},
        "restart": {**BOOL, "description": "the operator asked to leave STOP"},
        "may_broadcast": {**BOOL, "description": "the last decision was RUN"},
        "devices": {"type": "object", "description": "what the failsafe knew of the devices",
                    "properties": {"lost": {"type": "array", "items": STR}, "base_age": _num("s since base feedback"),
                                   "log_ok": BOOL, "stall": BOOL,
                                   "pose_rejects": {**INT, "description": "implausible poses refused in a row"}}},
    }, required=("k", "t", "pose", "wheels", "reading", "rx", "restart", "may_broadcast")),
    "/control": _object("qbot.Control", "what went to the motors and the trigger's decision", {
        "k": INT, "t": T, "mode": {"enum": ["RUN", "HOLD", "STOP"], "description": "the failsafe's mode"},
        "command": _nullable(_tuple("wheel torques, N m (null: the base was stopped, or braked to rest in HOLD)",
                                    "tau_left", "tau_right")),
        "u": _tuple("the control u_i of (35), m/s^2", "x", "y"),
        "g": _num("g_i of (17)"), "fire": {**BOOL, "description": "the trigger fired (16)"},
    }, required=("k", "t", "mode", "command", "u", "g", "fire")),
    "/radio/tx": (_RADIO := _object("qbot.RadioFrame", "a packet this robot sent (/radio/tx) or took (/radio/rx)", {
        "t": T, "raw": {**STR, "description": "the frame's bytes, hex"}, "decoded": DECODED}, required=("t", "raw"))),
    "/radio/rx": _RADIO,
    "/signal": _object("qbot.Signal", "a signal reading o_r that reached the filter", {
        "t": T, "value": _num("o_r")}, required=("t", "value")),
    "/state": _object("qbot.State", "the robot's estimated state (every few ticks)", {
        "t": T, "pose": _tuple("centre pose", "x", "y", "theta"), "nu": _num("linear speed, m/s"),
        "omega": _num("angular speed, rad/s"), "hand": _tuple("hand point x_i, m", "x", "y"),
        "hand_velocity": _tuple("hand velocity v_i, m/s", "x", "y"),
    }, required=("t", "pose", "nu", "omega", "hand", "hand_velocity")),
    "/estimate": _object("qbot.Estimate", "the source estimates (every few ticks)", {
        "t": T, "p_s": _tuple("own estimate p_s (14), m", "x", "y"),
        "fused": _tuple("fused estimate p'_s (15), m", "x", "y"), "spread": _num("particle cloud spread, m"),
        "leader": _nullable(_tuple("virtual leader x_0, m", "x", "y")),
        "neighbours": {**INT, "description": "robots heard within range"},
        "events": {**INT, "description": "broadcasts so far"}, "samples": {**INT, "description": "ticks so far"},
        "le": _num("LE_i(t) of (37): distance from the fused estimate to the scenario's source, m"),
    }, required=("t", "p_s", "fused", "spread", "leader", "neighbours", "events", "samples")),
    "/failsafe": _object("qbot.Failsafe", "a mode transition (from, to, cause) or a device event "
                                          "(device, event, detail)", {
        "t": T, "from": {"enum": ["RUN", "HOLD", "STOP"]}, "to": {"enum": ["RUN", "HOLD", "STOP"]},
        "cause": {"type": ["string", "null"], "description": "the failsafe cause"},
        "device": STR, "event": STR, "detail": STR, "robot": INT, "bound": {"type": ["string", "null"]},
        "sources": {"type": "object", "additionalProperties": INT}, "dropped": INT,
        "value": {"type": ["number", "string", "null"]}, "range": _tuple("plausible readings", "min", "max"),
        "count": INT,
        "pose": _tuple("an implausible pose refused before the estimator", "x", "y", "yaw"),
        "last": _nullable(_tuple("the last accepted pose it was judged against", "x", "y", "yaw")),
        "in_a_row": {**INT, "description": "implausible poses refused in a row"},
    }, required=("t",)),
    "/watchdog": _object("qbot.Watchdog", "the watchdog thread or the guard process stopped the wheels", {
        "t": T, "event": STR, "stalls": INT, "device": STR, "detail": STR}, required=("t", "event")),
    "/station": _object("qbot.StationEvent", "a station-run robot: a command and what it did, a phase change, "
                                             "the station's heartbeat lost or back, the first moving tick", {
        "t": T, "event": {"enum": ["command", "phase", "station_lost", "station_heard", "moving", "estop_heartbeat"]},
        "phase": {"type": "string", "description": "the trial phase (after the event)"},
        "command": STR, "session": {**INT, "description": "the sender's session (a random number drawn when it started)"},
        "seq": {**INT, "description": "command sequence number"},
        "targets": {"anyOf": [{"const": "all"}, {"type": "array", "items": INT}], "description": "robots addressed"},
        "result": {"enum": ["done", "refused", "superseded"]},
        "cause": {"type": ["string", "null"], "description": "why (a failsafe cause, not_armed, running...)"},
        "start_time": _num("START: the start time, UTC s"),
        "late_s": _num("START: how late it arrived after its start time, s (< 0: early)"),
        "from": STR, "to": STR, "utc": _num("wall-clock time of the event, UTC s"),
        "detail": STR,
    }, required=("t", "event", "phase")),
    "/timing": _object("qbot.Timing", "the loop's timing, once a second", {
        "t": T, "stages": {"type": "object", "description": "per stage: count, p50_us, p99_us, max_us, mean_us",
                           "additionalProperties": {"type": "object", "additionalProperties": NUM}},
        "achieved_rate": _num("ticks a second"), "overruns": INT, "skipped": INT,
    }, required=("t", "stages", "achieved_rate", "overruns", "skipped")),
    "/summary": _object("qbot.Summary", "the run's summary: (36), (37) and what went wrong", {
        "t": T, "robot": INT, "events": INT, "samples": INT, "fre": _num("fre_i (36), %"),
        "fused": _nullable(_tuple("final fused estimate, m", "x", "y")), "le": _num("LE_i (37), m"),
        "counters": {"type": "object", "description": "counters and faults of the run"},
    }, required=("t", "robot", "events", "samples", "fre", "fused", "le", "counters")),
}

# -- Foxglove's well-known schemas (the parts a scene uses), JSON encoding ---------------------------
_TIME = {"type": "object", "title": "time", "properties": {"sec": {"type": "integer", "minimum": 0},
                                                            "nsec": {"type": "integer", "minimum": 0,
                                                                     "maximum": 999999999}}}
_VEC3 = {"type": "object", "title": "foxglove.Vector3",
         "properties": {k: {"type": "number"} for k in ("x", "y", "z")}}
_QUAT = {"type": "object", "title": "foxglove.Quaternion",
         "properties": {k: {"type": "number"} for k in ("x", "y", "z", "w")}}
_POSE = {"type": "object", "title": "foxglove.Pose", "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR = {"type": "object", "title": "foxglove.Color", "properties": {k: {"type": "number"} for k in "rgba"}}
SCENE_UPDATE = {
    "title": "foxglove.SceneUpdate", "description": "An update to the entities displayed in a 3D scene",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {"type": "array", "items": {
            "title": "foxglove.SceneEntity", "type": "object",
            "properties": {
                "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
                "lifetime": {"type": "object", "title": "duration",
                             "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
                "frame_locked": {"type": "boolean"},
                "metadata": {"type": "array", "items": {"type": "object", "properties": {
                    "key": {"type": "string"}, "value": {"type": "string"}}}},
                "spheres": {"type": "array", "items": {"title": "foxglove.SpherePrimitive", "type": "object",
                                                       "properties": {"pose": _POSE, "size": _VEC3,
                                                                      "color": _COLOR}}},
                "lines": {"type": "array", "items": {
                    "title": "foxglove.LinePrimitive", "type": "object",
                    "properties": {"type": {"type": "integer"}, "pose": _POSE, "thickness": {"type": "number"},
                                   "scale_invariant": {"type": "boolean"},
                                   "points": {"type": "array", "items": _VEC3}, "color": _COLOR,
                                   "colors": {"type": "array", "items": _COLOR},
                                   "indices": {"type": "array", "items": {"type": "integer"}}}}},
                "texts": {"type": "array", "items": {
                    "title": "foxglove.TextPrimitive", "type": "object",
                    "properties": {"pose": _POSE, "billboard": {"type": "boolean"}, "font_size": {"type": "number"},
                                   "scale_invariant": {"type": "boolean"}, "color": _COLOR,
                                   "text": {"type": "string"}}}},
                "arrows": {"type": "array"}, "cubes": {"type": "array"}, "cylinders": {"type": "array"},
                "triangles": {"type": "array"}, "models": {"type": "array"},
            }}},
    },
}
POSES_IN_FRAME = {
    "title": "foxglove.PosesInFrame", "description": "An array of timestamped poses for an object or reference "
                                                     "frame in 3D space", "type": "object",
    "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "poses": {"type": "array", "items": _POSE}},
}
CHANNELS["/scene"] = SCENE_UPDATE
CHANNELS["/path"] = POSES_IN_FRAME

# -- the station's log (qbot station): what it sent and heard; /robot<ID>/... share one schema each --
TS = _num("the station's clock when the message was written, s (monotonic; the log time is UTC)")
UTC = _num("wall-clock time, UTC s")
_TARGETS = {"anyOf": [{"const": "all"}, {"type": "array", "items": INT}], "description": "robots addressed"}
STATION_CHANNELS: dict[str, dict] = {
    "/station/command": _object("qbot.StationCommandEvent", "a command: issued, a copy sent, done (every addressed "
                                                            "robot answered) or timed out", {
        "t": TS, "event": {"enum": ["issued", "sent", "done", "timed_out"]}, "seq": INT, "command": STR,
        "targets": _TARGETS, "start_time": _num("START: the start time, UTC s (0: at once)"), "utc": UTC,
        "copy": {**INT, "description": "copies sent so far"}, "sent": {**BOOL, "description": "the radio took it"},
        "copies": INT, "missing": {"type": "array", "items": INT, "description": "addressed robots not yet answered"},
        "ended": {"type": "array", "items": INT, "description": "addressed robots whose run ended first"},
        "results": {"type": "object", "additionalProperties": STR, "description": "robot -> done, refused, superseded"},
        "ack_after_s": {"type": "object", "additionalProperties": NUM, "description": "robot -> s from issue to its ack"},
    }, required=("t", "event", "seq", "command", "utc")),
    "/station/ack": _object("qbot.CommandAck", "a robot's acknowledgement as heard", {
        "t": TS, "robot": INT, "session": INT, "seq": INT, "command": INT,
        "result": {**INT, "description": "0 done, 1 refused, 2 superseded"},
        "duplicate": {**BOOL, "description": "a resend the robot had already handled"},
        "mode": {**INT, "description": "0 RUN, 1 HOLD, 2 STOP"}, "phase": {**INT, "description": "QBOT_PHASE"},
        "cause": {"type": ["string", "null"]}, "utc": UTC,
    }, required=("t", "robot", "session", "seq", "command", "result", "duplicate")),
    "/station/heartbeat": _object("qbot.StationHeartbeat", "the station's heartbeat, once a second", {
        "t": TS, "session": INT, "sent": {**INT, "description": "heartbeats so far"}, "last_seq": INT, "utc": UTC,
    }, required=("t", "session", "sent")),
    "/robot/status": _object("qbot.RobotStatus", "a robot's QBOT_STATUS as heard", {
        "t": TS, "x": _num("m"), "y": _num("m"), "yaw": _num("rad"), "px": _num("fused estimate, m"),
        "py": _num("fused estimate, m"), "events": INT, "overruns": INT, "fre": _num("fre_i so far, %"),
        "battery_mv": {**INT, "description": "0 = unknown"}, "mode": STR, "phase": STR,
        "cause": {"type": ["string", "null"]}, "flags": INT, "neighbours": INT, "time": _num("robot clock, s"),
        "le": _num("LE_i against the scenario's source, m"),
    }, required=("t", "mode", "phase")),
    "/robot/info": _object("qbot.RobotInfo", "a robot's QBOT_INFO as heard", {
        "t": TS, "uptime_s": INT, "version": STR, "log_name": STR}, required=("t", "uptime_s", "version", "log_name")),
    "/robot/state": _object("qbot.HeardState", "a robot's state broadcast (an event of (16)) as heard", {
        "t": TS, **{k: v for k, v in DECODED["properties"].items() if k != "sender"}},
        required=("t", "x", "y", "px", "py", "events")),
}
CHANNELS.update(STATION_CHANNELS)


def schema_for(channel: str) -> tuple[str, bytes]:
    """(schema name, JSON Schema bytes) of a channel; a permissive object for unknown ones."""
    schema = CHANNELS.get(channel)
    if schema is None and channel.startswith("/robot"):  # the station's /robot<ID>/status ...
        head, _, rest = channel[1:].partition("/")
        if head[5:].isdigit():
            schema = STATION_CHANNELS.get(f"/robot/{rest}")
    if schema is None:
        schema = {"title": channel, "type": "object", "additionalProperties": True}
    return schema["title"], json.dumps(schema, sort_keys=True).encode()


# -- building a scene message -----------------------------------------------------------------------
def stamp(t_utc: float) -> dict:
    sec = int(t_utc)
    return {"sec": sec, "nsec": min(999_999_999, int(round((t_utc - sec) * 1e9)))}


_IDENT = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def poses_in_frame(t_utc: float, points) -> dict:
    """The ``/path`` message: ``points`` (x, y) as poses in the frame ``arena``."""
    return {"timestamp": stamp(t_utc), "frame_id": "arena",
            "poses": [{"position": {"x": x, "y": y, "z": 0.0}, "orientation": _IDENT} for x, y in points]}


def _sphere(x, y, size, rgba) -> dict:
    return {"pose": {"position": {"x": float(x), "y": float(y), "z": 0.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
            "size": {"x": size, "y": size, "z": size}, "color": dict(zip("rgba", rgba))}


ROBOT_COLOURS = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
                 (0.58, 0.4, 0.74), (0.55, 0.34, 0.29)]


def scene_update(t_utc: float, robot: int, hand, fused, leader, source, links=()) -> dict:
    """The ``/scene`` message of one robot at ``t_utc``: its hand point, fused estimate,
    leader (if it hosts one), the true source, and lines to the neighbours it hears."""
    r, g, b = ROBOT_COLOURS[(robot - 1) % len(ROBOT_COLOURS)]
    spheres = [_sphere(hand[0], hand[1], 0.25, (r, g, b, 1.0))]
    if fused is not None and None not in fused:
        spheres.append(_sphere(fused[0], fused[1], 0.15, (r, g, b, 0.5)))
    if leader is not None and None not in leader:
        spheres.append(_sphere(leader[0], leader[1], 0.1, (r, g, b, 0.3)))
    ident = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    origin = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": ident}
    lines = [{"type": 2, "pose": origin, "thickness": 0.03, "scale_invariant": False,
              "points": [p for (a, c) in links for p in ({"x": float(a[0]), "y": float(a[1]), "z": 0.0},
                                                        {"x": float(c[0]), "y": float(c[1]), "z": 0.0})],
              "color": {"r": r, "g": g, "b": b, "a": 0.6}, "colors": [], "indices": []}] if links else []
    texts = [{"pose": {"position": {"x": float(hand[0]), "y": float(hand[1]), "z": 0.4}, "orientation": ident},
              "billboard": True, "font_size": 14.0, "scale_invariant": True,
              "color": {"r": r, "g": g, "b": b, "a": 1.0}, "text": f"robot {robot}"}]
    entity = {"timestamp": stamp(t_utc), "frame_id": "arena", "id": f"robot{robot}",
              "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": [],
              "spheres": spheres, "lines": lines, "texts": texts,
              "arrows": [], "cubes": [], "cylinders": [], "triangles": [], "models": []}
    src = {"timestamp": stamp(t_utc), "frame_id": "arena", "id": "source", "lifetime": {"sec": 0, "nsec": 0},
           "frame_locked": False, "metadata": [], "spheres": [_sphere(source[0], source[1], 0.3, (0.9, 0.1, 0.1, 1.0))],
           "lines": [], "texts": [], "arrows": [], "cubes": [], "cylinders": [], "triangles": [], "models": []}
    return {"deletions": [], "entities": [entity, src]}
