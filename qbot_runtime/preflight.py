"""``qbot preflight``: open every device a robot config names, report what answered, close.

The check a user runs on each robot before a trial. For each device (radio, mocap, signal
sensor, motor base) it opens the driver by URL, asks it for ``info()`` (radio firmware,
address and maximum payload; NatNet server version and whether the robot's rigid body is
tracked; base mode and battery; sensor sample rate), waits briefly for live data where the
device streams it, and closes it again. The signing key file is checked too. Nothing moves:
the base is only opened, asked and stopped.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from .device_url import open_device
from .errors import QbotError
from .robot_config import RobotConfig

KINDS = ("radio", "mocap", "sensor", "base")


@dataclass
class DeviceReport:
    kind: str
    url: str
    ok: bool
    info: dict = field(default_factory=dict)
    error: str = ""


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


def run_preflight(rc: RobotConfig, wait_s: float = 2.0) -> list[DeviceReport]:
    reports = []
    context = {"radio": {}, "mocap": {}, "sensor": {}, "base": {"robot_model": rc.scenario.robot_model}}
    for kind in KINDS:
        url = getattr(rc.devices, kind)
        try:
            dev = open_device(kind, url, **context[kind])
        except QbotError as exc:
            reports.append(DeviceReport(kind, url, False, error=str(exc)))
            continue
        try:
            live = _probe(kind, dev, rc, wait_s)
            if kind in ("sensor", "base"):
                time.sleep(min(wait_s, 0.3))  # let the driver measure its rates
            info = dict(dev.info()) if hasattr(dev, "info") else {}
            info.update(live)
            ok = True
            problem = ""
            if kind in ("mocap", "sensor") and not live:
                ok, problem = False, f"no data within {wait_s:g} s"
            if kind == "mocap" and live and not live.get("tracking_valid", False):
                ok, problem = False, "the rigid body is not tracked (tracking-valid flag off)"
            reports.append(DeviceReport(kind, url, ok, info, problem))
        except QbotError as exc:
            reports.append(DeviceReport(kind, url, False, error=str(exc)))
        finally:
            problem = _release(kind, dev)
        if problem:  # the device could not be stopped or closed: the check fails, the rest go on
            last = reports[-1]
            error = "; ".join(e for e in (last.error, problem) if e)
            reports[-1] = DeviceReport(kind, url, False, last.info, error)
    key_file = rc.file.security.key_file
    if key_file:
        from .mavlink_codec import load_key

        path = rc.resolve(key_file)
        try:
            load_key(path)
            reports.append(DeviceReport("key", str(path), True, {"bytes": 32}))
        except QbotError as exc:
            reports.append(DeviceReport("key", str(path), False, error=str(exc)))
    elif not rc.file.security.allow_unsigned:
        reports.append(DeviceReport("key", "", False, error="no security.key_file and allow_unsigned is false"))
    return reports


def format_reports(rc: RobotConfig, reports: list[DeviceReport]) -> str:
    lines = [f"preflight of robot {rc.robot_id} ({rc.path.name}):"]
    for r in reports:
        status = "ok  " if r.ok else "FAIL"
        detail = ", ".join(f"{k}={v}" for k, v in r.info.items())
        lines.append(f"  [{status}] {r.kind:<6} {r.url}")
        if detail:
            lines.append(f"           {detail}")
        if r.error:
            lines.append(f"           {r.error}")
    bad = [r.kind for r in reports if not r.ok]
    lines.append("all devices answered" if not bad else f"missing or failing: {', '.join(bad)}")
    return "\n".join(lines)
