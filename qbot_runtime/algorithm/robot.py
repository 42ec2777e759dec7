"""One robot's step, Algorithm 1 of the paper, as a function of what its ports returned.

:meth:`RobotCore.step` takes a :class:`TickInput` (the new pose, wheel speeds, signal
reading and decoded neighbour packets of this tick) and returns a :class:`TickOutput`
(wheel torques, the packet to broadcast if the trigger fired, and what happened). It does no
I/O, so the same code runs in the in-process simulator and on a robot.

One tick::

    neighbours' packets -> neighbour table (last broadcast states and estimates)
    pose, wheels        -> r, theta, nu, omega -> hand x_i, v_i             (3), (4)
    reading o_r         -> particle filter -> p_s                          (11)-(14)
    p_s, neighbours'    -> p'_s                                              (15)
    p'_s                -> virtual leader x_0, v_0                         (32), (8)
    drift since t_s     -> g_i; broadcast x_i, v_i, p_s when it fires     (16), (17)
    own state, last broadcasts of the neighbours -> u_i                      (35)
    u_i                 -> F, tau -> tau_l, tau_r                      (5), (6), (7)

Algorithm 1 computes the control "if g_i <= 0" while Remark 2 says it is updated when
g_i > 0; both agree with (35) evaluated on the last broadcast states, which is what
:meth:`step` does every tick with ``consensus.own_state: broadcast`` and ``trigger.hold: zero``
(u_i then changes only at events of i or of its neighbours). The defaults take the robot's
own state now and move the neighbours' broadcast positions on with their velocities, so u_i
is evaluated every tick (docs/design.md section 4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from qbot_runtime.config.scenario import Scenario
from qbot_runtime.algorithm.consensus import consensus_control, formation_errors
from qbot_runtime.algorithm.fusion import fuse_by_spread, fuse_robot
from qbot_runtime.algorithm.event_trigger import EventTrigger
from qbot_runtime.algorithm.graph import RecentCache, leader_matrix, spectral_norm
from qbot_runtime.algorithm.kinematics import force_torque, hand_position, hand_velocity, wheel_torques
from qbot_runtime.algorithm.leader import VirtualLeader
from qbot_runtime.comm.neighbour_table import NeighbourEntry, NeighbourTable
from qbot_runtime.comm.packets import StateMessage
from qbot_runtime.algorithm.particle_filter import ParticleFilter
from qbot_runtime.ports import PoseSample, SignalSample, WheelSpeeds
from qbot_runtime.algorithm.signal_model import SignalModel
from qbot_runtime.algorithm.state_estimator import make_estimator


@dataclass
class TickInput:
    t: float
    pose: PoseSample | None = None
    wheels: WheelSpeeds | None = None
    reading: SignalSample | None = None
    messages: list[StateMessage] = field(default_factory=list)
    may_broadcast: bool = True  #: False while the failsafe holds the robot (its last decision)


@dataclass
class TickOutput:
    t: float
    tau: tuple[float, float]
    broadcast: StateMessage | None
    has_state: bool
    hand: tuple[float, float] = (math.nan, math.nan)
    hand_velocity: tuple[float, float] = (math.nan, math.nan)
    estimate: tuple[float, float] = (math.nan, math.nan)  #: own p_s (14)
    fused: tuple[float, float] = (math.nan, math.nan)  #: p'_s (15)
    leader: tuple[float, float] | None = None
    g: float = math.nan
    u: tuple[float, float] = (0.0, 0.0)
    neighbours: int = 0
    clamped: bool = False  #: a torque was clamped or a non-finite value replaced by zero
    non_finite: bool = False  #: the controller produced a non-finite torque (replaced by zero)


#: bytes of view patterns a robot's ||M|| cache keeps (graph.RecentCache): a process lives for hours
M_CACHE_BYTES = 4 << 20


class RobotCore:
    """The decision and control of robot ``robot_id`` of ``scenario`` (Algorithm 1).

    Parameters
    ----------
    scenario
        the validated scenario; every robot knows the team's formation offsets and which
        robots host the virtual leader.
    robot_id
        this robot's id.
    rng
        the generator of this robot's particle filter (every random draw of the robot).
    """

    def __init__(self, scenario: Scenario, robot_id: int, rng: np.random.Generator):
        self.sc = scenario
        self.id = robot_id
        me = scenario.robot(robot_id)
        self.offset = np.array(me.offset, float)
        self.offsets = {r.id: tuple(r.offset) for r in scenario.robots}
        self.informed = scenario.informed(robot_id)
        self.model = scenario.robot_model
        self.alpha = scenario.consensus.alpha
        self.beta = scenario.consensus.beta
        self.range = scenario.radio.range
        self.dt = scenario.sim.dt
        self.pf = ParticleFilter(scenario.particle_filter, scenario.arena,
                                 SignalModel.from_config(scenario.field), rng)
        self.estimator = make_estimator(scenario.estimator, scenario.robot_model)
        self.trigger = EventTrigger(scenario.trigger, self.alpha, self.beta)
        self._hold_linear = scenario.trigger.hold == "linear"
        self._horizon = scenario.trigger.horizon
        self._own_current = scenario.consensus.own_state == "current"
        self.leader: VirtualLeader | None = None
        self.neighbours = NeighbourTable(scenario.radio.neighbour_timeout)
        # last broadcast (t_s^i): own state, the leader as used then, y_i and z_i
        self.x_hat = np.zeros(2)
        self.v_hat = np.zeros(2)
        self.leader_hat = (np.zeros(2), np.zeros(2))
        self.y = np.zeros(2)
        self.z = np.zeros(2)
        self.u = np.zeros(2)
        self.seq = 0
        self._u_dirty = True
        self._u_senders: tuple = ()  #: the linked robots when u was last computed
        self._m_cache = RecentCache(M_CACHE_BYTES)  #: ||M|| by the view's pattern
        self._m_view: tuple | None = None
        self._m_value = 0.0
        self.m_norm = 0.0  #: ||M|| of (17) on the last tick (trigger.m_norm when it is set)
        self.packets_ignored = 0
        self.left_out = 0  #: ticks in a row in which the team's fusion left the own estimate out
        self.state = None  #: the last estimated body state
        self.timer = None  #: optional stage timer: timer.mark(stage) when a stage ends

    # -- neighbour table ---------------------------------------------------------------
    def _receive(self, messages, t: float) -> None:
        for msg in messages:
            if (msg.sender == self.id or msg.sender not in self.offsets
                    or not all(map(math.isfinite, (*msg.position, *msg.velocity, *msg.estimate)))):
                self.packets_ignored += 1
                continue
            entry = self.neighbours.get(msg.sender)
            before = None if entry is None else entry.msg
            if self.neighbours.update(msg, t).msg is not before:
                self._u_dirty = True  # a newer state (late and duplicate packets are not)
        if self.neighbours.expire(t):
            self._u_dirty = True

    def linked(self, x_i) -> list[NeighbourEntry]:
        """Neighbours with a_ij = 1: heard, and last known within the communication range."""
        out = []
        for n in self.neighbours:
            px, py = n.msg.position
            if math.hypot(px - x_i[0], py - x_i[1]) < self.range:
                out.append(n)
        return out

    def _m_norm(self, x_i, linked: list[NeighbourEntry]) -> float:
        """||M|| of (17) on the robot's view of the graph: itself and the robots it hears."""
        if self.sc.trigger.m_norm is not None:
            return self.sc.trigger.m_norm
        # Every robot in ``linked`` is within range of this one by construction, so the graph
        # changes only when a neighbour's broadcast position does: key on the messages.
        view = tuple(n.msg for n in linked)
        if view == self._m_view:
            return self._m_value
        pos = [tuple(x_i)] + [n.msg.position for n in linked]
        k = len(pos)
        a = np.zeros((k, k))
        for i in range(k):
            for j in range(i + 1, k):
                if math.hypot(pos[i][0] - pos[j][0], pos[i][1] - pos[j][1]) < self.range:
                    a[i, j] = a[j, i] = 1.0
        b = [1.0 if self.informed else 0.0] + [1.0 if self.sc.informed(n.sender) else 0.0 for n in linked]
        sig = a.tobytes() + bytes(int(v) for v in b)
        cached = self._m_cache.get(sig)
        if cached is None:
            cached = spectral_norm(leader_matrix(a, b))
            self._m_cache.put(sig, cached)
        self._m_view, self._m_value = view, cached
        return cached

    # -- the step ----------------------------------------------------------------------
    def step(self, inp: TickInput) -> TickOutput:
        t = inp.t
        self._receive(inp.messages, t)
        s = self.estimator.step(t, inp.pose, inp.wheels)
        if s is None:
            return TickOutput(t, (0.0, 0.0), None, has_state=False)
        L = self.model.hand_offset
        x_i = np.array(hand_position(s.x, s.y, s.theta, L))  # (3)
        v_i = np.array(hand_velocity(s.theta, s.nu, s.omega, L))  # (4)

        if inp.reading is not None:  # (11)-(14); no sample: keep the estimate
            self.pf.update(x_i, inp.reading.value)
        p_s = self.pf.estimate

        if self.timer is not None:
            self.timer.mark("estimation")
        linked = self.linked(x_i)
        senders = tuple(n.sender for n in linked)
        if senders != self._u_senders:  # the robot's own motion changed who it is linked to
            self._u_senders = senders
            self._u_dirty = True
        # (15) with a_ii = 1 (include_self) over the robots heard within range
        fc = self.sc.fusion
        if fc.weights == "spread":
            fused, fused_spread, left_out = fuse_by_spread(
                p_s, self.pf.spread, [(n.msg.estimate, n.msg.spread) for n in linked],
                fc.include_self, fc.min_spread, fc.gate)
            # the detector: the team has contradicted this filter for reseed_after ticks in a row
            self.left_out = self.left_out + 1 if left_out else 0
            after = self.sc.particle_filter.reseed_after
            if after and self.left_out >= after:
                self.pf.reseed(fused, max(fused_spread, fc.min_spread))
                self.left_out = 0
                p_s = self.pf.estimate
        else:
            fused, fused_spread = fuse_robot(p_s, [n.msg.estimate for n in linked], fc.include_self), self.pf.spread

        if self.informed:
            if self.leader is None:  # x_0(0): where the formation puts the leader
                lp = x_i - self.offset + np.asarray(self.sc.leader.offset)
                self.leader = VirtualLeader(lp, self.sc.leader.step, self.dt,
                                            self.sc.leader.v_max, self.sc.leader.step_reading)
            self.leader.step(fused, self.dt)  # (32), (8)

        # (16)-(17)
        a_i0 = 1.0 if self.informed else 0.0
        lx = self.leader.x if self.leader is not None else np.zeros(2)
        lv = self.leader.v if self.leader is not None else np.zeros(2)
        self.m_norm = self._m_norm(x_i, linked)  #: ||M|| of (17) on this tick
        # the drift of (17) from what the neighbours believe: the state at t_s, held or moved on
        x_ref, l_ref = self._own_reference(t)
        fire = self.trigger.decide(
            t, self.m_norm,
            x_ref - x_i, self.v_hat - v_i, a_i0,
            l_ref - lx, self.leader_hat[1] - lv, self.y, self.z, inp.may_broadcast)
        broadcast = None
        if fire:
            self.x_hat, self.v_hat = x_i.copy(), v_i.copy()
            self.leader_hat = (lx.copy(), lv.copy())
            self.y, self.z = self._formation_errors(linked, t, (x_i, v_i, lx, lv))  # at t_s
            own_share = self.sc.fusion.share == "own"
            share = p_s if own_share else fused
            broadcast = StateMessage(self.id, t, (float(x_i[0]), float(x_i[1])),
                                     (float(v_i[0]), float(v_i[1])),
                                     (float(share[0]), float(share[1])),
                                     self.trigger.events, self.seq,
                                     float(self.pf.spread if own_share else fused_spread))
            self.seq = (self.seq + 1) & 0xFF
            self._u_dirty = True

        if self.timer is not None:
            self.timer.mark("trigger")
        if self._own_current or self._u_dirty or self._hold_linear:
            if self._own_current:  # (35) with the robot's (and its leader's) state now, every tick
                y, z = self._formation_errors(linked, t, (x_i, v_i, lx, lv))
            elif fire:  # (35) on the last broadcast states: those just stored
                y, z = self.y, self.z
            else:  # the last broadcast states as the neighbours take them (the trigger's reference)
                y, z = self._formation_errors(linked, t, (x_ref, self.v_hat, l_ref, self.leader_hat[1]))
            self.u = consensus_control(y, z, self.alpha, self.beta, self.sc.consensus.u_max)
            self._u_dirty = False

        self.state = s
        tl, tr, clamped, non_finite = self.torques(self.u, s)
        if self.timer is not None:
            self.timer.mark("control")
        return TickOutput(
            t, (tl, tr), broadcast, True,
            hand=(float(x_i[0]), float(x_i[1])), hand_velocity=(float(v_i[0]), float(v_i[1])),
            estimate=(float(p_s[0]), float(p_s[1])), fused=(float(fused[0]), float(fused[1])),
            leader=None if self.leader is None else (float(lx[0]), float(lx[1])),
            g=self.trigger.g, u=(float(self.u[0]), float(self.u[1])),
            neighbours=len(linked), clamped=clamped, non_finite=non_finite)

    def torques(self, u, s) -> tuple[float, float, bool, bool]:
        """(5) then (6)-(7) for the hand acceleration ``u`` in state ``s``, clamped.

        Returns (tau_l, tau_r, clamped, non_finite); a non-finite result becomes
        (0, 0, True, True), and the failsafe stops the robot on it.
        """
        F, tau = force_torque(u, s.theta, s.nu, s.omega, self.model.mass, self.model.inertia,
                              self.model.hand_offset)  # (5)
        tl, tr = wheel_torques(F, tau, self.model)  # (6), (7)
        lim = self.model.wheel_torque_max
        if not (math.isfinite(tl) and math.isfinite(tr)):
            return 0.0, 0.0, True, True
        if abs(tl) > lim or abs(tr) > lim:
            return max(-lim, min(lim, tl)), max(-lim, min(lim, tr)), True, False
        return tl, tr, False, False

    def _own_reference(self, t: float):
        """Own position and the leader's as the neighbours take them from the last broadcast:
        held (``trigger.hold: zero``), or moved on with the broadcast velocities for at most
        ``trigger.horizon`` (``linear``)."""
        if not self._hold_linear or self.trigger.last_event is None:
            return self.x_hat, self.leader_hat[0]
        h = min(t - self.trigger.last_event, self._horizon)
        return self.x_hat + self.v_hat * h, self.leader_hat[0] + self.leader_hat[1] * h

    def _formation_errors(self, linked: list[NeighbourEntry], t: float, own):
        """y_i, z_i of (35) on the neighbours' last states (moved on with ``trigger.hold: linear``)
        and ``own`` = (x_i, v_i, x_0, v_0), the robot's and its leader's as the caller takes them."""
        if self._hold_linear:
            nb = []
            for n in linked:
                h = min(t - n.state_received, self._horizon)
                (px, py), vel = n.msg.position, n.msg.velocity
                nb.append(((px + vel[0] * h, py + vel[1] * h), vel, self.offsets[n.sender], 1.0))
        else:
            nb = [(n.msg.position, n.msg.velocity, self.offsets[n.sender], 1.0) for n in linked]
        x, v, lx, lv = own
        leader = (lx, lv, self.sc.leader.offset, 1.0) if self.informed else None
        return formation_errors(x, v, self.offset, nb, leader)
