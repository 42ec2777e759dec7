"""Every configuration key, every choice: BatchWorld equals World tick by tick, or refuses.

The batch world is a second implementation of the algorithm (numba kernels over every robot
at once). This test walks every key of the scenario's schema (``qbot config-keys``), gives it
another valid value (every other choice of a choice key, the other boolean, a changed
number), and for each such scenario either finds it refused by ``supports()`` or compares
BatchWorld with World on their public outputs, tick by tick. A key added to the schema later
that the batch world silently ignores fails here; one with no value this test can make
fails too, until a value is given in ``VALUES``.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Literal, get_args, get_origin

import pytest

from qbot_runtime.config.scenario import Scenario
from qbot_runtime.config.schema import describe
from qbot_runtime.errors import ConfigError
from sim_backend.batch.batch_world import supports

from .conftest import CONFIG
from .test_batch_world import _compare_ticks

BASE = ["sim.duration=0.06", "particle_filter.particles=300", "sim.record_every=0.01"]
TICKS = 60

#: values for keys whose default cannot simply be scaled (lists, tuples, optional numbers)
VALUES: dict[str, list] = {
    "name": ["other"],
    "description": ["another description"],
    "source": ["[14.0, 16.0]"],
    "sim.seed": [7],
    "sim.dt": [0.002],
    "sim.duration": [0.08],
    "sim.record_every": [0.02],
    "sim.backend": [],  # which simulator runs is the thing under test
    "arena.x_min": [-1.0], "arena.x_max": [31.0], "arena.y_min": [-1.0], "arena.y_max": [31.0],
    "robots": [], "paper_table": [], "paper_table_name": ["Table X"],
    "leader.offset": ["[0.2, 0.4]"],
    "leader.informed": ["[1]", "[2, 3]"],
    "trigger.m_norm": [2.5],
    "failsafe.signal_min": [-200.0],
    "failsafe.signal_max": [100.0],
    "particle_filter.particles": [250],
    "radio.rx_budget": [1, 8],
    # time constants chosen to act within the test's horizon
    "trigger.heartbeat": [0.005, 0.02],
    "trigger.min_interval": [0.003],
    "radio.neighbour_timeout": [0.004, 0.02],
    "radio.latency": [0.002, 0.0015],
    "radio.loss": [0.3],
    "radio.range": [2.0],
    "trigger.floor": [0.01, 3.0],
    "leader.step": [0.05],
}
#: keys some of whose values the batch world refuses (it models a perfect pose and reading every
#: tick, no failsafe, every frame delivered): for those values the test checks that the
#: refusal names the key; the other values are compared
MAY_REFUSE = {"estimator.mode", "mocap.rate", "mocap.noise_position", "mocap.noise_yaw", "mocap.latency",
              "mocap.drop_probability", "sensor.rate", "radio.latency", "failsafe.start_mode", "radio.rx_budget"}


def _scenario_keys():
    for name, tp, default, _doc in describe(Scenario):
        if tp != "section":
            yield name, tp, default


def _field_type(dotted: str):
    cls, tp = Scenario, None
    for part in dotted.split("."):
        hints = typing.get_type_hints(cls)
        tp = hints[part]
        if dataclasses.is_dataclass(tp):
            cls = tp
    return tp


def _candidates(dotted: str, default: str) -> list:
    if dotted in VALUES:
        return VALUES[dotted]
    tp = _field_type(dotted)
    origin = get_origin(tp)
    if origin is Literal:
        return [v for v in get_args(tp) if repr(v) != default]
    args = [a for a in get_args(tp) if a is not type(None)]
    base = args[0] if origin in (typing.Union, getattr(__import__("types"), "UnionType")) and len(args) == 1 else tp
    value = eval(default)  # noqa: S307 - our own repr of a default
    if base is bool:
        return [not value]
    if base in (int, float) and value is not None:
        factors = (1.5, 0.7, 2.0, 1.1, 0.95)
        out = [base(value * f) if base is float else int(round(value * f)) for f in factors]
        out += [1, 2, 0.5, 0.1] if value == 0 else []
        return [v for v in out if v != value]
    return []


def _override(dotted, value) -> str:
    text = f"'{value}'" if isinstance(value, str) and not value.startswith("[") else value
    return f"{dotted}={text}"


def _load(dotted, value):
    from qbot_runtime.config.scenario import load_scenario

    return load_scenario(CONFIG / "paper_case1.yaml", BASE + [_override(dotted, value)])


def _valid(dotted, value) -> bool:
    try:
        _load(dotted, value)
    except ConfigError:
        return False
    return True


def _variants():
    out = []
    for dotted, _tp, default in _scenario_keys():
        for value in [v for v in _candidates(dotted, default) if _valid(dotted, v)][:3]:
            out.append(pytest.param(dotted, value, id=f"{dotted}={value}"))
    return out


def test_every_key_has_a_value_to_try_or_is_listed():
    missing = []
    for dotted, _tp, default in _scenario_keys():
        valid = [v for v in _candidates(dotted, default) if _valid(dotted, v)]
        if not valid and VALUES.get(dotted) != []:
            missing.append(dotted)
    assert missing == [], f"give these keys a value in VALUES (or [] with a reason): {missing}"


@pytest.mark.parametrize("dotted,value", _variants())
def test_batch_world_equals_world_or_refuses(dotted, value):
    sc = _load(dotted, value)
    ok, why = supports(sc)
    if not ok:
        assert dotted in MAY_REFUSE and why.startswith(dotted), (
            f"{dotted}={value} is refused ({why}); list the key in MAY_REFUSE or model it")
        return
    _compare_ticks(sc, 3, TICKS)


@pytest.mark.parametrize("override,key", [
    ("estimator.mode='kalman'", "estimator.mode"), ("mocap.rate=120", "mocap.rate"),
    ("mocap.noise_position=0.001", "mocap.noise_position"), ("sensor.rate=100", "sensor.rate"),
    ("radio.latency=0.0015", "radio.latency"), ("failsafe.start_mode='stop'", "failsafe.start_mode"),
    ("radio.rx_budget=1", "radio.rx_budget"),
])
def test_what_the_batch_world_does_not_model_is_refused_by_name(override, key):
    from qbot_runtime.config.scenario import load_scenario

    ok, why = supports(load_scenario(CONFIG / "paper_case1.yaml", BASE + [override]))
    assert not ok and why.startswith(key)
