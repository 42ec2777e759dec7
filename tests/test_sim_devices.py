"""Simulated devices behave as configured: rates, latency, drops, range, loss."""

import numpy as np
import pytest

from qbot_runtime.config.scenario import MocapSection, RobotModelSection
from qbot_runtime.errors import PacketError
from qbot_runtime.algorithm.signal_model import SignalModel
from sim_backend.inprocess.devices import SimClock, SimMocap, SimMotorBase, SimRadioChannel, SimSignalSensor
from sim_backend.dynamics import QbotBody

P = RobotModelSection()


def _body(x=0.0, y=0.0):
    return QbotBody(x, y, 0.0, 0.0, 0.0, P)


def test_mocap_rate_latency_and_drops():
    clock = SimClock()
    m = SimMocap(_body(), MocapSection(rate=100.0, latency=0.02, drop_probability=0.0), clock, np.random.default_rng(0))
    got = []
    for k in range(1000):
        clock.t = k * 0.001
        p = m.latest()
        if p is not None:
            got.append((clock.t, p.t))
    assert len(got) == 98  # frames at 0, 10, ... 970 ms arrive 20 ms later
    assert all(abs((arrive - measured) - 0.02) < 1e-9 for arrive, measured in got)
    lossy = SimMocap(_body(), MocapSection(rate=100.0, drop_probability=0.5), clock := SimClock(), np.random.default_rng(1))
    n = 0
    for k in range(10000):
        clock.t = k * 0.001
        n += lossy.latest() is not None
    assert 400 < n < 600 and lossy.dropped == 1000 - n


def test_mocap_noise_is_seeded():
    def poses(seed):
        clock = SimClock()
        m = SimMocap(_body(1.0, 2.0), MocapSection(noise_position=0.01), clock, np.random.default_rng(seed))
        return [m.latest().x for clock.t in np.arange(0, 0.01, 0.001)]
    a, b, c = poses(1), poses(1), poses(2)
    assert a == b and a != c and np.std(a) > 0.001


def test_signal_sensor_rate_and_value():
    clock = SimClock()
    body = _body(5.0, 0.0)
    model = SignalModel(noise_variance=0.0)
    s = SimSignalSensor(body, (0.0, 0.0), model, 250.0, clock, np.random.default_rng(0))
    readings = []
    for k in range(100):
        clock.t = k * 0.001
        r = s.read()
        if r is not None:
            readings.append(r)
    assert len(readings) == 25
    assert readings[0].value == pytest.approx(float(model.mean(body.hand, (0.0, 0.0))))


def test_radio_range_latency_loss_and_payload_limit():
    clock = SimClock()
    ch = SimRadioChannel(clock, 5.0, 0.0, 0.01, np.random.default_rng(0))
    a, b, far = ch.endpoint(_body(0, 0), "a"), ch.endpoint(_body(3, 0), "b"), ch.endpoint(_body(20, 0), "c")
    a.send(b"hello")
    assert b.poll() == [] and a.poll() == []
    clock.t = 0.01
    frames = b.poll()
    assert [f[0] for f in frames] == [b"hello"] and frames[0][1].source == "a"
    assert far.poll() == [] and a.poll() == []  # out of range; no echo to the sender
    with pytest.raises(PacketError):
        a.send(bytes(85))
    lossy = SimRadioChannel(clock, 5.0, 0.3, 0.0, np.random.default_rng(0))
    tx, rx = lossy.endpoint(_body(0, 0), "tx"), lossy.endpoint(_body(1, 0), "rx")
    for _ in range(1000):
        tx.send(b"x")
    clock.t = 1.0
    assert 600 < len(rx.poll()) < 800 and tx.counters.dropped > 200


def test_motor_base_refuses_non_finite_and_stops():
    body = _body()
    base = SimMotorBase(body, P, SimClock())
    base.command(0.1, 0.2)
    assert (body.tau_l, body.tau_r) == (0.1, 0.2)
    base.stop()
    assert (body.tau_l, body.tau_r) == (0.0, 0.0) and base.stopped
    with pytest.raises(ValueError):
        base.command(float("nan"), 0.0)
