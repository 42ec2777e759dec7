"""Old trial logs off a robot's disk by one rule, never deleted silently: ``qbot log rotate``.

``qbot run`` never deletes a log. A robot's log folder (``out/logs`` of the service's folder)
grows by one MCAP file a trial (about 133 kB a second at 1 kHz); ``qbot preflight`` fails when
its disk cannot hold the next trial twice over. The rule that keeps it in bounds:

    keep the ``keep`` newest logs (by modification time: when the trial ended) where they
    are; move every older one into ``to`` (an archive folder, a USB stick,
    a share the station collects from), keeping its name; delete only with ``delete``, and
    then say each file deleted.

Nothing happens without the command, and the command prints every file it moves or
deletes. A log being written (modified in the last ``busy_s`` seconds: the trial log's writer
flushes twice a second) is never touched; a name already taken in ``to`` is not overwritten.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from qbot_runtime.errors import ConfigError


@dataclass
class RotateResult:
    kept: list[Path] = field(default_factory=list)
    moved: list[tuple[Path, Path]] = field(default_factory=list)
    deleted: list[Path] = field(default_factory=list)
    skipped: list[tuple[Path, str]] = field(default_factory=list)
    freed_bytes: int = 0

    def describe(self) -> str:
        lines = [f"moved {src} -> {dst}" for src, dst in self.moved]
        lines += [f"deleted {p}" for p in self.deleted]
        lines += [f"left {p}: {why}" for p, why in self.skipped]
        lines.append(f"kept the {len(self.kept)} newest logs; moved {len(self.moved)}, deleted {len(self.deleted)}"
                     + (f", {self.freed_bytes / 1e6:.1f} MB freed on this disk" if self.freed_bytes else ""))
        return "\n".join(lines)


def trial_logs(folder: str | Path) -> list[Path]:
    """The finished MCAP logs in ``folder`` (not its subfolders), oldest first."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    logs = [p for p in folder.iterdir() if p.is_file() and p.suffix == ".mcap"]
    return sorted(logs, key=lambda p: (p.stat().st_mtime, p.name))


def rotate(folder: str | Path, keep: int, to: str | Path | None = None, delete: bool = False,
           busy_s: float = 60.0, now: float | None = None) -> RotateResult:
    """Apply the rule of the module docstring to ``folder``."""
    if isinstance(keep, bool) or not isinstance(keep, int) or keep < 0:
        raise ConfigError(f"must be an integer >= 0, got {keep!r}", source="--keep")
    if (to is None) == (not delete):
        raise ConfigError("give either --to DIR (move the old logs there) or --delete", source="qbot log rotate")
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError("is not a folder", source=str(folder))
    now = time.time() if now is None else now
    logs = trial_logs(folder)
    res = RotateResult()
    old = logs[:max(0, len(logs) - keep)]
    res.kept = logs[len(old):]
    dest = None
    if to is not None:
        dest = Path(to)
        try:
            dest.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cannot create the archive folder ({exc.strerror})", source=str(dest)) from None
        if dest.resolve() == folder.resolve():
            raise ConfigError("is the log folder itself", source=str(dest))
    same_disk = dest is not None and os.stat(dest).st_dev == os.stat(folder).st_dev
    for p in old:
        st = p.stat()
        if now - st.st_mtime < busy_s:
            res.skipped.append((p, f"written to in the last {busy_s:g} s"))
            continue
        if dest is not None:
            target = dest / p.name
            if target.exists():
                res.skipped.append((p, f"{target} exists"))
                continue
            try:
                shutil.move(str(p), str(target))
            except OSError as exc:
                res.skipped.append((p, f"cannot move it ({exc.strerror})"))
                continue
            res.moved.append((p, target))
            if not same_disk:
                res.freed_bytes += st.st_size
        else:
            try:
                p.unlink()
            except OSError as exc:
                res.skipped.append((p, f"cannot delete it ({exc.strerror})"))
                continue
            res.deleted.append(p)
            res.freed_bytes += st.st_size
    return res
