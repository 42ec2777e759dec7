"""The event-triggered broadcast rule, eqs. (16)-(17), and the metric of (36).

Robot i broadcasts at t_{s+1} = inf{t > t_s : g_i(t) > 0} (16) with

    g_i(t) = ||M|| ||alpha e_xi + beta e_vi|| + a_i0 ||alpha e_xi0 + beta e_vi0||
             - gamma (||alpha y_i(t_s)|| + ||beta z_i(t_s)||)                      (17)

e_xi = x_i(t_s) - x_i(t) and e_vi = v_i(t_s) - v_i(t) are the drift of the robot's state
since its last broadcast, e_xi0, e_vi0 the same for the leader's state as the robot last
used it, and y_i, z_i the formation errors sum_j a_ij((x_j - d_j) - (x_i - d_i)) and
sum_j a_ij(v_j - v_i) (j = 0 the leader) computed from the last broadcast states at t_s.

Rule ``literal`` is (17) as written. Once the team has converged y_i, z_i -> 0, the
threshold vanishes and (17) fires at almost every step (25-60 % in docs/design.md's measurement);
rule ``floor`` subtracts a constant epsilon, a standard variant in the event-triggered
literature. Rule ``dynamic`` (the default) is the floor rule with the internal dynamic
variable of Girard 2015 ("Dynamic triggering mechanisms for event-triggered control",
IEEE TAC 60(7)):

    eta' = -lambda eta - g_i,      fire when theta g_i > eta                (Girard's (14)-(15))

integrated by explicit Euler over the sample times, with g_i taken after this tick's decision
(an event zeroes the drift). eta >= 0 stores the slack of the quiet periods, so the rule never
fires before the floor rule would. ``min_interval`` enforces a minimum inter-event time (a real
radio needs one), ``heartbeat`` a maximum one (neighbours time out otherwise).

What e_x is measured against (``trigger.hold``) is the caller's: RobotCore passes the drift
from the state at t_s held (``zero``) or moved on with its velocity (``linear``).
"""

from __future__ import annotations

import math

from qbot_runtime.config.scenario import TriggerSection


def _norm(v) -> float:
    return math.hypot(v[0], v[1])


def trigger_terms(m_norm: float, alpha: float, beta: float, gamma: float,
                  e_x, e_v, a_i0: float, e_x0, e_v0, y_i, z_i) -> tuple[float, float]:
    """The two sides of (17): (drift, threshold), g_i = drift - threshold."""
    drift = m_norm * _norm((alpha * e_x[0] + beta * e_v[0], alpha * e_x[1] + beta * e_v[1]))
    if a_i0:
        drift += a_i0 * _norm((alpha * e_x0[0] + beta * e_v0[0], alpha * e_x0[1] + beta * e_v0[1]))
    threshold = gamma * (alpha * _norm(y_i) + beta * _norm(z_i))
    return drift, threshold


def trigger_function(m_norm: float, alpha: float, beta: float, gamma: float,
                     e_x, e_v, a_i0: float, e_x0, e_v0, y_i, z_i, floor: float = 0.0) -> float:
    """g_i(t) of (17), minus ``floor`` (0 for the literal rule)."""
    drift, threshold = trigger_terms(m_norm, alpha, beta, gamma, e_x, e_v, a_i0, e_x0, e_v0, y_i, z_i)
    return drift - threshold - floor


class EventTrigger:
    """Decides, tick by tick, whether robot i broadcasts (16)."""

    def __init__(self, cfg: TriggerSection, alpha: float, beta: float):
        self.cfg = cfg
        self.alpha, self.beta = alpha, beta
        self.floor = cfg.floor if cfg.rule in ("floor", "dynamic") else 0.0
        self.dynamic = cfg.rule == "dynamic"
        self.eta = cfg.eta0  #: the internal variable of rule 'dynamic'
        self._t_prev: float | None = None
        self.last_event: float | None = None
        self.events = 0
        self.samples = 0
        self.g = 0.0

    def decide(self, t: float, m_norm: float, e_x, e_v, a_i0: float, e_x0, e_v0, y_i, z_i,
               allowed: bool = True) -> bool:
        """True when robot i must broadcast now. Every call counts as one sample of (36).

        ``allowed`` False (the failsafe holds the robot) computes g_i but fires nothing: no
        event is counted and t_s, the state at t_s, stay as they were.
        """
        self.samples += 1
        drift, threshold = trigger_terms(m_norm, self.alpha, self.beta, self.cfg.gamma,
                                         e_x, e_v, a_i0, e_x0, e_v0, y_i, z_i)
        self.g = g = drift - threshold - self.floor
        if self.dynamic:
            h = 0.0 if self._t_prev is None else t - self._t_prev
            self._t_prev = t
            cond = self.cfg.theta * g > self.eta
        else:
            cond = g > 0.0
        if self.last_event is None:
            fire = True  # the first tick announces the robot
        else:
            since = t - self.last_event
            fire = (cond and since >= self.cfg.min_interval - 1e-12) or (
                self.cfg.heartbeat > 0.0 and since >= self.cfg.heartbeat - 1e-12)
        fire = fire and allowed
        if fire:
            self.last_event = t
            self.events += 1
        if self.dynamic:
            # eta' = -lambda eta - g_i, with g_i after this tick's decision: an event zeroes the drift
            g_after = -threshold - self.floor if fire else g
            self.eta = max(0.0, self.eta - h * (self.cfg.decay * self.eta + g_after))
        return fire

    @property
    def frequency(self) -> float:
        """fre_i of (36) in percent: events / samples x 100."""
        return communication_frequency(self.events, self.samples)


def communication_frequency(events: int, samples: int) -> float:
    """Eq. (36): Event-Triggered Number / Total Sampling Number x 100 %."""
    return 100.0 * events / samples if samples else 0.0
