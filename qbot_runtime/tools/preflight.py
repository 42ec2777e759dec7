"""``qbot preflight``: open every device a robot config names, report what answered, close.

The check a user runs on each robot before a trial. For each device (radio, mocap, signal
sensor, motor base) it opens the driver by URL, asks it for ``info()`` (radio firmware,
address and maximum payload; NatNet server version and whether the robot's rigid body is
tracked; base mode and battery; sensor sample rate), waits briefly for live data where the
device streams it, and closes it again. The signing key file is checked too. Nothing moves:
the base is only opened, asked and stopped.

Listening on the air
--------------------
While the other devices are checked, and for at least ``listen_s`` seconds (by default the
``wait_s`` every device gets for live data, 2 s), a thread decodes every frame the radio
hears with the team key, as ``qbot run`` would
(:class:`~qbot_runtime.comm.mavlink_codec.MavlinkCodec` with the robot's id, the team's ids and
``security.max_age``), and reports each sender: robot id, link-layer source (XBee 64-bit
address, UDP ``ip:port``), correctly signed frames, and how far its signing clock is from
this one. The radio check fails when one robot id is heard from two sources (two robots
configured with one id), when this robot's own id is heard (another robot has it, or its
frames are sent back), or when a sender's clock is further off than ``security.max_age``
(``qbot run`` would drop all its frames). Frames that fail their signature, come from ids
outside the team, or are malformed are counted and shown, not failed on: they may be an
intruder, or a robot with another key file.
"""

from __future__ import annotations

import threading
import time
from dataclasses import asdict, dataclass, field

from qbot_runtime.device_url import open_base, open_device
from qbot_runtime.errors import PacketError, QbotError
from qbot_runtime.config.robot_file import RobotConfig

KINDS = ("radio", "mocap", "sensor", "base")


@dataclass
class DeviceReport:
    kind: str
    url: str
    ok: bool
    info: dict = field(default_factory=dict)
    error: str = ""


@dataclass
class HeardSender:
    """One (robot id, link-layer source) heard by :func:`listen`."""

    robot_id: int
    source: str
    frames: int = 0  #: frames with a valid signature (all well-formed ones without a key)
    accepted: int = 0  #: of those, what ``qbot run`` would take
    stale: int = 0  #: beyond ``security.max_age``
    clock_offset_ms: tuple[float, float] | None = None  #: (min, max) of this clock minus the sender's, ms
    version: str | None = None  #: the qbot-runtime version its QBOT_INFO reports, if one was heard


@dataclass
class ListenReport:
    """What the radio heard in :func:`listen`."""

    seconds: float
    heard: list[HeardSender]
    dropped: dict  #: drop reason -> frames (bad signature, unknown ids, malformed, replayed...)
    problems: list[str]
    station_id: int | None = None  #: the station's system id, for a station-run robot

    def as_dict(self) -> dict:
        return {"seconds": round(self.seconds, 3), "heard": [asdict(h) for h in self.heard],
                "dropped": dict(self.dropped), "problems": list(self.problems), "station_id": self.station_id}


def listen(radio, codec, seconds: float, *, until: threading.Event | None = None, wall=time.time) -> ListenReport:
    """Decode what ``radio`` hears for ``seconds`` (and until ``until`` is set, if given).

    ``codec`` is a :class:`~qbot_runtime.comm.mavlink_codec.MavlinkCodec` of this robot with the
    team key. Returns the senders, the drops by reason and the problems that fail the check
    (see the module docstring). Never raises a :class:`PacketError`.
    """
    from qbot_runtime.comm.mavlink_codec import ConflictingSender, OwnIdPacket, StalePacket, signing_time
    from qbot_runtime.comm.station_messages import RobotInfo

    t0 = time.monotonic()
    deadline = t0 + max(0.0, float(seconds))
    heard: dict[tuple[int, str], HeardSender] = {}
    dropped: dict[str, int] = {}
    while True:
        for payload, meta in radio.poll():
            msg = None
            try:
                msg = codec.decode(payload, meta.source)
                rid, ok, stale = msg.sender, True, False
            except (OwnIdPacket, ConflictingSender, StalePacket) as exc:  # correctly signed
                rid, ok, stale = exc.sender, False, isinstance(exc, StalePacket)
            except PacketError as exc:
                reason = getattr(exc, "reason", "error")
                dropped[reason] = dropped.get(reason, 0) + 1
                continue
            h = heard.get((rid, meta.source))
            if h is None:
                h = heard[(rid, meta.source)] = HeardSender(rid, meta.source)
            h.frames += 1
            h.accepted += ok
            if isinstance(msg, RobotInfo):
                h.version = msg.version
            h.stale += stale
            sent = signing_time(payload)
            if sent is not None:
                off = (wall() - sent) * 1e3
                lo, hi = h.clock_offset_ms or (off, off)
                h.clock_offset_ms = (min(lo, off), max(hi, off))
        now = time.monotonic()
        if now >= deadline and (until is None or until.is_set()):
            break
        time.sleep(0.005)
    senders = sorted(heard.values(), key=lambda h: (h.robot_id, h.source))
    return ListenReport(time.monotonic() - t0, senders, dropped, _problems(senders, codec),
                        getattr(codec, "station_id", None))


def _problems(senders: list[HeardSender], codec) -> list[str]:
    problems = []
    by_id: dict[int, list[HeardSender]] = {}
    for h in senders:
        by_id.setdefault(h.robot_id, []).append(h)
    for rid, hs in sorted(by_id.items()):
        where = ", ".join(f"{h.source or '?'} ({h.frames} frames)" for h in hs)
        if rid == codec.system_id:
            problems.append(f"this robot's own id {rid} is on the air from {where}: another robot is "
                            f"configured with it, or this robot's frames are sent back")
        elif len(hs) > 1:
            problems.append(f"robot {rid} is heard from {len(hs)} sources: {where}; two robots are "
                            f"configured with id {rid}")
    from qbot_runtime.runtime.robot_runtime import software_version

    mine = software_version()
    for h in senders:  # QBOT_INFO carries a robot's version (8 characters on the air)
        if h.version is not None and h.version != mine[:8]:
            problems.append(f"robot {h.robot_id} ({h.source or '?'}) runs qbot-runtime {h.version}, this robot "
                            f"{mine}: install the same version on every robot and the station")
    max_age = codec.max_age / 1e5 if codec.max_age is not None else None
    for h in senders:
        if h.stale and max_age is not None:
            lo, hi = h.clock_offset_ms or (0.0, 0.0)
            worst = lo if abs(lo) > abs(hi) else hi
            problems.append(f"robot {h.robot_id} ({h.source or '?'}): its clock is {worst / 1e3:+.3f} s from "
                            f"this one, beyond security.max_age {max_age:g} s; synchronise the clocks "
                            f"(qbot run would drop its frames)")
    return problems


def _listener(rc: RobotConfig, dev, listen_s: float, done: threading.Event):
    """Start listening on ``dev`` in a thread; returns (thread, result list)."""
    from qbot_runtime.comm.mavlink_codec import MavlinkCodec, load_key

    sec = rc.file.security
    key = None
    if sec.key_file:
        try:
            key = load_key(rc.resolve(sec.key_file))
        except QbotError:
            key = None  # the key check below fails; listen without verifying
    result: list = []
    st = rc.file.station  # a station-run robot hears the station too (its heartbeat, with its clock)
    station_keys = None
    if st is not None:
        try:
            station_key = load_key(rc.resolve(st.key_file))
        except QbotError:
            station_key = None
        station_keys = {st.system_id: station_key} if station_key is not None else None

    def run():
        try:
            codec = MavlinkCodec(rc.robot_id, key=key, link_id=sec.link_id, allow_unsigned=sec.allow_unsigned,
                                 max_age_s=sec.max_age, team=[r.id for r in rc.scenario.robots],
                                 station_id=None if st is None else st.system_id, sender_keys=station_keys)
            result.append(listen(dev, codec, listen_s, until=done))
        except QbotError as exc:
            result.append(exc)

    thread = threading.Thread(target=run, name="preflight-listen", daemon=True)
    thread.start()
    return thread, result


def _probe(kind: str, dev, rc: RobotConfig, wait_s: float) -> dict:
    """Wait up to ``wait_s`` for live data from a streaming device; add what was seen."""
    deadline = time.monotonic() + wait_s
    seen: dict = {}
    while time.monotonic() < deadline:
        if kind == "mocap":
            pose = dev.latest()
            if pose is not None:
                seen = {"pose": [round(pose.x, 4), round(pose.y, 4), round(pose.yaw, 4)], "tracking_valid": pose.valid}
                if pose.valid:
                    break
        elif kind == "sensor":
            s = dev.read()
            if s is not None:
                seen = {"reading": s.value}
                break
        elif kind == "base":
            ws = dev.wheel_speeds()
            if ws is not None:
                seen = {"wheel_speeds": [ws.left, ws.right]}
                break
        else:
            break
        time.sleep(0.01)
    return seen


def _release(kind: str, dev) -> str:
    """Stop a base and close any device; what went wrong, or "" (never raises a QbotError)."""
    problems = []
    if kind == "base":
        try:
            dev.stop()
        except (QbotError, OSError) as exc:
            problems.append(f"stop failed: {exc}")
    try:
        dev.close()
    except (QbotError, OSError) as exc:
        problems.append(f"close failed: {exc}")
    return "; ".join(problems)


def run_preflight(rc: RobotConfig, wait_s: float = 2.0, listen_s: float | None = None) -> list[DeviceReport]:
    """Check every device of ``rc`` (see the module docstring); one report per device and
    one for the key. The radio listens for ``listen_s`` at least (None: as long as ``wait_s``,
    the time given to every device for live data; 0: not at all), while the other devices
    are checked."""
    if listen_s is None:
        listen_s = wait_s
    reports = []
    context = {"radio": {}, "mocap": {}, "sensor": {}}
    listening = None  # (radio, its report index, thread, result, done event)
    try:
        for kind in KINDS:
            url = getattr(rc.devices, kind)
            try:  # the base as qbot run opens it: behind its guard process with failsafe.guard
                dev = (open_base(url, rc.scenario, None) if kind == "base"
                       else open_device(kind, url, **context[kind]))
            except QbotError as exc:
                reports.append(DeviceReport(kind, url, False, error=str(exc)))
                continue
            keep_open = False
            try:
                live = _probe(kind, dev, rc, wait_s)
                if kind in ("sensor", "base"):
                    time.sleep(min(wait_s, 0.3))  # let the driver measure its rates
                info = dict(dev.info())
                info.update(live)
                ok = True
                problem = ""
                if kind in ("mocap", "sensor") and not live:
                    ok, problem = False, f"no data within {wait_s:g} s"
                if kind == "mocap" and live and not live.get("tracking_valid", False):
                    ok, problem = False, "the rigid body is not tracked (tracking-valid flag off)"
                reports.append(DeviceReport(kind, url, ok, info, problem))
                if kind == "radio" and listen_s > 0:  # listens while the other devices are checked
                    done = threading.Event()
                    listening = (dev, len(reports) - 1, *_listener(rc, dev, listen_s, done), done)
                    keep_open = True
            except QbotError as exc:
                reports.append(DeviceReport(kind, url, False, error=str(exc)))
            finally:
                problem = "" if keep_open else _release(kind, dev)
            if problem:  # the device could not be stopped or closed: the check fails, the rest go on
                last = reports[-1]
                error = "; ".join(e for e in (last.error, problem) if e)
                reports[-1] = DeviceReport(kind, url, False, last.info, error)
    finally:  # the radio stays open while it listens; closed here whatever happened
        if listening is not None:
            reports[listening[1]] = _heard(reports[listening[1]], listening)
    key_file = rc.file.security.key_file
    if key_file:
        from qbot_runtime.comm.mavlink_codec import load_key

        path = rc.resolve(key_file)
        try:
            load_key(path)
            reports.append(DeviceReport("key", str(path), True, {"bytes": 32}))
        except QbotError as exc:
            reports.append(DeviceReport("key", str(path), False, error=str(exc)))
    elif not rc.file.security.allow_unsigned:
        reports.append(DeviceReport("key", "", False, error="no security.key_file and allow_unsigned is false"))
    if rc.file.station is not None:  # a station-run robot verifies the station with a key of its own
        from qbot_runtime.comm.mavlink_codec import load_key
        from qbot_runtime.runtime.robot_runtime import station_key_for

        path = rc.resolve(rc.file.station.key_file)
        try:
            team = load_key(rc.resolve(key_file)) if key_file else None
        except QbotError:
            team = None
        try:
            station_key_for(rc, team)
            reports.append(DeviceReport("station key", str(path), True, {"bytes": 32, "station_id": rc.file.station.system_id}))
        except QbotError as exc:
            reports.append(DeviceReport("station key", str(path), False, error=str(exc)))
    return reports


def _heard(radio_report: DeviceReport, listening) -> DeviceReport:
    """The radio's report with what the listening thread heard; closes the radio."""
    dev, _index, thread, result, done = listening
    done.set()
    thread.join()
    errors = [radio_report.error] if radio_report.error else []
    info = dict(radio_report.info)
    outcome = result[0] if result else None
    if isinstance(outcome, ListenReport):
        info["listen"] = outcome.as_dict()
        errors += outcome.problems
    elif outcome is not None:
        errors.append(f"listening failed: {outcome}")
    problem = _release("radio", dev)
    if problem:
        errors.append(problem)
    return DeviceReport(radio_report.kind, radio_report.url, radio_report.ok and not errors, info,
                        "; ".join(errors))


def _listen_lines(doc: dict) -> list[str]:
    """The listen step for the terminal: one line per sender, then the drops."""
    heard = doc.get("heard", [])
    if not heard:
        lines = [f"heard no robot in {doc.get('seconds', 0):.1f} s"]
    else:
        lines = [f"heard in {doc.get('seconds', 0):.1f} s:"]
        for h in heard:
            off = h.get("clock_offset_ms")
            clock = f", clock {off[0]:+.1f}..{off[1]:+.1f} ms" if off else ""
            who = f"the station ({h['robot_id']})" if h["robot_id"] == doc.get("station_id") else f"robot {h['robot_id']}"
            version = f", qbot-runtime {h['version']}" if h.get("version") else ""
            lines.append(f"  {who} from {h['source'] or '?'}: {h['frames']} frames, "
                         f"{h['accepted']} accepted{clock}{version}")
    dropped = doc.get("dropped") or {}
    if dropped:
        lines.append("dropped: " + ", ".join(f"{k} {v}" for k, v in sorted(dropped.items())))
    return lines


def format_reports(rc: RobotConfig, reports: list[DeviceReport]) -> str:
    lines = [f"preflight of robot {rc.robot_id} ({rc.path.name}):"]
    for r in reports:
        status = "ok  " if r.ok else "FAIL"
        detail = ", ".join(f"{k}={v}" for k, v in r.info.items() if k != "listen")
        lines.append(f"  [{status}] {r.kind:<6} {r.url}")
        if detail:
            lines.append(f"           {detail}")
        listen_doc = r.info.get("listen")
        if listen_doc is not None:
            lines.extend(f"           {line}" for line in _listen_lines(listen_doc))
        if r.error:
            lines.append(f"           {r.error}")
    bad = [r.kind for r in reports if not r.ok]
    lines.append("all devices answered" if not bad else f"missing or failing: {', '.join(bad)}")
    return "\n".join(lines)


def format_host(reports: list[DeviceReport]) -> str:
    """The computer's checks (:mod:`qbot_runtime.tools.host_checks`) as lines."""
    lines = ["this computer:"]
    for r in reports:
        status = "ok  " if r.ok else "FAIL"
        detail = ", ".join(f"{k}={v:.1f}" if isinstance(v, float) else f"{k}={v}" for k, v in r.info.items())
        lines.append(f"  [{status}] {r.kind:<6} {r.url}" + (f"  ({detail})" if detail else ""))
        if r.error:
            lines.append(f"           {r.error}")
    bad = [r.kind for r in reports if not r.ok]
    lines.append("the computer is ready" if not bad else f"the computer is not ready: {', '.join(dict.fromkeys(bad))}")
    return "\n".join(lines)
