"""The robot computer's own checks of ``qbot preflight``: device permissions, clock, disk.

``qbot preflight`` opens every device; these say why one could not be opened and what else
a trial needs of the computer:

``access``  every device file a URL names exists (a udev name that is missing: the rules are
            not installed, or the device is unplugged) and this user may read and write it;
            if not, the file's group and whether the user is in it (``dialout``: the fix is
            ``usermod -aG dialout USER`` and a new login).
``clock``   the kernel's own view of its clock (``adjtimex``, what chrony, ntpd, PTP daemons and
            systemd-timesyncd set): TIME_ERROR or STA_UNSYNC means no daemon has synchronised
            it, and the robots' logs and signed packets (``security.max_age``) then drift apart;
            the estimated and maximum error as the daemon left them.
``disk``    the log folder's file system holds the trial: its duration at the control rate
            times ``LOG_BYTES_PER_TICK`` (the trial log's measured size, about 133 kB/s at 1 kHz),
            twice over.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import shutil
import sys
from pathlib import Path
from urllib.parse import urlparse

from qbot_runtime.tools.preflight import DeviceReport

#: bytes of trial log per control tick (the MCAP log of one robot at 1 kHz: about 133 kB/s)
LOG_BYTES_PER_TICK = 133
#: the free space a trial's log must fit into, as a multiple of its expected size
DISK_MARGIN = 2.0
#: the URL schemes whose path is a device file
FILE_SCHEMES = {"xbee", "serial-sensor", "kobuki", "create"}

_TIME_ERROR = 5  # adjtimex's return: the clock is not synchronised
_STA_UNSYNC = 0x0040


# -- access -----------------------------------------------------------------------------------
def access_verdict(path: str, exists: bool, can_rw: bool, group: str | None, in_group: bool) -> tuple[bool, str]:
    """(ok, the reason when not) for a device file."""
    if not exists:
        hint = (" (a stable name: are the udev rules installed and the device plugged in? docs/udev.md)"
                if Path(path).name.startswith("qbot-") else " (unplugged, or another name: qbot devices)")
        return False, f"{path} does not exist{hint}"
    if can_rw:
        return True, ""
    if group is None:
        return False, f"this user may not read and write {path}"
    if in_group:
        return False, f"this user may not read and write {path} although it is in its group {group}: check its mode"
    return False, (f"this user may not read and write {path}: its group is {group}, which this user is not in "
                   f"(sudo usermod -aG {group} $USER, then log in again)")


def access_reports(urls: dict[str, str]) -> list[DeviceReport]:
    """One ``access`` report per device URL (kind -> URL) whose path is a device file."""
    import grp

    out = []
    for kind, url in urls.items():
        parsed = urlparse(url)
        if parsed.scheme not in FILE_SCHEMES or not parsed.path:
            continue
        path = parsed.path
        exists = os.path.exists(path)
        group, in_group = None, False
        if exists:
            st = os.stat(path)
            try:
                group = grp.getgrgid(st.st_gid).gr_name
            except KeyError:
                group = str(st.st_gid)
            in_group = st.st_gid in os.getgroups() or st.st_gid == os.getgid()
        can_rw = exists and os.access(path, os.R_OK | os.W_OK)
        ok, why = access_verdict(path, exists, can_rw, group, in_group)
        info = {"device": kind, "resolves_to": os.path.realpath(path)} if exists else {"device": kind}
        if group is not None:
            info["group"] = group
        out.append(DeviceReport("access", path, ok, info, why))
    return out


# -- clock ------------------------------------------------------------------------------------
def clock_verdict(state: int, status: int, est_error_us: int, max_error_us: int) -> tuple[bool, dict, str]:
    """(ok, info, the reason when not) from adjtimex's return value and timex fields."""
    synced = state != _TIME_ERROR and not status & _STA_UNSYNC
    info = {"synchronised": synced, "est_error_ms": est_error_us / 1000.0, "max_error_ms": max_error_us / 1000.0}
    if synced:
        return True, info, ""
    return False, info, ("the system clock is not synchronised (the kernel's adjtimex: no NTP or PTP daemon has "
                         "set it): start chrony or systemd-timesyncd against the lab's server, as every robot and "
                         "the station must be")


class _Timeval(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_usec", ctypes.c_long)]


class _Timex(ctypes.Structure):  # struct timex of <sys/timex.h> (Linux)
    _fields_ = [("modes", ctypes.c_uint), ("offset", ctypes.c_long), ("freq", ctypes.c_long),
                ("maxerror", ctypes.c_long), ("esterror", ctypes.c_long), ("status", ctypes.c_int),
                ("constant", ctypes.c_long), ("precision", ctypes.c_long), ("tolerance", ctypes.c_long),
                ("time", _Timeval), ("tick", ctypes.c_long), ("ppsfreq", ctypes.c_long), ("jitter", ctypes.c_long),
                ("shift", ctypes.c_int), ("stabil", ctypes.c_long), ("jitcnt", ctypes.c_long),
                ("calcnt", ctypes.c_long), ("errcnt", ctypes.c_long), ("stbcnt", ctypes.c_long),
                ("tai", ctypes.c_int), ("_reserved", ctypes.c_int * 11)]


def read_clock() -> tuple[int, int, int, int] | None:
    """adjtimex's (state, status, esterror, maxerror) with no change made (modes 0), or None
    where there is no adjtimex (not Linux)."""
    if not sys.platform.startswith("linux"):
        return None
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    tx = _Timex()  # modes = 0: read only
    state = libc.adjtimex(ctypes.byref(tx))
    if state < 0:
        return None
    return state, tx.status, tx.esterror, tx.maxerror


def clock_report() -> DeviceReport:
    got = read_clock()
    if got is None:
        return DeviceReport("clock", "system", True, {"synchronised": "unknown (no adjtimex here)"})
    ok, info, why = clock_verdict(*got)
    return DeviceReport("clock", "system", ok, info, why)


# -- disk -------------------------------------------------------------------------------------
def disk_verdict(free_bytes: int, duration_s: float, rate_hz: float) -> tuple[bool, dict, str]:
    need = duration_s * rate_hz * LOG_BYTES_PER_TICK
    info = {"free_mb": free_bytes / 1e6, "trial_log_mb": need / 1e6, "margin": DISK_MARGIN}
    if free_bytes >= need * DISK_MARGIN:
        return True, info, ""
    return False, info, (f"{free_bytes / 1e6:.1f} MB free, the trial's log needs about {need / 1e6:.1f} MB "
                         f"({duration_s:g} s at {rate_hz:g} Hz), {DISK_MARGIN:g}x that to be safe: free some "
                         "space (old logs: move them off the robot) or log elsewhere")


def disk_report(log_dir: str | Path, duration_s: float, rate_hz: float) -> DeviceReport:
    """Room for a trial's log under ``log_dir`` (or its nearest existing parent)."""
    p = Path(log_dir).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        free = shutil.disk_usage(p).free
    except OSError as exc:
        return DeviceReport("disk", str(log_dir), False, error=f"cannot read the free space ({exc.strerror})")
    ok, info, why = disk_verdict(free, duration_s, rate_hz)
    from qbot_runtime.logs.rotate import trial_logs

    logs = trial_logs(log_dir)
    info["logs"] = len(logs)
    info["logs_mb"] = sum(f.stat().st_size for f in logs) / 1e6
    if not ok and logs:
        why += f"; {len(logs)} logs here ({info['logs_mb']:.1f} MB): qbot log rotate {log_dir} --keep N --to DIR"
    return DeviceReport("disk", str(log_dir), ok, info, why)


def host_reports(urls: dict[str, str], log_dir: str | Path, duration_s: float, rate_hz: float) -> list[DeviceReport]:
    """The access reports, then clock and disk."""
    return [*access_reports(urls), clock_report(), disk_report(log_dir, duration_s, rate_hz)]
