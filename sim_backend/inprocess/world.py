"""The lock-step world: n simulated Qbots, their devices, and one RobotNode per robot.

Each tick at t = k dt: every robot's node reads its simulated devices and commands its
base (the order does not matter: radio frames are never delivered in the tick they were
sent), then every body advances by dt under its wheel torques, eq. (1).

Randomness: one seed spawns, through :class:`numpy.random.SeedSequence`, an independent
generator for each robot's particle filter, mocap and sensor, and one for the radio
channel; the same seed gives the same run.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from qbot_runtime.config.scenario import Scenario, check_on_air
from qbot_runtime.algorithm.event_trigger import communication_frequency
from qbot_runtime.runtime.failsafe import Mode
from qbot_runtime.comm.mavlink_codec import MavlinkCodec
from qbot_runtime.runtime.node import RobotNode
from qbot_runtime.algorithm.robot import RobotCore
from qbot_runtime.runtime.robot_runtime import Supervisor
from qbot_runtime.algorithm.signal_model import SignalModel

from sim_backend.inprocess.devices import SimClock, SimMocap, SimMotorBase, SimRadioChannel, SimSignalSensor
from sim_backend.dynamics import QbotBody
from sim_backend.results import RunResult, record_run


#: the UTC time of a simulated run's t = 0: its packets are signed, and its trial logs timed, from it
SIM_SIGNING_START = 1_767_225_600.0  # 2026-01-01 00:00:00 UTC


class World:
    """The simulated team of a scenario, ready to be stepped."""

    def __init__(self, scenario: Scenario, seed: int, log_dir=None):
        check_on_air(scenario, "the per-robot simulator (World)")
        self.sc = scenario
        self.seed = seed
        self.clock = SimClock(0.0)
        n = len(scenario.robots)
        seqs = np.random.SeedSequence(seed).spawn(3 * n + 2)
        gens = [np.random.default_rng(s) for s in seqs[:-1]]
        # the team's signing key, and a signing clock that follows simulated time, so a run
        # signs and checks its packets exactly as robots do and still repeats bit for bit
        key = np.random.default_rng(seqs[-1]).bytes(32)
        sign_clock = lambda: SIM_SIGNING_START + self.clock.t  # noqa: E731
        self.channel = SimRadioChannel(self.clock, scenario.radio.range, scenario.radio.loss,
                                       scenario.radio.latency, gens[-1])
        field_model = SignalModel.from_config(scenario.field)
        self.bodies: list[QbotBody] = []
        self.nodes: list[RobotNode] = []
        self.mocaps: list[SimMocap] = []
        self.sensors: list[SimSignalSensor] = []
        self.bases: list[SimMotorBase] = []
        core_seqs = []
        for k, r in enumerate(scenario.robots):
            body = QbotBody.from_hand(r.position, r.velocity, r.heading, scenario.robot_model)
            mocap = SimMocap(body, scenario.mocap, self.clock, gens[3 * k + 1])
            sensor = SimSignalSensor(body, scenario.source, field_model, scenario.sensor.rate,
                                     self.clock, gens[3 * k + 2])
            base = SimMotorBase(body, scenario.robot_model, self.clock, dt=scenario.sim.dt)
            radio = self.channel.endpoint(body, f"robot{r.id}")
            core = RobotCore(scenario, r.id, gens[3 * k])
            core_seqs.append(seqs[3 * k])
            self.bodies.append(body)
            self.mocaps.append(mocap)
            self.sensors.append(sensor)
            self.bases.append(base)
            codec = MavlinkCodec(r.id, key=key, clock=sign_clock)
            self.nodes.append(RobotNode(core, mocap, sensor, base, radio, codec))
        # the same failsafes as on a robot (with ideal sensing they stay in RUN)
        self.supervisors = [Supervisor(node.core) for node in self.nodes]
        self.modes = [Mode.RUN] * n
        self.loggers = []
        if log_dir is not None:
            from qbot_runtime.logs.channels import RobotLogger, metadata
            from qbot_runtime.logs.trial_log import TrialLog

            log_dir = Path(log_dir)
            log_dir.mkdir(parents=True, exist_ok=True)
            for node, sq in zip(self.nodes, core_seqs):
                # simulated time 0 is the declared epoch of every simulated trial (2026-01-01 UTC)
                log = TrialLog(log_dir / f"robot{node.core.id}.mcap", metadata=metadata(scenario, node.core.id, sq),
                               queue_size=1_000_000, epoch=SIM_SIGNING_START)
                self.loggers.append(RobotLogger(log, node.core))
        self.k = 0
        self.last_outputs = [None] * n
        self.event_t: list[list[float]] = [[] for _ in range(n)]  #: each robot's event times, s

    def step(self):
        """One tick: every node, then every body."""
        t = self.k * self.sc.sim.dt
        self.clock.t = t
        outs = []
        for i, (node, sup) in enumerate(zip(self.nodes, self.supervisors)):
            inp = node.sense(t)
            inp.may_broadcast = self.modes[i] is Mode.RUN
            out = node.core.step(inp)
            if out.broadcast is not None:
                self.event_t[i].append(t)
            dec, command = sup.decide(inp, out)
            self.modes[i] = dec.mode
            tx = node.act(out, command, hold=sup.braking)
            if self.loggers:
                self.loggers[i].tick(self.k, inp, out, dec, command, False, node.last_rx, tx)
            outs.append(out)
        dt = self.sc.sim.dt
        for body in self.bodies:
            body.step(dt)
        self.k += 1
        self.last_outputs = outs
        return outs

    def run(self, progress=None) -> RunResult:
        """Run the scenario's duration, recording every ``sim.record_every`` seconds."""
        sc = self.sc
        rec = record_run(sc, len(self.nodes), self.step, self._sample, progress)
        for lg in self.loggers:
            lg.summary(self.clock.t, sc.source, {"pf_resamples": lg.core.pf.resamples, "pf_reseeds": lg.core.pf.reseeds})
            lg.log.close()
        src = np.asarray(sc.source, float)
        triggers = [node.core.trigger for node in self.nodes]
        final = [o.fused if o is not None else (math.nan, math.nan) for o in self.last_outputs]
        return RunResult(
            seed=self.seed, ids=[r.id for r in sc.robots],
            fre=[communication_frequency(tr.events, tr.samples) for tr in triggers],
            le=[float(np.hypot(f[0] - src[0], f[1] - src[1])) for f in final],
            events=[tr.events for tr in triggers], samples=[tr.samples for tr in triggers],
            **rec,
            counters={
                "pf_resamples": [nd.core.pf.resamples for nd in self.nodes],
                "pf_reinitialisations": [nd.core.pf.reinitialisations for nd in self.nodes],
                "pf_reseeds": [nd.core.pf.reseeds for nd in self.nodes],
                "radio_sent": [nd.radio.counters.sent for nd in self.nodes],
                "radio_received": [nd.radio.counters.received for nd in self.nodes],
                "bad_packets": [nd.bad_packets for nd in self.nodes],
                "packets_lost": [sum(e.lost for e in nd.core.neighbours) for nd in self.nodes],
                "failsafe_transitions": [sp.failsafe.transition_count for sp in self.supervisors],
            },
            event_t=[np.asarray(t) for t in self.event_t])

    def _sample(self, stepped: bool):
        """(body, hand, fused, leader) now, for :func:`~sim_backend.results.record_run`."""
        outs = self.last_outputs
        body = [(b.x, b.y, b.theta) for b in self.bodies]
        hand = [b.hand for b in self.bodies]
        if not stepped:
            return body, hand, None, None
        fused = [o.fused if o is not None else (math.nan, math.nan) for o in outs]
        leader = [o.leader if o is not None and o.leader is not None else (math.nan, math.nan) for o in outs]
        return body, hand, fused, leader
