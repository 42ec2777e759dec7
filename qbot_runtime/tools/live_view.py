"""The station's live view: the team in Foxglove while the trial runs (``qbot station --web PORT``).

A Foxglove WebSocket server (the ``foxglove-sdk`` package, ``foxglove.start_server``) on
loopback or the lab network, fed by what the station hears. Channels, all JSON-encoded with
their JSON Schemas (the well-known Foxglove ones where a panel exists), named like the
channels of a merged trial (``qbot log merge``) so one layout serves both:

``/arena``              foxglove.SceneUpdate   the arena's border and the source, every 2 s
``/robot<ID>/scene``    foxglove.SceneUpdate   the robot (at its mocap pose), its fused
                                               estimate, and lines to the robots within the
                                               scenario's radio range (the graph's edges), 10 Hz
``/robot<ID>/path``     foxglove.PosesInFrame  its hand positions from its broadcasts, 1 Hz
``/robot<ID>/status``   qbot.LiveStatus        mode, phase, cause, fre_i, events, overruns,
                                               battery, and LE_i against the scenario's source
``/events``             qbot.LiveEvent         each broadcast as it is heard (robot, event count,
                                               hand position, estimate)
``/station/notes``      qbot.LiveNote          what the station tells the operator (acks, refusals)

Log times are the station's wall clock (UTC ns). ``docs/foxglove-station-layout.json`` opens it.

Who may connect (issue 22): the sdk's server listens on an ephemeral loopback port with TLS and a
certificate of this run that no browser trusts; the port the operator gives is a front
(:mod:`qbot_runtime.tools.ws_front`) that relays a WebSocket upgrade only if it has no
``Origin`` (not a browser), an ``Origin`` in ``origins``, or the same origin as a loopback
``Host`` (or the bind address, or one of ``hosts``), and answers anything else with a 403.
"""

from __future__ import annotations

import json
import math
import time

from qbot_runtime.comm.packets import StateMessage
from qbot_runtime.comm.station_messages import RobotStatus
from qbot_runtime.logs.schemas import (INT, NUM, POSES_IN_FRAME, SCENE_UPDATE, STR, _num, _object, poses_in_frame,
                                       scene_update)
from qbot_runtime.logs.team import arena_scene, foxglove_layout
from qbot_runtime.logs.trial_log import encode_message
from qbot_runtime.tools.station import status_record

LIVE_STATUS = _object("qbot.LiveStatus", "a robot's status as the station heard it", {
    "t": _num("station clock, s"), "x": _num("m"), "y": _num("m"), "yaw": _num("rad"),
    "px": _num("fused estimate, m"), "py": _num("fused estimate, m"),
    "le": _num("LE_i: distance of the fused estimate to the scenario's source, m"),
    "events": INT, "overruns": INT, "fre": _num("fre_i so far, %"), "battery_mv": INT,
    "mode": STR, "phase": STR, "cause": {"type": ["string", "null"]}, "flags": INT, "neighbours": INT,
    "time": _num("robot clock, s")}, required=("t", "mode", "phase"), extra=False)
LIVE_EVENT = _object("qbot.LiveEvent", "a broadcast heard: the event trigger of (16) fired on a robot", {
    "t": _num("station clock, s"), "robot": INT, "events": INT, "x": NUM, "y": NUM, "px": NUM, "py": NUM},
    required=("t", "robot", "events"))
LIVE_NOTE = _object("qbot.LiveNote", "a line for the operator", {"t": _num("station clock, s"), "text": STR},
                    required=("t", "text"))
LIVE_PLOTS = (("Plot!le", "LE_i(t) live: fused estimate to the source, m", "status.le", "LE_{}"),
              ("Plot!events", "broadcasts so far (events of (16))", "status.events", "robot {}"),
              ("Plot!fre", "fre_i so far, %", "status.fre", "robot {}"))


def station_layout(ids, arena: dict) -> dict:
    """The Foxglove layout of the live view (the merged trial's 3D panel, live plots)."""
    return foxglove_layout(ids, arena, plots=LIVE_PLOTS)


class LiveView:
    """A Foxglove WebSocket server showing what a :class:`~qbot_runtime.tools.station.Station` hears."""

    SCENE_PERIOD, PATH_PERIOD, ARENA_PERIOD = 0.1, 1.0, 2.0

    def __init__(self, cfg, port: int = 8765, host: str = "127.0.0.1", wall=time.time, origins=(), hosts=()):
        """``origins``: the browser origins allowed besides none and same-origin (e.g.
        ``https://app.foxglove.dev``); ``hosts``: names a same-origin request's ``Host`` may
        carry besides loopback and ``host`` (see :class:`~qbot_runtime.tools.ws_front.OriginRule`)."""
        import foxglove

        from qbot_runtime.tools.ws_front import OriginFront, OriginRule, ephemeral_certificate

        rule = OriginRule(host, origins, hosts)  # a bad --web-origin is refused before anything opens
        cert, key = ephemeral_certificate()
        self._fg = foxglove
        self.cfg = cfg
        self.wall = wall
        self.ctx = foxglove.Context()
        self.server = foxglove.start_server(name="qbot station", host="127.0.0.1", port=0, context=self.ctx,
                                            tls_cert=cert, tls_key=key)
        try:
            self.front = OriginFront(rule, ("127.0.0.1", self.server.port), cert, host=host, port=port)
        except BaseException:
            self.server.stop()
            raise
        self.port = self.front.port  #: where clients connect (ws://host:port)
        self.backend_port = self.server.port  #: the sdk's own server (TLS, loopback), for tests
        self._channels: dict[str, object] = {}
        sc = cfg.scenario
        a = sc.arena
        self.arena = {"x_min": a.x_min, "x_max": a.x_max, "y_min": a.y_min, "y_max": a.y_max}
        self.source = tuple(sc.source)
        self.range = sc.radio.range
        self.station = None
        self._next = {"scene": 0.0, "path": 0.0, "arena": 0.0}
        self._notes_seen = 0
        self.published = 0

    def _channel(self, topic: str, schema: dict):
        ch = self._channels.get(topic)
        if ch is None:
            fg = self._fg
            ch = fg.Channel(topic, schema=fg.Schema(name=schema["title"], encoding="jsonschema",
                                                    data=json.dumps(schema).encode()),
                            message_encoding="json", context=self.ctx)
            self._channels[topic] = ch
        return ch

    def _publish(self, topic: str, schema: dict, message: dict) -> None:
        self._channel(topic, schema).log(encode_message(message), log_time=int(self.wall() * 1e9))  # NaN as null
        self.published += 1

    def attach(self, station) -> None:
        self.station = station

    # -- from the station ------------------------------------------------------------------
    def on_message(self, kind: str, robot: int, msg) -> None:
        now = self.station.clock() if self.station is not None else time.monotonic()
        if kind == "state" and isinstance(msg, StateMessage):
            self._publish("/events", LIVE_EVENT, {"t": now, "robot": robot, "events": msg.events,
                                                  "x": msg.position[0], "y": msg.position[1],
                                                  "px": msg.estimate[0], "py": msg.estimate[1]})
        elif kind == "status" and isinstance(msg, RobotStatus):
            rec = status_record(msg)
            rec["le"] = (math.hypot(msg.estimate[0] - self.source[0], msg.estimate[1] - self.source[1])
                         if self.source is not None and all(map(math.isfinite, msg.estimate)) else None)
            self._publish(f"/robot{robot}/status", LIVE_STATUS, {"t": now, **rec})

    def tick(self) -> None:
        """Publish what is due (scene 10 Hz, paths 1 Hz, arena every 2 s, new notes)."""
        st = self.station
        if st is None:
            return
        now, wall = st.clock(), self.wall()
        if now >= self._next["arena"]:
            self._next["arena"] = now + self.ARENA_PERIOD
            self._publish("/arena", SCENE_UPDATE, arena_scene(wall, self.arena, self.source))
        if now >= self._next["scene"]:
            self._next["scene"] = now + self.SCENE_PERIOD
            poses = {rid: v.status.pose for rid, v in st.robots.items()
                     if v.status is not None and all(map(math.isfinite, v.status.pose[:2]))}
            for rid, pose in poses.items():
                v = st.robots[rid]
                links = [((pose[0], pose[1]), (q[0], q[1])) for j, q in poses.items()
                         if j != rid and math.hypot(q[0] - pose[0], q[1] - pose[1]) < self.range]
                est = v.status.estimate
                fused = est if all(map(math.isfinite, est)) else None
                self._publish(f"/robot{rid}/scene", SCENE_UPDATE,
                              scene_update(wall, rid, pose[:2], fused, None, self.source or (math.nan, math.nan), links))
        if now >= self._next["path"]:
            self._next["path"] = now + self.PATH_PERIOD
            for rid, v in st.robots.items():
                if v.path:
                    self._publish(f"/robot{rid}/path", POSES_IN_FRAME, poses_in_frame(wall, list(v.path)))
        fresh = st.note_count - self._notes_seen
        if fresh > 0:
            for t, text in list(st.notes)[-min(fresh, len(st.notes)):]:
                self._publish("/station/notes", LIVE_NOTE, {"t": t, "text": text})
            self._notes_seen = st.note_count

    def close(self) -> None:
        for stop in (self.front.close, self.server.stop):
            try:
                stop()
            except Exception:  # noqa: BLE001 - close the other whatever one says
                pass


#: every channel of the live view and its schema, for tests and docs
def live_channels(ids) -> dict[str, dict]:
    out = {"/arena": SCENE_UPDATE, "/events": LIVE_EVENT, "/station/notes": LIVE_NOTE}
    for rid in ids:
        out.update({f"/robot{rid}/scene": SCENE_UPDATE, f"/robot{rid}/path": POSES_IN_FRAME,
                    f"/robot{rid}/status": LIVE_STATUS})
    return out



# -- a client: what the live view sends, drawn ---------------------------------------------------
def collect(url: str, seconds: float) -> dict[str, list]:
    """Connect to a live view as a Foxglove WebSocket client, subscribe to every channel it
    advertises, and return the decoded messages per topic received within ``seconds``."""
    import struct

    from websockets.sync.client import connect

    got: dict[str, list] = {}
    topics, subs = {}, {}
    end = time.monotonic() + seconds
    with connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:
        while time.monotonic() < end:
            try:
                m = ws.recv(timeout=max(0.01, end - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(m, str):
                doc = json.loads(m)
                if doc.get("op") == "advertise":
                    new = []
                    for ch in doc["channels"]:
                        topics[ch["id"]] = ch["topic"]
                        subs[len(subs) + 1] = ch["id"]
                        new.append({"id": len(subs), "channelId": ch["id"]})
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            if m[:1] != b"\x01":
                continue
            sub, _log_time = struct.unpack_from("<IQ", m, 1)
            topic = topics.get(subs.get(sub))
            if topic is not None:
                got.setdefault(topic, []).append(json.loads(m[13:]))
    return got


def draw(got: dict[str, list], png) -> None:
    """A top-down picture of what a live view sent: arena, source, robots, estimates, the
    graph's edges, paths, and the newest status of each robot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from qbot_runtime.logs.schemas import ROBOT_COLOURS

    fig, (ax, tx) = plt.subplots(1, 2, figsize=(11, 5.2), gridspec_kw={"width_ratios": [1.1, 1]})
    for ent in (got.get("/arena") or [{}])[-1].get("entities", []):
        for line in ent.get("lines", []):
            ax.plot([p["x"] for p in line["points"]], [p["y"] for p in line["points"]], color="0.5", lw=1.5)
        for sph in ent.get("spheres", []):
            ax.plot(sph["pose"]["position"]["x"], sph["pose"]["position"]["y"], "*", color="crimson", ms=16,
                    label="source")
    ids = sorted(int(t.split("/")[1][5:]) for t in got if t.startswith("/robot") and t.endswith("/scene"))
    rows = []
    for rid in ids:
        colour = ROBOT_COLOURS[(rid - 1) % len(ROBOT_COLOURS)]
        path = (got.get(f"/robot{rid}/path") or [{"poses": []}])[-1]["poses"]
        if path:
            ax.plot([p["position"]["x"] for p in path], [p["position"]["y"] for p in path], color=colour, lw=1, alpha=0.7)
        robot = next((e for e in got[f"/robot{rid}/scene"][-1]["entities"] if e["id"] == f"robot{rid}"), None)
        if robot is not None:
            for line in robot.get("lines", []):
                pts = line["points"]
                for a, b in zip(pts[::2], pts[1::2]):
                    ax.plot([a["x"], b["x"]], [a["y"], b["y"]], color=colour, lw=0.8, ls="--", alpha=0.6)
            sph = robot["spheres"]
            ax.plot(sph[0]["pose"]["position"]["x"], sph[0]["pose"]["position"]["y"], "o", color=colour, ms=11,
                    label=f"robot {rid}")
            if len(sph) > 1:
                ax.plot(sph[1]["pose"]["position"]["x"], sph[1]["pose"]["position"]["y"], "x", color=colour, ms=9,
                        mew=2)
        st = (got.get(f"/robot{rid}/status") or [None])[-1]
        if st is not None:
            le = st.get("le")
            rows.append([str(rid), st["phase"], st["mode"], st.get("cause") or "", f"{st.get('fre') or 0:.2f}",
                         str(st.get("events")), "-" if le is None else f"{le:.2f}"])
    ax.set_aspect("equal")
    ax.set_xlabel("x, m")
    ax.set_ylabel("y, m")
    ax.set_title("robots (o), fused estimates (x), graph edges (--), paths", fontsize=10)
    ax.legend(loc="upper left", fontsize=8)
    tx.axis("off")
    if rows:
        table = tx.table(cellText=rows, colLabels=["robot", "phase", "mode", "cause", "fre_i %", "events", "LE_i m"],
                         loc="upper center")
        table.auto_set_font_size(False)
        table.set_fontsize(8)
        table.scale(1.05, 1.6)
    notes = [n["text"] for n in got.get("/station/notes", [])][-8:]
    tx.text(0.0, 0.45, "station notes since connecting:\n" + ("\n".join(notes) or "none"), fontsize=8, va="top",
            family="monospace", transform=tx.transAxes)
    events = len(got.get("/events", []))
    tx.set_title(f"/robot<ID>/status; {events} broadcasts on /events", fontsize=10)
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)
