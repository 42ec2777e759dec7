"""``qbot service``: run a robot's ``qbot run`` as a systemd service that starts at boot.

``qbot service install ROBOT_FILE [--user] [--dir DIR] [--cpus LIST]`` writes one unit,
``qbot-robot<ID>.service``, that:

- starts at boot (``multi-user.target``; a ``--user`` unit: at the user's login, or at boot
  with ``loginctl enable-linger``), after the network and the clock's synchronisation
  (``time-sync.target``), and runs ``qbot run ROBOT_FILE --realtime --cpus LIST`` in ``DIR``
  (default: the robot file's folder), so every trial log lands in ``DIR/out/logs``;
- waits there for the station: the robot file must have a ``station`` section (a robot that
  started at boot and drove off by itself is what this refuses to install);
- restarts after a crash (``Restart=on-failure``), 5 s later, and with systemd 254 or newer
  backs off up to a minute between tries (``RestartSteps``, ``RestartMaxDelaySec``);
- stops with SIGINT, as Ctrl-C stops ``qbot run`` (the wheels brought to zero, the log
  closed), and only then the rest of its processes (the base guard) (``KillMode=mixed``);
- asks for real-time priority by capability, not by running as root: a system unit runs as
  the installing user with ``AmbientCapabilities=CAP_SYS_NICE`` (what SCHED_FIFO needs) and
  ``LimitRTPRIO``; the user is added to ``dialout`` for the serial devices
  (``SupplementaryGroups``). A ``--user`` unit cannot hold a capability: it gets real-time
  priority only where the system's limits allow it (``/etc/security/limits.d``), which
  ``qbot run --realtime`` says when it is refused.

``qbot service status|logs|uninstall ROBOT_FILE [--user]`` call ``systemctl`` and
``journalctl`` for that unit.

The guard of the motor base is a child process of ``qbot run`` (it stops the wheels when its
parent dies), so it needs no unit of its own; it lives in the same control group.
"""

from __future__ import annotations

import getpass
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from qbot_runtime.errors import ConfigError

#: restart delay after a crash, s; with systemd >= 254 the delay grows up to RESTART_MAX_S
RESTART_S = 5
RESTART_MAX_S = 60
RTPRIO = 90


def unit_name(robot_id: int) -> str:
    return f"qbot-robot{robot_id}.service"


def systemd_version() -> int | None:
    """systemd's major version from ``systemctl --version``, None if there is none."""
    exe = shutil.which("systemctl")
    if exe is None:
        return None
    try:
        out = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    m = re.match(r"systemd (\d+)", out)
    return int(m.group(1)) if m else None


def _quote(arg: str) -> str:
    """An ExecStart= argument: systemd splits on spaces and unquotes like a shell; % is its
    specifier character."""
    return shlex.quote(str(arg)).replace("%", "%%")


def render_unit(robot_file: Path, robot_id: int, user_mode: bool, workdir: Path, cpus: str = "1",
                python: str | None = None, user: str | None = None, systemd: int | None = None) -> str:
    """The unit file's text (see the module docstring)."""
    python = python or sys.executable
    cmd = [python, "-m", "qbot_runtime", "run", str(robot_file), "--robot", str(robot_id), "--realtime", "--quiet"]
    if cpus:
        cmd += ["--cpus", cpus]
    lines = ["[Unit]",
             f"Description=qbot-runtime robot {robot_id} ({robot_file.name}): waits for the station's start",
             "Wants=network-online.target time-sync.target",
             "After=network-online.target time-sync.target",
             "StartLimitIntervalSec=0",  # never give up restarting: the delay does the pacing
             "",
             "[Service]",
             "Type=exec"]
    if not user_mode:
        lines += [f"User={user or getpass.getuser()}", "SupplementaryGroups=dialout",
                  "AmbientCapabilities=CAP_SYS_NICE", "CapabilityBoundingSet=CAP_SYS_NICE"]
    lines += [f"WorkingDirectory={str(workdir).replace('%', '%%')}",  # a path, taken whole: no quoting
              "ExecStart=" + " ".join(_quote(a) for a in cmd),
              "Environment=PYTHONUNBUFFERED=1",
              f"LimitRTPRIO={RTPRIO}",
              "Restart=on-failure",
              f"RestartSec={RESTART_S}"]
    if systemd is not None and systemd >= 254:
        lines += ["RestartSteps=5", f"RestartMaxDelaySec={RESTART_MAX_S}"]
    lines += ["KillSignal=SIGINT",  # as Ctrl-C: qbot run brings the wheels to zero and closes its log
              "KillMode=mixed",  # SIGINT to qbot run first, then the rest of the group (the base guard)
              "TimeoutStopSec=10",
              "",
              "[Install]",
              f"WantedBy={'default.target' if user_mode else 'multi-user.target'}",
              ""]
    return "\n".join(lines)


def unit_dir(user_mode: bool) -> Path:
    if user_mode:
        base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
        return Path(base) / "systemd" / "user"
    return Path("/etc/systemd/system")


def install(robot_file: str | Path, user_mode: bool = False, workdir: str | Path | None = None, cpus: str = "1",
            dest: str | Path | None = None, enable: bool = True) -> Path:
    """Write the unit (into ``dest`` if given, else systemd's folder) and, unless ``dest`` is
    given or ``enable`` is False, reload systemd and enable the unit. Returns the unit's path.

    Raises ConfigError for a robot file that does not load or has no ``station`` section, a
    work folder that does not exist, or a unit folder that cannot be written."""
    from qbot_runtime.config.robot_file import load_robot_config

    path = Path(robot_file).resolve()
    rc = load_robot_config(path)
    if rc.file.station is None:
        raise ConfigError("has no station section: a robot started at boot must wait for the station's start "
                          "(README, 'The station')", source=str(path))
    work = Path(workdir).resolve() if workdir is not None else path.parent
    if not work.is_dir():
        raise ConfigError("is not a folder", source=str(work))
    text = render_unit(path, rc.robot_id, user_mode, work, cpus, systemd=systemd_version())
    folder = Path(dest) if dest is not None else unit_dir(user_mode)
    out = folder / unit_name(rc.robot_id)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
    except OSError as exc:
        raise ConfigError(f"cannot write the unit ({exc.strerror}; a system unit needs sudo, or use --user)",
                          source=str(out)) from None
    if dest is None and enable:
        _systemctl(user_mode, "daemon-reload")
        _systemctl(user_mode, "enable", unit_name(rc.robot_id))
    return out


def _systemctl(user_mode: bool, *args: str) -> subprocess.CompletedProcess:
    exe = shutil.which("systemctl")
    if exe is None:
        raise ConfigError("systemctl is not installed: this computer does not run systemd", source="qbot service")
    cmd = [exe, *(["--user"] if user_mode else []), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode not in (0, 3):  # 3: status of a unit that is not running
        tail = (proc.stderr.strip().splitlines() or [f"exit {proc.returncode}"])[-1]
        raise ConfigError(f"{' '.join(cmd[1:])}: {tail}", source="qbot service")
    return proc


def robot_unit(robot_file: str | Path) -> str:
    from qbot_runtime.config.robot_file import load_robot_config

    return unit_name(load_robot_config(Path(robot_file)).robot_id)


def status(robot_file, user_mode: bool = False) -> str:
    return _systemctl(user_mode, "status", "--no-pager", robot_unit(robot_file)).stdout


def logs(robot_file, user_mode: bool = False, lines: int = 200) -> str:
    exe = shutil.which("journalctl")
    if exe is None:
        raise ConfigError("journalctl is not installed: this computer does not run systemd", source="qbot service")
    cmd = [exe, *(["--user"] if user_mode else []), "-u", robot_unit(robot_file), "-n", str(lines), "--no-pager"]
    return subprocess.run(cmd, capture_output=True, text=True).stdout


def uninstall(robot_file, user_mode: bool = False) -> Path:
    name = robot_unit(robot_file)
    _systemctl(user_mode, "disable", "--now", name)
    path = unit_dir(user_mode) / name
    try:
        path.unlink()
    except FileNotFoundError:
        pass
    except OSError as exc:
        raise ConfigError(f"cannot remove the unit ({exc.strerror})", source=str(path)) from None
    _systemctl(user_mode, "daemon-reload")
    return path
