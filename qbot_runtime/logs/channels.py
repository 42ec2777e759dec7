"""What a robot writes into its field-trial log, channel by channel.

One MCAP file per robot per trial (:class:`~qbot_runtime.logs.trial_log.TrialLog`, JSON
messages, readable in Foxglove). :class:`RobotLogger` is shared by the on-robot runtime
(``qbot run``) and the in-process simulator (``qbot sim --log``), so both write the same
channels:

==================  ============  ==========================================================
channel             rate          fields
==================  ============  ==========================================================
``/tick``           every tick    k, t, pose [t, x, y, yaw, valid], wheels [t, l, r], reading
                                  [t, value], rx (decoded packets), restart, devices (lost, base
                                  feedback age, log ok): the inputs of the step and of the
                                  failsafe, exactly, so ``qbot replay`` can feed them again
``/control``        every tick    t, mode, command [tau_l, tau_r] or null (base stopped, or
                                  braked in HOLD), u, g, fire: what went to the motors and
                                  the trigger's decision
``/radio/tx``       per packet    t, raw (hex), decoded
``/radio/rx``       per packet    t, raw (hex), decoded
``/failsafe``       transitions   t, from, to, cause; and device events: t, device, event
                                  (lost, reopened, retry_failed, invalid_reading,
                                  implausible_pose), detail, cause
``/watchdog``       stalls        t, event, stalls (the watchdog thread stopped the base); guard
                                  stops: t, device, event "guard_stop", detail
``/state``          decimated     t, pose [x, y, theta], nu, omega, hand, hand_velocity
``/signal``         per reading   t, value
``/estimate``       decimated     t, p_s, fused, spread, leader, neighbours, events, samples,
                                  le (LE_i(t) of (37): distance of the fused estimate to the
                                  scenario's source)
``/scene``          10 Hz         Foxglove ``foxglove.SceneUpdate``: the robot's hand point,
                                  fused estimate, leader, the source, and lines to the robots it
                                  hears, in the frame ``arena``
``/path``           1 Hz          Foxglove ``foxglove.PosesInFrame``: the hand point's path so
                                  far (points 2 cm apart at least, at most 2 000, thinned evenly)
``/timing``         once a second stage p50/p99/max in us, achieved rate, overruns
``/summary``        at the end    events, samples, fre, fused, le, counters
==================  ============  ==========================================================

Every channel's JSON Schema is in :mod:`qbot_runtime.logs.schemas`.

Metadata records: ``config`` (the scenario as validated, as YAML, and the robot file) and
``software`` (version, Python, platform, robot id, seed).
"""

from __future__ import annotations

import json
import math
import platform
import sys

import yaml

from qbot_runtime import __version__
from qbot_runtime.algorithm.event_trigger import communication_frequency
from qbot_runtime.comm.packets import StateMessage
from qbot_runtime.algorithm.robot import RobotCore, TickInput, TickOutput
from qbot_runtime.config.schema import to_data
from qbot_runtime.logs.schemas import scene_update, stamp
from qbot_runtime.logs.trial_log import RawJSON


def msg_fields(m: StateMessage) -> list:
    return [m.sender, m.time, *m.position, *m.velocity, *m.estimate, m.events, m.seq, m.spread]


def msg_from_fields(f) -> StateMessage:
    return StateMessage(int(f[0]), float(f[1]), (float(f[2]), float(f[3])), (float(f[4]), float(f[5])),
                        (float(f[6]), float(f[7])), int(f[8]), int(f[9]),
                        float(f[10]) if len(f) > 10 and f[10] is not None else None)


def tick_record(k: int, inp: TickInput, restart: bool = False, devices: dict | None = None) -> dict:
    """The /tick record; ``devices`` is the Supervisor's device state (lost devices, base
    feedback age, log ok), kept so a replay judges the same failsafe inputs."""
    p, w, r = inp.pose, inp.wheels, inp.reading
    rec = {"k": k, "t": inp.t,
           "pose": None if p is None else [p.t, p.x, p.y, p.yaw, p.valid],
           "wheels": None if w is None else [w.t, w.left, w.right],
           "reading": None if r is None else [r.t, r.value],
           "rx": [msg_fields(m) for m in inp.messages], "restart": restart,
           "may_broadcast": inp.may_broadcast}
    if devices is not None:
        rec["devices"] = devices
    return rec


def tick_input(rec: dict) -> TickInput:
    from qbot_runtime.ports import PoseSample, SignalSample, WheelSpeeds

    p, w, r = rec["pose"], rec["wheels"], rec["reading"]
    return TickInput(float(rec["t"]),
                     None if p is None else PoseSample(float(p[0]), _f(p[1]), _f(p[2]), _f(p[3]), bool(p[4])),
                     None if w is None else WheelSpeeds(float(w[0]), _f(w[1]), _f(w[2])),
                     None if r is None else SignalSample(float(r[0]), _f(r[1])),
                     [msg_from_fields(f) for f in rec["rx"]], bool(rec.get("may_broadcast", True)))


def _f(v) -> float:
    """JSON null (how the log writes NaN and inf) back to NaN."""
    return math.nan if v is None else float(v)


def metadata(scenario, robot_id: int, seed_seq, robot_file_text: str = "") -> dict[str, dict[str, str]]:
    """``seed_seq``: the numpy SeedSequence of the robot's generator, so a replay can rebuild it."""
    return {
        "config": {"scenario": yaml.safe_dump(to_data(scenario), sort_keys=False), "robot_file": robot_file_text},
        "software": {"qbot_runtime": __version__, "python": sys.version.split()[0],
                     "platform": platform.platform(), "robot_id": str(robot_id),
                     "numpy": _version("numpy"), "numba": _version("numba"),
                     "seed": json.dumps({"entropy": seed_seq.entropy, "spawn_key": list(seed_seq.spawn_key)})},
    }


def _version(module: str) -> str:
    try:
        return __import__(module).__version__
    except ImportError:
        return "not installed"


def seed_sequence(record: str):
    """The SeedSequence written by :func:`metadata`."""
    import numpy as np

    d = json.loads(record)
    return np.random.SeedSequence(d["entropy"], spawn_key=tuple(d["spawn_key"]))


class RobotLogger:
    """Writes one robot's channels into a log with ``write(channel, t, dict)``.

    ``every``: ticks between /state and /estimate records; ``scene_period`` and
    ``path_period``: seconds (of the tick time) between /scene and /path records."""

    PATH_STEP = 0.02  #: m between the points kept on /path
    PATH_POINTS = 2000  #: most points on /path; beyond, every other point is dropped

    def __init__(self, log, core: RobotCore, every: int = 10, scene_period: float = 0.1,
                 path_period: float = 1.0):
        self.log = log
        self.core = core
        self.every = max(1, every)
        self.source = tuple(float(v) for v in core.sc.source)
        self.last_fused: list | None = None  #: p'_s of the last tick with a state, for /summary
        self.scene_period, self.path_period = scene_period, path_period
        self._next_scene = self._next_path = -math.inf
        self._path: list[tuple[float, float]] = []
        self._path_json: list[str] = []  # each point's pose, encoded once: /path costs a join a second
        utc = getattr(log, "utc", None)
        self._utc = utc if callable(utc) else float

    def tick(self, k: int, inp: TickInput, out: TickOutput, decision, command, restart: bool = False,
             rx=(), tx: bytes | None = None, devices: dict | None = None) -> None:
        """Every channel of one tick; ``decision`` is the Supervisor's (mode, transition)."""
        log, t = self.log, inp.t
        mode = decision.mode.name
        if decision.transition is not None:
            self.transition(decision.transition)
        if out.has_state:
            self.last_fused = list(out.fused)
        log.write("/tick", t, tick_record(k, inp, restart, devices))
        log.write("/control", t, {"k": k, "t": t, "mode": mode, "command": None if command is None else list(command),
                                  "u": list(out.u), "g": out.g, "fire": out.broadcast is not None})
        for raw, msg in rx:
            log.write("/radio/rx", t, {"t": t, "raw": raw.hex(), "decoded": dict(zip(_MSG_KEYS, msg_fields(msg)))})
        if tx is not None:
            log.write("/radio/tx", t, {"t": t, "raw": tx.hex(),
                                       "decoded": dict(zip(_MSG_KEYS, msg_fields(out.broadcast)))})
        if inp.reading is not None:
            log.write("/signal", t, {"t": t, "value": inp.reading.value})
        if k % self.every == 0 and out.has_state:
            core = self.core
            s = core.state
            log.write("/state", t, {"t": t, "pose": [s.x, s.y, s.theta], "nu": s.nu, "omega": s.omega,
                                    "hand": list(out.hand), "hand_velocity": list(out.hand_velocity)})
            fused, src = out.fused, self.source
            log.write("/estimate", t, {"t": t, "p_s": list(out.estimate), "fused": list(fused),
                                       "spread": core.pf.spread, "leader": None if out.leader is None else list(out.leader),
                                       "neighbours": out.neighbours, "events": core.trigger.events,
                                       "samples": core.trigger.samples,
                                       "le": math.hypot(fused[0] - src[0], fused[1] - src[1])})
        if out.has_state:
            self._visual(t, out)

    def _visual(self, t: float, out: TickOutput) -> None:
        """/scene and /path, the channels Foxglove's 3D panel draws."""
        hand = (float(out.hand[0]), float(out.hand[1]))
        if not all(map(math.isfinite, hand)):
            return
        path = self._path
        if not path or math.hypot(hand[0] - path[-1][0], hand[1] - path[-1][1]) >= self.PATH_STEP:
            path.append(hand)
            self._path_json.append(_POSE_JSON % hand)
            if len(path) > self.PATH_POINTS:
                del path[1:-1:2]  # thin evenly, keeping the start and the newest point
                del self._path_json[1:-1:2]
        if t >= self._next_scene:
            self._next_scene = t + self.scene_period
            links = [(hand, n.msg.position) for n in self.core.linked(hand)]
            self.log.write("/scene", t, scene_update(self._utc(t), self.core.id, hand, out.fused, out.leader,
                                                     self.source, links))
        if t >= self._next_path:
            self._next_path = t + self.path_period
            ts = stamp(self._utc(t))
            self.log.write("/path", t, RawJSON(('{"timestamp":{"sec":%d,"nsec":%d},"frame_id":"arena","poses":[%s]}'
                                                % (ts["sec"], ts["nsec"], ",".join(self._path_json))).encode()))

    def transition(self, tr) -> None:
        self.log.write("/failsafe", tr.t, {"t": tr.t, "from": tr.from_mode.name, "to": tr.to_mode.name,
                                           "cause": str(tr.cause.value if hasattr(tr.cause, "value") else tr.cause)})

    def summary(self, t: float, source, counters: dict | None = None) -> dict:
        tr = self.core.trigger
        fused = self.last_fused
        doc = {"t": t, "robot": self.core.id, "events": tr.events, "samples": tr.samples,
               "fre": communication_frequency(tr.events, tr.samples), "fused": fused,
               "le": None if fused is None else math.hypot(fused[0] - source[0], fused[1] - source[1]),
               "counters": counters or {}}
        self.log.write("/summary", t, doc)
        return doc


#: one /path pose, as schemas.poses_in_frame writes it (a test holds them equal)
_POSE_JSON = '{"position":{"x":%r,"y":%r,"z":0.0},"orientation":{"x":0.0,"y":0.0,"z":0.0,"w":1.0}}'
_MSG_KEYS = ("sender", "time", "x", "y", "vx", "vy", "px", "py", "events", "seq", "spread")
