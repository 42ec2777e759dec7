"""Devices by URL: parsing, one clear error for an unknown scheme, schemes added by installed packages."""

import subprocess
import sys

import pytest

from qbot_runtime.device_url import SCHEMES, driver_class, open_device, parse_url
from qbot_runtime.errors import ConfigError, DeviceInitError


def test_parse_serial_and_network_urls():
    u = parse_url("xbee:///dev/ttyUSB0?baud=115200&mode=api2")
    assert (u.scheme, u.host, u.port, u.path) == ("xbee", "", None, "/dev/ttyUSB0")
    assert u.option("baud", kind=int) == 115200 and u.option("mode") == "api2"
    assert u.option("missing", 7) == 7
    n = parse_url("natnet://192.168.1.10?rigid_body=qbot1&up=y")
    assert (n.host, n.options["rigid_body"]) == ("192.168.1.10", "qbot1")
    udp = parse_url("udp://239.255.42.100:15500?ttl=0")
    assert (udp.host, udp.port) == ("239.255.42.100", 15500)
    with pytest.raises(DeviceInitError, match="option baud='fast' is not a valid int"):
        parse_url("xbee:///dev/x?baud=fast").option("baud", kind=int)


def test_unknown_scheme_and_kind_are_one_clear_error():
    with pytest.raises(ConfigError, match=r"unknown radio URL scheme 'carrier-pigeon' \(known: udp, xbee\)"):
        open_device("radio", "carrier-pigeon:///coop")
    with pytest.raises(ConfigError, match="unknown device kind"):
        driver_class("teleporter", "xbee")
    with pytest.raises(ConfigError, match="not a device URL"):
        open_device("radio", "/dev/ttyUSB0")
    assert set(SCHEMES) == {"radio", "mocap", "sensor", "base"}


def _fake_distribution(site, entry_points: str):
    """An installed package on its own sys.path entry: a driver module and the dist-info that
    declares ``entry_points`` in the group ``qbot_runtime.devices``."""
    site.mkdir()
    (site / "qbot_fake_driver.py").write_text(
        "class PigeonRadio:\n"
        "    @classmethod\n"
        "    def from_url(cls, url, **context):\n"
        "        return ('pigeon', url.path, context)\n")
    info = site / "qbot_fake_driver-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: qbot-fake-driver\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[qbot_runtime.devices]\n" + entry_points)


def test_an_installed_entry_point_adds_a_scheme_and_never_replaces_a_built_in(tmp_path, monkeypatch):
    _fake_distribution(tmp_path / "site", "radio.pigeon = qbot_fake_driver:PigeonRadio\n"
                                          "radio.udp = qbot_fake_driver:PigeonRadio\n")
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    assert open_device("radio", "pigeon:///coop", clock=7) == ("pigeon", "/coop", {"clock": 7})
    from drivers.udp_radio import UdpRadio

    assert driver_class("radio", "udp") is UdpRadio  # SCHEMES first: the built-in driver
    with pytest.raises(ConfigError, match=r"unknown radio URL scheme 'owl' \(known: pigeon, udp, xbee\)"):
        driver_class("radio", "owl")
    with pytest.raises(ConfigError, match=r"unknown base URL scheme 'pigeon' \(known: create, kobuki\)"):
        driver_class("base", "pigeon")  # the entry point is a radio's


def test_a_built_in_scheme_is_resolved_without_reading_the_installed_packages():
    code = ("import sys; from qbot_runtime.device_url import driver_class;"
            "print(driver_class('radio', 'udp').__name__, driver_class('radio', 'xbee').__name__,"
            " 'importlib.metadata' in sys.modules)")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["UdpRadio", "XBeeRadio", "False"]
