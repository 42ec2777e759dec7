"""``qbot devices``: the serial ports of this computer, what each looks like, and udev rules.

A robot's computer sees its radio, its motor base and its signal sensor as USB serial ports
whose ``/dev/ttyUSB*`` / ``/dev/ttyACM*`` names change order from boot to boot. This lists
every port pyserial finds (``serial.tools.list_ports``) with its USB vendor and product ids,
serial number, manufacturer and product strings, and which device of a robot it looks like:

=====================  ========================================================================
``radio``              Digi's XBee USB boards (FTDI chips with a "Digi" or "XBee" string)
``base``               Kobuki (FTDI with serial number ``kobuki_...``, as its own udev rule
                       matches), iRobot Create (a "Create" / "Roomba" / "iRobot" string)
``sensor``             an Arduino-class board (USB CDC ACM, Arduino's and the common
                       clones' vendor ids): the signal module prints its readings as lines
``serial``             any other FTDI, Silicon Labs or WCH bridge: an XBee on a plain
                       adapter, a Create cable; named by the user
=====================  ========================================================================

and writes udev rules (``--udev``) that give the ports stable names by their serial numbers,
``/dev/qbot-radio``, ``/dev/qbot-base``, ``/dev/qbot-sensor`` (``docs/udev.md`` says how to
install them); robot files then name those. The classification is a guess from USB strings:
a rule is written for what the user confirms (``--name PORT=ROLE``).
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass

#: USB vendor ids of the serial bridges robots use
FTDI, SILABS, WCH, ARDUINO, ARDUINO_ORG, ADAFRUIT, SPARKFUN = 0x0403, 0x10C4, 0x1A86, 0x2341, 0x2A03, 0x239A, 0x1B4F
SENSOR_VENDORS = {ARDUINO, ARDUINO_ORG, ADAFRUIT, SPARKFUN}
BRIDGE_VENDORS = {FTDI, SILABS, WCH}
ROLES = ("radio", "base", "sensor")
#: the stable names the udev rules make and robot files use
STABLE = {"radio": "/dev/qbot-radio", "base": "/dev/qbot-base", "sensor": "/dev/qbot-sensor"}
#: the driver URL scheme a role's device is opened with, for the robot file lines printed
SCHEMES = {"radio": "xbee://{dev}?baud=115200&mode=api2", "base": "{base}://{dev}",
           "sensor": "serial-sensor://{dev}?baud=115200"}


@dataclass
class PortInfo:
    """One serial port, as pyserial's ``list_ports`` describes it, and what it looks like."""

    device: str
    vid: int | None
    pid: int | None
    serial_number: str | None
    manufacturer: str | None
    product: str | None
    description: str | None
    location: str | None
    role: str  #: radio, base, sensor, serial (a bridge of unknown use) or "" (not USB)
    looks_like: str  #: in words: "Kobuki base (FTDI, serial kobuki_...)"
    base_kind: str = ""  #: for a base: kobuki or create

    @property
    def usb_id(self) -> str:
        return f"{self.vid:04x}:{self.pid:04x}" if self.vid is not None and self.pid is not None else "-"


def classify(port) -> PortInfo:
    """What a pyserial ``ListPortInfo`` looks like (see the module docstring)."""
    text = " ".join(s for s in (port.manufacturer, port.product, port.description) if s).lower()
    serial = port.serial_number or ""
    vid = port.vid
    role, words, base = "", "not a USB device", ""
    if vid is not None:
        role, words = "serial", f"USB serial bridge {vid:04x}:{port.pid or 0:04x} (name it with --name)"
        if vid == FTDI and serial.lower().startswith("kobuki"):
            role, words, base = "base", f"Kobuki base (FTDI, serial {serial})", "kobuki"
        elif "kobuki" in text:
            role, words, base = "base", "Kobuki base (by its USB strings)", "kobuki"
        elif re.search(r"\b(create|roomba|irobot)\b", text):
            role, words, base = "base", "iRobot Create (by its USB strings)", "create"
        elif "xbee" in text or "digi" in text:
            role, words = "radio", "XBee radio (Digi USB board)"
        elif vid in SENSOR_VENDORS or port.device.rsplit("/", 1)[-1].startswith("ttyACM"):
            role, words = "sensor", "Arduino-class board (USB CDC ACM): the signal module?"
        elif vid == FTDI:
            words = "FTDI serial bridge: an XBee on an adapter, or a base's cable (name it with --name)"
        elif vid not in BRIDGE_VENDORS:
            words = f"USB serial device {vid:04x}:{port.pid or 0:04x}"
    return PortInfo(port.device, vid, port.pid, port.serial_number, port.manufacturer, port.product,
                    port.description, port.location, role, words, base)


def list_devices(ports=None) -> list[PortInfo]:
    """Every serial port pyserial finds (or ``ports``, ListPortInfo-like objects), classified,
    USB ports first, by device name."""
    if ports is None:
        from serial.tools import list_ports

        ports = list_ports.comports()
    out = [classify(p) for p in ports]
    return sorted(out, key=lambda p: (p.vid is None, p.device))


def assign(ports: list[PortInfo], names: dict[str, str] | None = None) -> dict[str, PortInfo]:
    """Role -> port: the user's ``names`` (device or serial number -> role) first, then each
    role that exactly one port looks like. Raises ValueError for an unknown role, a name that
    matches no port, or two ports given one role."""
    names = dict(names or {})
    chosen: dict[str, PortInfo] = {}
    for key, role in names.items():
        if role not in ROLES:
            raise ValueError(f"{key}={role}: the role must be one of {', '.join(ROLES)}")
        hits = [p for p in ports if key in (p.device, p.serial_number)]
        if not hits:
            raise ValueError(f"{key}: no such port (devices or serial numbers: "
                             f"{', '.join(p.device for p in ports) or 'none'})")
        if role in chosen and chosen[role] is not hits[0]:
            raise ValueError(f"two ports given the role {role}: {chosen[role].device} and {hits[0].device}")
        chosen[role] = hits[0]
    taken = {id(p) for p in chosen.values()}
    for role in ROLES:
        if role in chosen:
            continue
        cands = [p for p in ports if p.role == role and id(p) not in taken]
        if len(cands) == 1:
            chosen[role] = cands[0]
            taken.add(id(cands[0]))
    return chosen


def udev_rules(chosen: dict[str, PortInfo], group: str = "dialout") -> str:
    """udev rules giving each chosen port its stable name, matched on its USB vendor, product
    and serial number (the one property that follows a device from port to port). A port
    without a serial number is matched on its USB path instead (``KERNELS``: the same socket
    of the same hub), and the rule says so."""
    lines = ["# qbot-runtime: stable names for a robot's serial devices (written by `qbot devices --udev`).",
             "# Install: sudo cp 99-qbot.rules /etc/udev/rules.d/ && sudo udevadm control --reload",
             "#          && sudo udevadm trigger --subsystem-match=tty (docs/udev.md)", ""]
    for role in ROLES:
        p = chosen.get(role)
        if p is None:
            continue
        if p.vid is None or p.pid is None:
            raise ValueError(f"{p.device} is not a USB device: udev cannot follow it by its ids")
        name = STABLE[role][len("/dev/"):]
        match = [f'SUBSYSTEM=="tty"', f'ATTRS{{idVendor}}=="{p.vid:04x}"', f'ATTRS{{idProduct}}=="{p.pid:04x}"']
        if p.serial_number:
            match.append(f'ATTRS{{serial}}=="{_udev_escape(p.serial_number)}"')
            why = f"# {role}: {p.looks_like}, serial {p.serial_number}"
        elif p.location:
            match.append(f'KERNELS=="{_udev_escape(p.location.split(":")[0])}"')
            why = f"# {role}: {p.looks_like}; no serial number: matched on its USB socket {p.location}"
        else:
            why = f"# {role}: {p.looks_like}; no serial number or USB path: any such device matches"
        lines.append(why)
        lines.append(", ".join(match + [f'SYMLINK+="{name}"', f'GROUP="{group}"', 'MODE="0660"']))
    return "\n".join(lines) + "\n"


def _udev_escape(value: str) -> str:
    if any(c in value for c in '"\\\n'):
        raise ValueError(f"{value!r} cannot be matched in a udev rule")
    return value


def robot_file_lines(chosen: dict[str, PortInfo]) -> list[str]:
    """The ``devices:`` lines of a robot file that name the stable names."""
    out = []
    for role in ROLES:
        p = chosen.get(role)
        if p is None:
            continue
        url = SCHEMES[role].format(dev=STABLE[role], base=p.base_kind or "kobuki")
        out.append(f"  {role}: {url}")
    return out


def format_devices(ports: list[PortInfo]) -> str:
    """The ports as a table."""
    if not ports:
        return "no serial ports found"
    head = f"{'device':<16}{'usb id':<11}{'serial':<22}{'product':<28}looks like"
    rows = [head]
    for p in ports:
        rows.append(f"{p.device:<16}{p.usb_id:<11}{(p.serial_number or '-')[:21]:<22}"
                    f"{(p.product or p.description or '-')[:27]:<28}{p.looks_like}")
    return "\n".join(rows)


def to_data(ports: list[PortInfo]) -> list[dict]:
    return [{**asdict(p), "usb_id": p.usb_id} for p in ports]
