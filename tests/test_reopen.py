"""qbot_runtime.runtime.reopen: a failed device is closed, reopened with back-off, and reported."""

from __future__ import annotations

import threading
import time

import pytest

from qbot_runtime.errors import DeviceInitError, DeviceIOError
from qbot_runtime.ports import RadioMeta
from qbot_runtime.runtime.reopen import wrap


class Sensor:
    """A device that works until told to fail."""

    def __init__(self, name):
        self.name, self.broken, self.closed = name, False, False

    def read(self):
        if self.broken:
            raise DeviceIOError(f"{self.name}: gone")
        return self.name

    def close(self):
        self.closed = True


def wait_for(pred, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


def test_a_failing_device_is_lost_closed_reopened_with_backoff_and_reported():
    events, made, refuse = [], [], threading.Event()
    refuse.set()

    def opener():
        if refuse.is_set() and len(made) < 3:
            made.append(None)
            raise DeviceInitError("not there yet")
        dev = Sensor(f"new{len(made)}")
        made.append(dev)
        return dev

    first = Sensor("first")
    dev = wrap("sensor", first, opener, backoff=0.01, backoff_max=0.04,
               on_event=lambda *e: events.append(e))
    assert dev.read() == "first" and not dev.lost
    first.broken = True
    t0 = time.monotonic()
    assert dev.read() is None and dev.lost  # no exception: "no new sample"
    assert wait_for(lambda: not dev.lost)
    assert first.closed and dev.read() == "new3"
    # three refused tries waited 0.01, 0.02, 0.04 s; the fourth came after another 0.04
    assert time.monotonic() - t0 >= 0.01 + 0.02 + 0.04 + 0.04 - 0.005
    kinds = [e[1] for e in events]
    # failed tries are reported at 1, 2, 4, 8, ...: the third is counted, not reported
    assert kinds == ["lost", "retry_failed", "retry_failed", "reopened"]
    assert events[1][2].startswith("try 1: ") and events[2][2].startswith("try 2: ")
    assert events[3][2] == "after 4 tries"
    assert events[0][2] == "first: gone" and dev.losses == 1 and dev.reopens == 1
    dev.close()
    assert dev.device.closed


def test_close_while_reopening_stops_trying_and_closes_what_it_opened():
    opened = []
    gate = threading.Event()

    def opener():
        gate.wait(2.0)
        d = Sensor("late")
        opened.append(d)
        return d

    first = Sensor("first")
    dev = wrap("sensor", first, opener, backoff=0.01)
    first.broken = True
    dev.read()
    assert dev.lost
    closer = threading.Thread(target=dev.close)
    closer.start()
    gate.set()
    closer.join(5.0)
    assert not closer.is_alive()
    assert all(d.closed for d in opened)  # nothing left open behind a closed wrapper


class LimitedRadio:
    max_payload = 84
    counters = "the driver's counters"

    def __init__(self):
        self.limits = []

    def poll(self, limit=None):
        self.limits.append(limit)
        return [(b"x", RadioMeta(0.0))]

    def send(self, payload):
        raise DeviceIOError("radio: unplugged")

    def close(self):
        pass


def test_the_radio_wrapper_passes_the_poll_limit_and_the_driver_attributes():
    radio = LimitedRadio()
    dev = wrap("radio", radio, lambda: LimitedRadio(), backoff=10.0)
    assert dev.poll(limit=6) == [(b"x", RadioMeta(0.0))] and radio.limits == [6]
    assert dev.max_payload == 84 and dev.counters == "the driver's counters"
    dev.send(b"frame")  # the failure is absorbed: the radio is lost
    assert dev.lost and dev.poll(limit=6) == []
    dev.close()


@pytest.mark.parametrize("kind,method,args,nothing", [
    ("mocap", "latest", (), None), ("base", "wheel_speeds", (), None), ("base", "command", (0.1, 0.1), None),
])
def test_every_port_returns_nothing_while_lost(kind, method, args, nothing):
    class Broken:
        def __getattr__(self, name):
            if name == "close":
                return lambda: None

            def fail(*a):
                raise DeviceIOError("gone")
            return fail

    dev = wrap(kind, Broken(), lambda: (_ for _ in ()).throw(DeviceInitError("no")), backoff=10.0)
    assert getattr(dev, method)(*args) is nothing and dev.lost
    assert getattr(dev, method)(*args) is nothing
    dev.close()
