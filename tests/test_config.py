"""Strict loading: every bad input is one ConfigError naming file, key and reason."""

import textwrap

import pytest

from qbot_runtime.config.scenario import Scenario, load_scenario
from qbot_runtime.errors import ConfigError
from qbot_runtime.config.schema import describe

from .conftest import CONFIG


@pytest.mark.parametrize("name", ["paper_case1", "paper_case2", "paper_experiment"])
def test_shipped_configs_load(name):
    sc = load_scenario(CONFIG / f"{name}.yaml")
    assert len(sc.robots) == 3 and sc.paper_table


def test_paper_values(case1):
    assert (case1.consensus.alpha, case1.consensus.beta, case1.trigger.gamma) == (17.0, 22.0, 0.1)
    assert case1.leader.step == 0.001 and case1.particle_filter.particles == 10000
    assert case1.source == (15.0, 15.0) and case1.sim.dt == 0.001 and case1.steps == 20000
    assert [r.offset for r in case1.robots] == [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0)]
    assert case1.leader.offset == pytest.approx((1 / 3, 1 / 3))


def _write(tmp_path, text):
    p = tmp_path / "bad.yaml"
    p.write_text(textwrap.dedent(text))
    return p


BASE = """
name: t
source: [1.0, 1.0]
robots:
  - {id: 1, position: [2.0, 2.0]}
"""


@pytest.mark.parametrize("extra,key,reason", [
    ("particle_filter: {particles: 0}\n", "particle_filter.particles", "must be in 1..100000000"),
    ("particle_filter: {particles: ten}\n", "particle_filter.particles", "must be an integer"),
    ("trigger: {gamma: 0.1, colour: red}\n", "trigger.colour", "unknown key"),
    ("field: {log_base: '2'}\n", "field.log_base", "must be one of"),
    ("arena: {x_min: 5.0, x_max: 1.0}\n", "arena.x_max", "must be greater"),
    ("radio: {loss: 1.5}\n", "radio.loss", "must be in [0, 1]"),
    ("leader: {informed: [7]}\n", "leader.informed", "not in the team"),
])
def test_bad_values(tmp_path, extra, key, reason):
    with pytest.raises(ConfigError) as err:
        load_scenario(_write(tmp_path, BASE + extra))
    msg = str(err.value)
    assert str(tmp_path / "bad.yaml") in msg and key in msg and reason in msg


def test_missing_key_and_source_outside_arena(tmp_path):
    with pytest.raises(ConfigError, match=r"bad.yaml: source: missing required key"):
        load_scenario(_write(tmp_path, "name: t\nrobots: [{id: 1, position: [1.0, 1.0]}]\n"))
    with pytest.raises(ConfigError, match=r"source: \[40.0, 1.0\] lies outside the arena"):
        load_scenario(_write(tmp_path, BASE.replace("[1.0, 1.0]", "[40.0, 1.0]")))


def test_malformed_yaml_names_the_line(tmp_path):
    with pytest.raises(ConfigError, match=r"bad.yaml: not valid YAML at line \d+, column \d+"):
        load_scenario(_write(tmp_path, "name: t\nsource: [1, 1]\nrobots: [ {id: 1\n"))


def test_overrides(case1):
    sc = load_scenario(CONFIG / "paper_case1.yaml", ["particle_filter.particles=500", "robots.1.position=[5, 6]",
                                                     "trigger.rule=literal"])
    assert sc.particle_filter.particles == 500 and sc.robots[1].position == (5.0, 6.0)
    assert sc.trigger.rule == "literal"
    for bad, match in [("nosuch.key=1", "unknown key 'nosuch'"), ("trigger.gama=0.2", "unknown key 'gama'"),
                       ("robots.9.id=3", "no list item"), ("novalue", "dotted.key=value")]:
        with pytest.raises(ConfigError, match=match):
            load_scenario(CONFIG / "paper_case1.yaml", [bad])


def test_every_design_decision_is_a_documented_key():
    keys = {name: doc for name, _tp, _default, doc in describe(Scenario)}
    for k in ["field.log_base", "field.noise", "particle_filter.predict_noise", "leader.step_reading",
              "fusion.include_self", "leader.informed", "radio.range", "particle_filter.resample_threshold",
              "particle_filter.roughening", "trigger.rule", "trigger.floor", "trigger.min_interval",
              "robots"]:
        assert keys.get(k), f"{k} has no documentation"


def test_overrides_that_change_the_numbers_rename_the_scenario_and_drop_the_paper_table():
    from qbot_runtime.config.scenario import load_scenario

    path = CONFIG / "paper_case1.yaml"
    same = load_scenario(path, ["sim.backend=world", "sim.duration=20", "sim.record_every=0.1"])
    assert same.name == "paper_case1" and same.paper_table_name == "Table 3" and same.paper_table
    other = load_scenario(path, ["trigger.rule=literal", "sim.backend=world"])
    assert other.name == "paper_case1 [trigger.rule=literal]"
    assert other.paper_table == [] and other.paper_table_name == ""
    mine = load_scenario(path, ["trigger.rule=literal", "paper_table_name=mine"])
    assert mine.paper_table_name == "mine"  # a table given with the overrides is the user's: kept


def test_ids_over_254_are_a_simulated_teams_and_go_on_no_air(tmp_path):
    """A scenario takes ids up to 65535 (the batch simulator's large teams); a robot file or a
    station file of it is refused, naming the robot's key: on the air an id is a one-byte
    MAVLink system id."""
    from qbot_runtime.config.robot_file import load_robot_config
    from qbot_runtime.config.station_file import load_station_config

    two = BASE + "  - {id: 300, position: [3.0, 3.0]}\n"
    sc = load_scenario(_write(tmp_path, two))
    assert [r.id for r in sc.robots] == [1, 300]
    for bad_id in (0, 65536):
        with pytest.raises(ConfigError, match=r"robots\.1\.id: must be in 1\.\.254 \(1\.\.65535 in the batch"):
            load_scenario(_write(tmp_path, BASE + f"  - {{id: {bad_id}, position: [3.0, 3.0]}}\n"))
    (tmp_path / "scenario.yaml").write_text(two)
    robot = tmp_path / "robot1.yaml"
    robot.write_text("robot_id: 1\nscenario: scenario.yaml\ndevices: {radio: 'udp://127.0.0.1:1', "
                     "mocap: 'natnet://127.0.0.1', sensor: 'serial-sensor:///dev/null', base: 'kobuki:///dev/null'}\n")
    with pytest.raises(ConfigError, match=r"robot1.yaml: robots\.1\.id: robot id 300 is over 254: a robot file"):
        load_robot_config(robot)
    station = tmp_path / "station.yaml"
    station.write_text("scenario: scenario.yaml\nradio: 'udp://127.0.0.1:1'\nkey_file: s.key\nallow_unsigned: true\n")
    with pytest.raises(ConfigError, match=r"station.yaml: robots\.1\.id: robot id 300 is over 254: the station"):
        load_station_config(station)
    # the same files with the robot renumbered load
    (tmp_path / "scenario.yaml").write_text(two.replace("id: 300", "id: 254"))
    assert load_robot_config(robot).scenario.robots[1].id == 254
    assert load_station_config(station).scenario.robots[1].id == 254


def test_a_team_over_the_simulators_limit_is_refused(tmp_path):
    rows = "".join(f"  - {{id: {k}, position: [{1 + (k % 25)}.0, {1 + (k // 25) * 0.02}]}}\n" for k in range(2, 1002))
    with pytest.raises(ConfigError, match=r"robots: a team of 1001 robots: at most 1000"):
        load_scenario(_write(tmp_path, BASE + rows))
    last = rows.rindex("  - {id: 1001")
    assert len(load_scenario(_write(tmp_path, BASE + rows[:last])).robots) == 1000  # the limit itself loads
