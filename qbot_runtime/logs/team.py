"""One trial's robots on one timeline: clock checks from the radio traffic, ``qbot log merge``.

(The clock assumption is docs/design.md section 9.)

Each robot writes its own log on its own computer; ``log_time`` is UTC as that computer's
clock tells it (:mod:`qbot_runtime.logs.trial_log`). Laying the logs of a trial on one time
axis therefore assumes the robots' clocks agree: on real robots, NTP (or PTP) against one
server on the lab network, which keeps them within a few milliseconds of each other. The
runtime itself needs it too: a packet whose signing time is more than ``security.max_age``
(1 s) away from the receiver's clock is refused.

Clock check
-----------
The radio traffic measures the clocks. A packet robot i sends is in i's ``/radio/tx`` at
its send time ``s`` and in j's ``/radio/rx`` at its receive time ``r``, both in log time,
matched by (sender, sequence number, sender time). With robot k's clock off by ``o_k``,
``r - s = L + o_j - o_i`` for a latency ``L >= 0`` (the Zigbee hop and the receiver's next
tick). The smallest delay of each direction, ``d_ij`` and ``d_ji``, is the least-queued
packet; with equal smallest latencies both ways (the NTP assumption),
``o_j - o_i = (d_ij - d_ji) / 2``, wrong by at most half the round trip
``(d_ij + d_ji) / 2``. The offsets of all robots against the lowest id are the least-squares
solution over the pairs measured both ways; a robot that never exchanged packets both ways
with a measured robot is *unmeasured*. An offset is *beyond tolerance* when ``|o| - bound >
tolerance`` (default :data:`TOLERANCE`, 50 ms: five ticks of a 100 Hz plot, a tenth of the
radio's typical broadcast period): detected for sure, and large enough to matter.

Merge
-----
:func:`merge` writes one MCAP file with every robot's channels under ``/robot<ID>/...``
(the same schemas, the messages' bytes unchanged), its metadata records as
``robot<ID>/<name>``, a ``merge`` record (the robots, their source files, the clock check,
whether the times were aligned), and ``/arena``: a ``foxglove.SceneUpdate`` with the
arena's border and the source, once at the start. ``align=True`` shifts each robot's times
by its measured offset (the messages' own ``t`` and the scene stamps stay as recorded).
The station's log (``qbot station``), when the trial folder has one, goes in too, unshifted,
its channels under ``/station`` (``/station/command``, ``/station/robot<ID>/status``...) and
its metadata as ``station/<name>``. Beside it, ``<out>.layout.json``: a Foxglove layout for these robots
(:func:`foxglove_layout`).
"""

from __future__ import annotations

import heapq
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from qbot_runtime.errors import ConfigError
from qbot_runtime.logs.log_reader import LogFile, open_log
from qbot_runtime.logs.schemas import ROBOT_COLOURS, SCENE_UPDATE, stamp

__all__ = ["TOLERANCE", "ClockCheck", "PairDelay", "MergeResult", "clock_check", "find_team", "merge",
           "foxglove_layout", "arena_scene"]

MERGE = "merge"  #: the metadata record of a merged log
TOLERANCE = 0.05  #: s: clock offsets a team timeline accepts (see the module docstring)
RADIO = ("/radio/tx", "/radio/rx")


@dataclass
class PairDelay:
    """The packets from ``sender`` that ``receiver`` logged, matched with the sender's log."""

    sender: int
    receiver: int
    packets: int
    min_delay: float  #: s, receive log time - send log time, smallest
    median_delay: float


@dataclass
class ClockCheck:
    """What the radio traffic says of the robots' clocks (see the module docstring)."""

    reference: int | None
    offsets: dict[int, float] = field(default_factory=dict)  #: robot -> its clock - the reference's, s
    bounds: dict[int, float] = field(default_factory=dict)  #: robot -> most the offset can be wrong by, s
    pairs: list[PairDelay] = field(default_factory=list)
    unmeasured: list[int] = field(default_factory=list)
    tolerance: float = TOLERANCE

    def beyond_tolerance(self) -> list[int]:
        return [k for k, o in self.offsets.items() if abs(o) - self.bounds[k] > self.tolerance]

    def as_dict(self) -> dict:
        return {"reference": self.reference, "offsets_s": {str(k): v for k, v in self.offsets.items()},
                "bounds_s": {str(k): v for k, v in self.bounds.items()}, "unmeasured": self.unmeasured,
                "tolerance_s": self.tolerance, "beyond_tolerance": self.beyond_tolerance(),
                "pairs": [vars(p) for p in self.pairs]}

    def describe(self) -> str:
        """A line (or a few) for the terminal."""
        if self.reference is None or len(self.offsets) < 2:
            text = "clocks: not checked (no packets matched between two robots' logs)"
        else:
            parts = [f"robot {k} {1e3 * o:+.1f} ms (+-{1e3 * self.bounds[k]:.1f})"
                     for k, o in sorted(self.offsets.items()) if k != self.reference]
            text = f"clocks against robot {self.reference}, from the radio traffic: " + ", ".join(parts)
        if self.unmeasured:
            text += f"\n  unmeasured (no two-way traffic): robot(s) {', '.join(map(str, self.unmeasured))}"
        bad = self.beyond_tolerance()
        if bad:
            text += (f"\n  WARNING: robot(s) {', '.join(map(str, bad))} beyond the {1e3 * self.tolerance:.0f} ms "
                     "tolerance: their clocks disagree (is NTP running on every robot?); qbot log merge "
                     "--align shifts them onto the reference's timeline")
        return text


def _sender_key(d: dict) -> tuple | None:
    try:
        return int(d["sender"]), int(d["seq"]) & 0xFF, round(float(d["time"]) * 1000) % (1 << 32)
    except (KeyError, TypeError, ValueError, OverflowError):
        return None


def _radio(lf: LogFile) -> tuple[dict, list]:
    """(sent: key -> first send time, received: [(key, receive time)]) in log seconds."""
    sent, received = {}, []
    wanted = [c for c in RADIO if c in lf.channels]
    for channel, t, msg in (lf.messages(wanted) if wanted else ()):
        d = msg.get("decoded")
        key = _sender_key(d) if isinstance(d, dict) else None
        if key is None:
            continue
        if channel == "/radio/tx":
            sent.setdefault(key, t)
        else:
            received.append((key, t))
    return sent, received


def clock_check(logs: dict[int, LogFile], tolerance: float = TOLERANCE) -> ClockCheck:
    """The clock offsets of ``logs`` (robot id -> its log) from their radio traffic."""
    radio = {rid: _radio(lf) for rid, lf in logs.items()}
    delays: dict[tuple[int, int], list[float]] = {}
    for j, (_sent, received) in radio.items():
        for key, r in received:
            i = key[0]
            if i == j or i not in radio:
                continue
            s = radio[i][0].get(key)
            if s is not None:
                delays.setdefault((i, j), []).append(r - s)
    pairs = [PairDelay(i, j, len(d), float(min(d)), float(np.median(d))) for (i, j), d in sorted(delays.items())]
    check = ClockCheck(reference=min(logs) if logs else None, pairs=pairs, tolerance=tolerance)
    mins = {(p.sender, p.receiver): p.min_delay for p in pairs}
    two_way = sorted({(min(i, j), max(i, j)) for (i, j) in mins if (j, i) in mins})
    # components reached from the reference through two-way pairs
    ref = check.reference
    reached, frontier, bound = {ref}, [ref], {ref: 0.0}
    while frontier:
        a = frontier.pop()
        for i, j in two_way:
            for x, y in ((i, j), (j, i)):
                if x == a and y not in reached:
                    reached.add(y)
                    bound[y] = bound[a] + (mins[(i, j)] + mins[(j, i)]) / 2
                    frontier.append(y)
    ids = sorted(reached)
    check.unmeasured = sorted(set(logs) - reached)
    if len(ids) < 2:
        if ref is not None:
            check.offsets, check.bounds = {ref: 0.0}, {ref: 0.0}
        return check
    col = {k: n for n, k in enumerate(k for k in ids if k != ref)}
    rows, rhs = [], []
    for i, j in two_way:
        if i in reached and j in reached:
            row = np.zeros(len(col))
            if j in col:
                row[col[j]] += 1.0
            if i in col:
                row[col[i]] -= 1.0
            rows.append(row)
            rhs.append((mins[(i, j)] - mins[(j, i)]) / 2)  # o_j - o_i
    sol = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]
    check.offsets = {ref: 0.0, **{k: float(sol[n]) for k, n in col.items()}}
    check.bounds = {k: float(bound[k]) for k in ids}
    return check


# -- the team of one trial ---------------------------------------------------------------------

def _robot_id(lf: LogFile) -> int:
    try:
        return int(lf.metadata["software"]["robot_id"])
    except (KeyError, ValueError):
        raise ConfigError("the log has no robot id in its metadata: not a robot log of this project",
                          source=str(lf.path)) from None


def find_team(folder) -> dict[int, LogFile]:
    """The robot logs of one trial in ``folder`` (its ``*.mcap`` files), by robot id."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError("not a folder", source=str(folder))
    paths = sorted(p for p in folder.glob("*.mcap") if p.is_file())
    if not paths:
        nested = sorted({p.parent for p in folder.rglob("*.mcap")})
        if nested:
            shown = ", ".join(str(p.relative_to(folder)) for p in nested[:3]) + (", ..." if len(nested) > 3 else "")
            raise ConfigError(f"no logs in the folder itself but {len(nested)} trial folder(s) below it ({shown}): "
                              "merge one trial at a time", source=str(folder))
        raise ConfigError("no .mcap logs in this folder", source=str(folder))
    team: dict[int, LogFile] = {}
    for p in paths:
        lf = open_log(p)
        if is_merged(lf) or is_station(lf):
            continue  # an earlier merge of this trial; the station's log (merge() takes it apart)
        rid = _robot_id(lf)
        if rid in team:
            raise ConfigError(f"two logs of robot {rid}: {team[rid].path.name} and {p.name} (one trial per folder)",
                              source=str(folder))
        team[rid] = lf
    if not team:
        raise ConfigError("only merged logs in this folder, no robot logs", source=str(folder))
    return dict(sorted(team.items()))


def is_station(lf: LogFile) -> bool:
    """The log of ``qbot station`` (what the station sent and heard)."""
    return "station" in lf.metadata


def find_station(folder) -> LogFile | None:
    """The station's log among a trial's files, if there is one (the newest, if several)."""
    found = [lf for lf in (open_log(p) for p in sorted(Path(folder).glob("*.mcap")) if p.is_file()) if is_station(lf)]
    return found[-1] if found else None


def station_topic(topic: str) -> str:
    """Where a station log's channel goes in a merged trial: under ``/station``."""
    return topic if topic.startswith("/station/") else "/station" + topic


def is_merged(lf: LogFile) -> bool:
    """Whether ``lf`` is a team log written by :func:`merge` (not one robot's)."""
    return MERGE in lf.metadata


def _scenario_data(lf: LogFile) -> dict:
    try:
        data = yaml.safe_load(lf.metadata["config"]["scenario"])
    except (KeyError, yaml.YAMLError):
        return {}
    return data if isinstance(data, dict) else {}


def arena_scene(t_utc: float, arena: dict, source) -> dict:
    """``/arena``: the arena's border and the source (sphere and label), frame ``arena``."""
    x0, x1, y0, y1 = (float(arena.get(k, d)) for k, d in (("x_min", 0.0), ("x_max", 30.0), ("y_min", 0.0),
                                                           ("y_max", 30.0)))
    ident = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    origin = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": ident}
    corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)]
    grey = {"r": 0.6, "g": 0.6, "b": 0.6, "a": 1.0}
    entity = {"timestamp": stamp(t_utc), "frame_id": "arena", "id": "arena", "lifetime": {"sec": 0, "nsec": 0},
              "frame_locked": False, "metadata": [{"key": "size_m", "value": f"{x1 - x0:g} x {y1 - y0:g}"}],
              "lines": [{"type": 0, "pose": origin, "thickness": 0.05, "scale_invariant": False,
                         "points": [{"x": x, "y": y, "z": 0.0} for x, y in corners], "color": grey,
                         "colors": [], "indices": []}],
              "spheres": [], "texts": [], "arrows": [], "cubes": [], "cylinders": [], "triangles": [], "models": []}
    if source is not None:
        sx, sy = float(source[0]), float(source[1])
        red = {"r": 0.9, "g": 0.1, "b": 0.1, "a": 1.0}
        entity["spheres"] = [{"pose": {"position": {"x": sx, "y": sy, "z": 0.0}, "orientation": ident},
                              "size": {"x": 0.3, "y": 0.3, "z": 0.3}, "color": red}]
        entity["texts"] = [{"pose": {"position": {"x": sx, "y": sy, "z": 0.5}, "orientation": ident},
                            "billboard": True, "font_size": 14.0, "scale_invariant": True, "color": red,
                            "text": "source"}]
    return {"deletions": [], "entities": [entity]}


def _hex(rgb) -> str:
    return "#" + "".join(f"{round(255 * c):02x}" for c in rgb)


#: the plots of a merged trial: (panel id, title, field under /robot<ID>/, legend)
MERGED_PLOTS = (("Plot!le", "LE_i(t): distance of the fused estimate to the source, m", "estimate.le", "LE_{}"),
                ("Plot!events", "broadcasts so far (events of (16))", "estimate.events", "robot {}"),
                ("Plot!spread", "particle cloud spread, m", "estimate.spread", "robot {}"))


def foxglove_layout(ids, arena: dict | None = None, plots=MERGED_PLOTS) -> dict:
    """A Foxglove layout for a merged trial of robots ``ids``: a top-down 3D view of the
    arena with every robot's scene and path, and plots of LE_i(t), fre_i's broadcasts and
    the failsafe modes' commanded torques. Import it in Foxglove (Layouts > Import)."""
    arena = arena or {}
    cx = (float(arena.get("x_min", 0.0)) + float(arena.get("x_max", 30.0))) / 2
    cy = (float(arena.get("y_min", 0.0)) + float(arena.get("y_max", 30.0))) / 2
    size = max(float(arena.get("x_max", 30.0)) - float(arena.get("x_min", 0.0)),
               float(arena.get("y_max", 30.0)) - float(arena.get("y_min", 0.0)))
    topics = {"/arena": {"visible": True}}
    for rid in ids:
        colour = _hex(ROBOT_COLOURS[(rid - 1) % len(ROBOT_COLOURS)])
        topics[f"/robot{rid}/scene"] = {"visible": True}
        topics[f"/robot{rid}/path"] = {"visible": True, "type": "line", "lineWidth": 0.05, "gradient": [colour, colour]}
    three_d = {
        "followTf": "arena", "followMode": "follow-none",
        "cameraState": {"perspective": False, "distance": 1.3 * size, "phi": 0.0, "thetaOffset": 0.0,
                        "target": [0, 0, 0], "targetOffset": [cx, cy, 0], "targetOrientation": [0, 0, 0, 1],
                        "fovy": 45, "near": 0.01, "far": 5000},
        "scene": {"transforms": {"showLabel": False}},
        "layers": {"grid": {"layerId": "foxglove.Grid", "instanceId": "grid", "label": "1 m grid", "visible": True,
                            "frameId": "arena", "size": round(size), "divisions": round(size), "lineWidth": 1,
                            "color": "#248eff33", "position": [cx, cy, 0], "rotation": [0, 0, 0]}},
        "topics": topics,
    }

    def plot(title, field_, label):
        return {"title": title, "paths": [{"value": f"/robot{rid}/{field_}", "enabled": True, "label": label.format(rid),
                                           "timestampMethod": "receiveTime",
                                           "color": _hex(ROBOT_COLOURS[(rid - 1) % len(ROBOT_COLOURS)])}
                                          for rid in ids],
                "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True, "legendDisplay": "floating",
                "isSynced": True, "xAxisVal": "timestamp"}

    (p1, *_), (p2, *_), (p3, *_) = plots
    return {
        "configById": {"3D!team": three_d, **{pid: plot(title, field_, label) for pid, title, field_, label in plots}},
        "globalVariables": {}, "userNodes": {}, "linkedGlobalVariables": [],
        "playbackConfig": {"speed": 1.0},
        "layout": {"direction": "row", "first": "3D!team", "splitPercentage": 55,
                   "second": {"direction": "column", "first": p1, "splitPercentage": 50,
                              "second": {"direction": "column", "first": p2, "second": p3}}},
    }


@dataclass
class MergeResult:
    out: Path
    layout: Path
    robots: dict[int, str]  #: robot id -> source file name
    messages: int
    clock: ClockCheck
    aligned: bool
    cut: list[int]  #: robots whose log was cut short (recovered part merged)

    def describe(self) -> str:
        lines = [f"wrote {self.out}: robots {', '.join(map(str, self.robots))}, {self.messages:,} messages"
                 + (" (times aligned to the measured clock offsets)" if self.aligned else ""),
                 f"  {self.clock.describe()}"]
        if self.cut:
            lines.append(f"  log(s) of robot(s) {', '.join(map(str, self.cut))} were cut short: merged what was recovered")
        lines.append(f"  Foxglove layout: {self.layout} (Layouts > Import), then open {self.out.name}")
        return "\n".join(lines)


def merge(folder, out, align: bool = False, tolerance: float = TOLERANCE,
          progress: Callable[[int, int], None] | None = None) -> MergeResult:
    """Merge the robot logs of one trial in ``folder`` into ``out`` (see the module docstring).

    Raises
    ------
    ConfigError
        No logs, several trials, two logs of one robot, a log that is not a robot log, an
        output that cannot be written (or is one of the inputs).
    """
    from mcap.writer import CompressionType, Writer

    if not (isinstance(tolerance, (int, float)) and math.isfinite(tolerance) and tolerance >= 0):
        raise ConfigError(f"the clock tolerance must be a number of seconds >= 0, got {tolerance!r}")
    team = find_team(folder)
    station = find_station(folder)
    out = Path(out)
    if out.resolve() in {lf.path.resolve() for lf in team.values()}:
        raise ConfigError("the output is one of the logs being merged", source=str(out))
    check = clock_check(team, tolerance)
    shift_ns = {rid: round(check.offsets.get(rid, 0.0) * 1e9) if align else 0 for rid in team}
    data = {rid: _scenario_data(lf) for rid, lf in team.items()}
    first = next(iter(data.values()))
    arena, source = first.get("arena") or {}, first.get("source")
    layout_path = out.with_name(out.stem + ".layout.json")
    total = sum(sum(lf.channels.values()) for lf in team.values()) + (sum(station.channels.values()) if station else 0)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        f = open(out, "wb")
    except OSError as exc:
        raise ConfigError(f"cannot create the merged log: {exc.strerror or exc}", source=str(out)) from None
    written = 0
    try:
        with f:
            w = Writer(f, compression=CompressionType.ZSTD)
            w.start(profile="", library="qbot-runtime merge")
            for rid, lf in team.items():
                for name, rec in lf.metadata.items():
                    w.add_metadata(f"robot{rid}/{name}", rec)
            if station is not None:
                for name, rec in station.metadata.items():
                    w.add_metadata(f"station/{name}", rec)
            w.add_metadata(MERGE, {"robots": json.dumps({str(k): lf.path.name for k, lf in team.items()}),
                                     "station": station.path.name if station is not None else "",
                                     "aligned": str(align).lower(), "clock_check": json.dumps(check.as_dict()),
                                     "clock_assumption": "robots' clocks synchronised (NTP or PTP on the lab network)"})
            schema_ids: dict[tuple[str, str], int] = {}
            channel_ids: dict[str, int] = {}

            def channel(topic: str, schema) -> int:
                cid = channel_ids.get(topic)
                if cid is None:
                    schema = schema if isinstance(schema, dict) else {"title": topic, "type": "object"}
                    text = json.dumps(schema, sort_keys=True)
                    sid = schema_ids.get((schema.get("title", topic), text))
                    if sid is None:
                        sid = schema_ids[(schema.get("title", topic), text)] = w.register_schema(
                            str(schema.get("title", topic)), "jsonschema", text.encode())
                    cid = channel_ids[topic] = w.register_channel(topic, "json", sid)
                return cid

            starts = [lf.start_time for lf in team.values() if lf.start_time is not None]
            if starts:
                t0 = min(starts)
                ns = round(t0 * 1e9)
                w.add_message(channel("/arena", SCENE_UPDATE), log_time=ns, publish_time=ns,
                              data=json.dumps(arena_scene(t0, arena, source)).encode())
                written += 1

            def stream(rid, lf):
                shift = shift_ns.get(rid, 0)
                for topic, ns, payload in lf.raw_messages():
                    yield ns + (-shift), rid, topic, ns, payload

            streams = [stream(r, lf) for r, lf in team.items()]
            if station is not None:  # robot id 0: the station's log, its channels under /station
                streams.append(stream(0, station))
            for new_ns, rid, topic, ns, payload in heapq.merge(*streams):
                if rid == 0:
                    cid = channel(station_topic(topic), station.schemas.get(topic))
                else:
                    cid = channel(f"/robot{rid}{topic}", team[rid].schemas.get(topic))
                w.add_message(cid, log_time=max(0, new_ns), publish_time=ns, data=payload)
                written += 1
                if progress is not None and written % 20000 == 0:
                    progress(written, total)
            w.finish()
    except OSError as exc:
        raise ConfigError(f"cannot write the merged log: {exc.strerror or exc}", source=str(out)) from None
    if progress is not None:
        progress(written, total)
    try:
        layout_path.write_text(json.dumps(foxglove_layout(list(team), arena), indent=2) + "\n", encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot write the layout: {exc.strerror or exc}", source=str(layout_path)) from None
    return MergeResult(out, layout_path, {k: lf.path.name for k, lf in team.items()}, written, check, align,
                       [k for k, lf in team.items() if not lf.complete])
