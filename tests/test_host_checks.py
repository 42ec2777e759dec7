"""qbot preflight's checks of the robot's computer: device permissions, clock, disk."""

import sys

import pytest

from qbot_runtime.tools.host_checks import (LOG_BYTES_PER_TICK, access_reports, access_verdict, clock_report,
                                            clock_verdict, disk_report, disk_verdict, read_clock)


def test_access_says_what_is_wrong_with_a_device_file():
    assert access_verdict("/dev/qbot-radio", True, True, "dialout", True) == (True, "")
    ok, why = access_verdict("/dev/qbot-radio", False, False, None, False)
    assert not ok and "udev rules" in why and "docs/udev.md" in why
    ok, why = access_verdict("/dev/ttyUSB0", False, False, None, False)
    assert not ok and "qbot devices" in why
    ok, why = access_verdict("/dev/ttyUSB0", True, False, "dialout", False)
    assert not ok and "usermod -aG dialout" in why
    ok, why = access_verdict("/dev/ttyUSB0", True, False, "dialout", True)
    assert not ok and "check its mode" in why


def test_access_reports_look_at_the_device_files_the_urls_name(tmp_path):
    dev = tmp_path / "radio"
    dev.write_bytes(b"")
    link = tmp_path / "qbot-base"
    link.symlink_to(dev)
    reports = access_reports({"radio": f"xbee://{dev}?baud=115200", "mocap": "natnet://127.0.0.1?rigid_body=qbot1",
                              "base": f"kobuki://{link}", "sensor": f"serial-sensor://{tmp_path}/qbot-sensor"})
    by_kind = {r.info["device"]: r for r in reports}
    assert set(by_kind) == {"radio", "base", "sensor"}  # the NatNet URL names no file
    assert by_kind["radio"].ok and by_kind["base"].ok and by_kind["base"].info["resolves_to"] == str(dev)
    assert not by_kind["sensor"].ok and "does not exist" in by_kind["sensor"].error


def test_the_clock_is_judged_as_the_kernel_sees_it():
    ok, info, why = clock_verdict(0, 0x2001, 1200, 50000)  # TIME_OK, PLL on, synchronised
    assert ok and why == "" and info == {"synchronised": True, "est_error_ms": 1.2, "max_error_ms": 50.0}
    ok, info, why = clock_verdict(5, 0x0040, 16000000, 16000000)  # TIME_ERROR, STA_UNSYNC: no daemon
    assert not ok and info["synchronised"] is False and "chrony" in why
    assert clock_verdict(0, 0x0040, 0, 0)[0] is False  # unsynchronised flag alone
    assert clock_verdict(1, 0x2001, 0, 0)[0] is True  # TIME_INS (a leap second due) is synchronised


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="adjtimex is Linux's")
def test_the_clock_report_is_this_kernels_verdict():
    got = read_clock()
    assert got is not None and len(got) == 4
    report = clock_report()
    assert report.ok == clock_verdict(*got)[0]
    assert isinstance(report.info["synchronised"], bool)


def test_the_disk_must_hold_the_trials_log_twice(tmp_path):
    need = 20.0 * 1000.0 * LOG_BYTES_PER_TICK  # case 1's 20 s at 1 kHz: 2.66 MB
    assert disk_verdict(int(2 * need), 20.0, 1000.0)[0]
    ok, info, why = disk_verdict(int(1.5 * need), 20.0, 1000.0)
    assert not ok and info["trial_log_mb"] == pytest.approx(need / 1e6) and "MB free" in why
    report = disk_report(tmp_path / "not" / "yet", 20.0, 1000.0)  # the nearest existing parent's disk
    assert report.ok and report.info["free_mb"] > 0
    assert not disk_report(tmp_path, 1e12, 1000.0).ok
