"""qbot log rotate: old trial logs moved off by one rule, never deleted silently."""

import os

import pytest

from qbot_runtime.errors import ConfigError
from qbot_runtime.logs.rotate import rotate, trial_logs
from qbot_runtime.tools.cli import main
from qbot_runtime.tools.host_checks import disk_report

NOW = 2_000_000_000.0


def _logs(folder, n, size=1000, now=NOW):
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k in range(n):  # robot3-<k>.mcap ended k hours after the first
        p = folder / f"robot3-2026-12-{k + 1:02d}.mcap"
        p.write_bytes(b"\x89MCAP0\r\n" + b"\0" * size)
        os.utime(p, (now - 3600.0 * (n - k), now - 3600.0 * (n - k)))
        paths.append(p)
    (folder / "robot3-now.mcap.part").write_bytes(b"")  # being written: never a trial log
    (folder / "notes.txt").write_text("not a log")
    return paths


def test_the_oldest_beyond_keep_are_moved_and_each_is_named(tmp_path):
    logs = _logs(tmp_path / "logs", 5)
    assert trial_logs(tmp_path / "logs") == logs  # oldest first, .mcap files only
    res = rotate(tmp_path / "logs", keep=2, to=tmp_path / "archive", now=NOW)
    assert [src for src, _ in res.moved] == logs[:3] and res.kept == logs[3:]
    assert sorted(p.name for p in (tmp_path / "archive").iterdir()) == [p.name for p in logs[:3]]
    assert all(not p.exists() for p in logs[:3]) and all(p.exists() for p in logs[3:])
    text = res.describe()
    assert all(f"moved {p}" in text for p in logs[:3]) and "kept the 2 newest logs" in text
    assert (tmp_path / "logs" / "notes.txt").exists() and (tmp_path / "logs" / "robot3-now.mcap.part").exists()
    # again: nothing more to do; a name already in the archive is left, and said
    assert rotate(tmp_path / "logs", keep=2, to=tmp_path / "archive", now=NOW).moved == []
    again = _logs(tmp_path / "logs", 1)[0]
    os.utime(again, (NOW - 1e5, NOW - 1e5))  # older than the two kept
    (tmp_path / "archive" / again.name).write_bytes(b"other")
    res = rotate(tmp_path / "logs", keep=2, to=tmp_path / "archive", now=NOW)
    assert res.moved == [] and res.skipped and "exists" in res.skipped[0][1] and again.exists()


def test_delete_only_when_asked_and_never_a_log_being_written(tmp_path):
    logs = _logs(tmp_path / "logs", 3)
    os.utime(logs[0], (NOW - 10.0, NOW - 10.0))  # the oldest by name, but written 10 s ago: it is the newest now
    size = logs[1].stat().st_size
    res = rotate(tmp_path / "logs", keep=0, delete=True, now=NOW, busy_s=60.0)
    assert res.deleted == [logs[1], logs[2]] and res.skipped == [(logs[0], "written to in the last 60 s")]
    assert not logs[1].exists() and not logs[2].exists() and logs[0].exists()
    text = res.describe()
    assert f"deleted {logs[1]}" in text and f"deleted {logs[2]}" in text and f"left {logs[0]}" in text
    assert res.freed_bytes == 2 * size
    with pytest.raises(ConfigError, match="either --to DIR"):
        rotate(tmp_path / "logs", keep=1)
    with pytest.raises(ConfigError, match="either --to DIR"):
        rotate(tmp_path / "logs", keep=1, to=tmp_path / "a", delete=True)
    with pytest.raises(ConfigError, match=">= 0"):
        rotate(tmp_path / "logs", keep=-1, delete=True)
    with pytest.raises(ConfigError, match="log folder itself"):
        rotate(tmp_path / "logs", keep=0, to=tmp_path / "logs")


def test_the_command_and_preflights_disk_check_name_the_logs(tmp_path, capsys):
    import time

    _logs(tmp_path / "logs", 4, now=time.time())  # the command works on the clock of now
    report = disk_report(tmp_path / "logs", 20.0, 1000.0)
    assert report.ok and report.info["logs"] == 4 and report.info["logs_mb"] > 0
    full = disk_report(tmp_path / "logs", 1e12, 1000.0)  # a trial no disk holds: the logs are named
    assert not full.ok and "qbot log rotate" in full.error and "4 logs here" in full.error
    assert main(["log", "rotate", str(tmp_path / "logs"), "--keep", "1", "--to", str(tmp_path / "old")]) == 0
    out = capsys.readouterr().out
    assert sum(line.startswith("moved ") for line in out.splitlines()) == 3 and len(trial_logs(tmp_path / "logs")) == 1
    assert main(["log", "rotate", str(tmp_path / "logs"), "--keep", "1"]) == 2
