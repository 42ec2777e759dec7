"""The port contracts are declared on the base classes and kept by every registered driver."""

import pytest

from qbot_runtime.device_url import SCHEMES, driver_class
from qbot_runtime.errors import DeviceIOError, DeviceTimeout, QbotError
from qbot_runtime.ports import Mocap, MotorBase, Radio, SignalSensor

KIND_PORT = {"radio": Radio, "mocap": Mocap, "sensor": SignalSensor, "base": MotorBase}


def test_a_device_timeout_is_also_a_builtin_timeout():
    err = DeviceTimeout("no answer")
    assert isinstance(err, TimeoutError) and isinstance(err, DeviceIOError) and isinstance(err, QbotError)
    with pytest.raises(TimeoutError):
        raise err


@pytest.mark.parametrize("kind,scheme", [(k, s) for k, table in SCHEMES.items() for s in table])
def test_every_registered_driver_implements_its_port_and_opens_by_url(kind, scheme):
    cls = driver_class(kind, scheme)
    port = KIND_PORT[kind]
    assert issubclass(cls, port)
    assert cls.from_url.__func__ is not port.from_url.__func__  # its own from_url, not the base's
    assert callable(cls.info)


def test_the_base_port_refuses_to_be_opened_by_url_and_reports_nothing():
    class Bare(Mocap):
        def latest(self):
            return None

    with pytest.raises(NotImplementedError):
        Bare.from_url(None)
    assert Bare().info() == {}
