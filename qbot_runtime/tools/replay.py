"""``qbot replay FILE``: feed a log's recorded inputs through the estimator and controller.

A trial log holds, for every tick, exactly what the step was given (``/tick``: pose,
wheel speeds, signal reading, the decoded packets it accepted, operator restarts) and what
went to the motors (``/control``: failsafe mode, wheel command, trigger decision). Its
metadata holds the validated scenario, the robot id and the seed of the robot's generator.
Replay rebuilds the :class:`~qbot_runtime.algorithm.robot.RobotCore` and the
:class:`~qbot_runtime.runtime.robot_runtime.Supervisor` from those, feeds the recorded inputs tick by
tick and compares what comes out with what was recorded, exactly (the log stores floats as
their shortest exact decimal form). A log from this version with its seed replays with no
difference; a difference names the first tick and field that differ.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import yaml

from qbot_runtime.config.scenario import Scenario
from qbot_runtime.errors import ConfigError
from qbot_runtime.logs.log_reader import open_log
from qbot_runtime.algorithm.robot import RobotCore
from qbot_runtime.runtime.robot_runtime import Supervisor
from qbot_runtime.logs.channels import seed_sequence, tick_input
from qbot_runtime.config.schema import build


@dataclass
class ReplayResult:
    path: str
    robot: int
    ticks: int = 0
    compared: int = 0
    differences: int = 0
    first: dict | None = None
    by_field: dict = field(default_factory=dict)
    complete_log: bool = True

    @property
    def identical(self) -> bool:
        return self.differences == 0 and self.compared > 0

    def as_dict(self) -> dict:
        return {"path": self.path, "robot": self.robot, "ticks": self.ticks, "compared": self.compared,
                "differences": self.differences, "first": self.first, "by_field": self.by_field,
                "identical": self.identical, "complete_log": self.complete_log}


def load_from_log(lf) -> tuple[Scenario, int, np.random.SeedSequence]:
    md = lf.metadata
    try:
        sc = build(Scenario, yaml.safe_load(md["config"]["scenario"]), "", "log metadata")
        sw = md["software"]
        return sc, int(sw["robot_id"]), seed_sequence(sw["seed"])
    except KeyError as exc:
        raise ConfigError(f"the log has no {exc} in its metadata: not a robot log of this project",
                          source=str(lf.path)) from None


def replay(path) -> ReplayResult:
    lf = open_log(path)
    sc, rid, seq = load_from_log(lf)
    core = RobotCore(sc, rid, np.random.default_rng(seq))
    sup = Supervisor(core)
    res = ReplayResult(str(path), rid, complete_log=lf.complete)
    pending = None
    wanted = [c for c in ("/tick", "/control") if c in lf.channels]
    for channel, _t, msg in (lf.messages(wanted) if wanted else ()):
        if channel == "/tick":
            inp = tick_input(msg)
            out = core.step(inp)
            dec, command = sup.decide(inp, out, bool(msg.get("restart", False)), msg.get("devices"))
            pending = (msg["k"], {"mode": dec.mode.name, "command": None if command is None else list(command),
                                  "fire": out.broadcast is not None, "u": list(out.u)})
            res.ticks += 1
            continue
        if pending is None:
            continue  # a /control without its /tick (a cut log's first chunk)
        k, mine = pending
        pending = None
        if msg.get("k", k) != k:  # a dropped log message: the pairing is lost
            raise ConfigError(f"/control of tick {msg.get('k')} follows /tick {k}: the log lost messages",
                              source=str(path))
        res.compared += 1
        for name, value in mine.items():
            recorded = msg.get(name)
            if recorded != value:
                res.differences += 1
                res.by_field[name] = res.by_field.get(name, 0) + 1
                if res.first is None:
                    res.first = {"k": k, "t": msg.get("t"), "field": name, "recorded": recorded, "replayed": value}
    return res


def format_replay(res: ReplayResult) -> str:
    head = f"replay of robot {res.robot} ({res.path}): {res.ticks} ticks, {res.compared} compared"
    if not res.complete_log:
        head += " (the log was cut: replayed up to its last complete chunk)"
    if res.identical:
        return head + "\nno difference: the replayed mode, wheel commands, control and trigger decisions equal the recorded ones"
    if res.compared == 0:
        return head + "\nnothing to compare: the log has no /tick and /control messages"
    f = res.first
    return (head + f"\n{res.differences} difference(s) in {res.by_field}; first at tick {f['k']} (t = {f['t']}): "
            f"{f['field']} recorded {f['recorded']!r}, replayed {f['replayed']!r}")
