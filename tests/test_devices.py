"""qbot devices: what the serial ports look like, the roles, the udev rules."""

import json
import re

import pytest
from serial.tools.list_ports_common import ListPortInfo

from qbot_runtime.tools.cli import main
from qbot_runtime.tools.devices import assign, classify, list_devices, robot_file_lines, udev_rules


def _port(device, vid=None, pid=None, serial=None, manufacturer=None, product=None, location=None):
    p = ListPortInfo(device, skip_link_detection=True)  # pyserial's own record of a port
    p.vid, p.pid, p.serial_number, p.manufacturer, p.product, p.location = vid, pid, serial, manufacturer, product, location
    if vid is not None:
        p.description = product or "USB serial"
    return p


KOBUKI = _port("/dev/ttyUSB1", 0x0403, 0x6001, "kobuki_A601D8G2", "FTDI", "iClebo Kobuki", "1-1.2:1.0")
XBEE = _port("/dev/ttyUSB0", 0x0403, 0x6015, "DN02ABCD", "Digi", "XBee USB Adapter", "1-1.3:1.0")
ARDUINO = _port("/dev/ttyACM0", 0x2341, 0x0043, "75735323", "Arduino (www.arduino.cc)", None, "1-1.4:1.0")
FTDI_PLAIN = _port("/dev/ttyUSB2", 0x0403, 0x6001, "A10KZ3", "FTDI", "FT232R USB UART", "1-1.1:1.0")
CREATE = _port("/dev/ttyUSB3", 0x0403, 0x6015, "DA01XYZ", "iRobot", "Create 2 Cable", None)
UART = _port("/dev/ttyS0")


def test_each_kind_of_port_is_told_apart_by_its_usb_strings():
    got = {p.device: (p.role, p.base_kind) for p in map(classify, [KOBUKI, XBEE, ARDUINO, FTDI_PLAIN, CREATE, UART])}
    assert got == {"/dev/ttyUSB1": ("base", "kobuki"), "/dev/ttyUSB0": ("radio", ""), "/dev/ttyACM0": ("sensor", ""),
                   "/dev/ttyUSB2": ("serial", ""), "/dev/ttyUSB3": ("base", "create"), "/dev/ttyS0": ("", "")}
    assert classify(KOBUKI).usb_id == "0403:6001" and classify(UART).usb_id == "-"
    # USB ports first, by name
    assert [p.device for p in list_devices([UART, XBEE, KOBUKI])] == ["/dev/ttyUSB0", "/dev/ttyUSB1", "/dev/ttyS0"]


def test_roles_come_from_the_user_first_then_from_unambiguous_ports():
    ports = list_devices([KOBUKI, XBEE, ARDUINO, FTDI_PLAIN])
    chosen = assign(ports)
    assert {r: p.device for r, p in chosen.items()} == {"radio": "/dev/ttyUSB0", "base": "/dev/ttyUSB1",
                                                       "sensor": "/dev/ttyACM0"}
    # a plain FTDI adapter named the radio by its serial number; the Digi board is then left out
    chosen = assign(ports, {"A10KZ3": "radio"})
    assert chosen["radio"].device == "/dev/ttyUSB2" and chosen["base"].device == "/dev/ttyUSB1"
    two_bases = list_devices([KOBUKI, CREATE])
    assert "base" not in assign(two_bases)  # two look like one: the user must say
    with pytest.raises(ValueError, match="role must be one of"):
        assign(ports, {"/dev/ttyUSB0": "motor"})
    with pytest.raises(ValueError, match="no such port"):
        assign(ports, {"/dev/ttyUSB9": "radio"})
    with pytest.raises(ValueError, match="two ports given the role radio"):
        assign(ports, {"/dev/ttyUSB0": "radio", "/dev/ttyUSB2": "radio"})


#: the udev keys the rules may use (udev(7)): match keys with ==, assignments with = or +=
_MATCH = {"SUBSYSTEM", "KERNELS", "ATTRS{idVendor}", "ATTRS{idProduct}", "ATTRS{serial}"}
_ASSIGN = {"SYMLINK", "GROUP", "MODE"}


def _parse_rule(line):
    out = []
    for item in line.split(", "):
        m = re.fullmatch(r'([A-Z]+(?:\{[A-Za-z]+\})?)(==|\+=|=)"([^"\\]*)"', item)
        assert m, item
        out.append(m.groups())
    return out


def test_udev_rules_match_vendor_product_and_serial_and_use_only_udevs_keys():
    chosen = assign(list_devices([KOBUKI, XBEE, ARDUINO, CREATE]), {"/dev/ttyUSB1": "base"})
    text = udev_rules(chosen)
    rules = [line for line in text.splitlines() if line and not line.startswith("#")]
    assert len(rules) == 3
    by_name = {}
    for line in rules:
        items = _parse_rule(line)
        for key, op, _ in items:
            assert (key in _MATCH and op == "==") or (key in _ASSIGN and op in ("=", "+=")), (key, op)
        d = {k: v for k, _, v in items}
        by_name[d["SYMLINK"]] = d
        assert d["SUBSYSTEM"] == "tty" and d["GROUP"] == "dialout" and d["MODE"] == "0660"
    assert by_name["qbot-base"]["ATTRS{serial}"] == "kobuki_A601D8G2"
    assert by_name["qbot-radio"]["ATTRS{idProduct}"] == "6015" and by_name["qbot-radio"]["ATTRS{serial}"] == "DN02ABCD"
    assert by_name["qbot-sensor"]["ATTRS{idVendor}"] == "2341"
    # no serial number: the USB socket instead, and the rule says so
    bare = _port("/dev/ttyACM1", 0x2341, 0x0043, None, "Arduino", None, "1-1.4:1.0")
    text = udev_rules({"sensor": classify(bare)})
    assert 'KERNELS=="1-1.4"' in text and "no serial number" in text
    with pytest.raises(ValueError, match="not a USB device"):
        udev_rules({"radio": classify(UART)})
    quote = _port("/dev/ttyUSB5", 0x0403, 0x6001, 'bad"serial', "Digi", "XBee")
    with pytest.raises(ValueError, match="cannot be matched"):
        udev_rules({"radio": classify(quote)})
    assert robot_file_lines(chosen) == ["  radio: xbee:///dev/qbot-radio?baud=115200&mode=api2",
                                        "  base: kobuki:///dev/qbot-base",
                                        "  sensor: serial-sensor:///dev/qbot-sensor?baud=115200"]


def test_the_command_lists_this_machines_ports(tmp_path, capsys):
    assert main(["devices", "--json", str(tmp_path / "d.json")]) == 0
    out = capsys.readouterr().out
    doc = json.loads((tmp_path / "d.json").read_text())
    assert isinstance(doc["ports"], list) and set(doc["roles"]) <= {"radio", "base", "sensor"}
    assert ("no serial ports found" in out) == (doc["ports"] == [])
    for p in doc["ports"]:
        assert p["device"] in out
    # nothing to write rules for here, or a bad --name: one line, exit 2
    if not doc["roles"]:
        assert main(["devices", "--udev", str(tmp_path / "99-qbot.rules")]) == 2
    assert main(["devices", "--name", "/dev/not-a-port=radio"]) == 2
    assert main(["devices", "--name", "radio"]) == 2
