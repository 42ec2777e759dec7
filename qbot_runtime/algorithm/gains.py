"""Theorem 1, checked honestly, and what can be computed instead.

Theorem 1 asks, for a connected graph with at least one a_i0 != 0:

    beta > sqrt(alpha / u_min)          u_min = smallest eigenvalue of M + M^T
    gamma < sqrt(k_1 / 8)
    delta < (beta^2 u_min - alpha) / (2 beta^2),  delta = ||M|| sqrt(8 gamma^2 / (k_1 - 8 gamma^2))

k_1 of Lemma 1 is the minimum of eps^T (I_n (x) Q) eps over unit vectors with
Q = [[1, 1], [1, 1]]. Q is only positive semi-definite (eigenvalues 0 and 2), so k_1 = 0:
the condition on gamma cannot hold for any gamma > 0 and delta is undefined. The checker
says so, and reports what does have a meaning: the Lyapunov condition on beta, and the
eigenvalues of the closed loop (19) without trigger errors,

    d/dt (y, z) = [[0, I], [-alpha M, -beta M]] (y, z),

whose real parts must be negative.

The event rule (:func:`trigger_report`). With a floor epsilon > 0 the static rule cannot fire
before its drift has grown by epsilon, so its inter-event times are at least
epsilon / r_max, r_max a bound on the rate of growth of the own-state drift of (17):
||M|| (2 alpha v_max + beta u_max) (|d e_x / dt| <= 2 v_max with either hold, |d e_v / dt| <= u_max).
The leader's term has no such bound: v_0 of (32) jumps when the fused estimate does, so that
term can fire at the next tick. Rule ``dynamic`` (Girard 2015, "Dynamic triggering mechanisms
for event-triggered control", IEEE TAC 60(7), Theorem 1) fires when theta g_i > eta with
eta' = -lambda eta - g_i: eta stays >= 0, so it never fires before the floor rule would, and its
inter-event times are at least the floor rule's. In discrete time (explicit Euler on the tick
dt) eta stays >= 0 without the clamp when dt (lambda + 1/theta) <= 1. As the bound is usually
below one tick, ``qbot check-gains --measure`` also runs the scenario once and reports the
measured inter-event times.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from qbot_runtime.config.scenario import Scenario
from qbot_runtime.algorithm.graph import adjacency_by_range, leader_matrix, spectral_norm


@dataclass
class GainReport:
    adjacency: np.ndarray
    leader_links: np.ndarray
    M: np.ndarray
    m_norm: float
    u_min: float
    k1: float
    connected: bool
    beta_bound: float
    closed_loop_eigenvalues: np.ndarray
    conditions: list[tuple[str, bool | None, str]]  # (statement, holds or None = undefined, detail)


def _connected(a: np.ndarray) -> bool:
    n = len(a)
    seen = {0}
    todo = [0]
    while todo:
        i = todo.pop()
        for j in np.nonzero(a[i])[0]:
            if int(j) not in seen:
                seen.add(int(j))
                todo.append(int(j))
    return len(seen) == n


def check_gains(sc: Scenario) -> GainReport:
    """Evaluate Theorem 1 on the scenario's initial graph (robots within radio range)."""
    alpha, beta, gamma = sc.consensus.alpha, sc.consensus.beta, sc.trigger.gamma
    pos = np.array([r.position for r in sc.robots], float)
    a = adjacency_by_range(pos, sc.radio.range)
    b = np.array([1.0 if sc.informed(r.id) else 0.0 for r in sc.robots])
    M = leader_matrix(a, b)
    m_norm = spectral_norm(M)
    u_min = float(np.linalg.eigvalsh(M + M.T).min())
    Q = np.array([[1.0, 1.0], [1.0, 1.0]])
    k1 = float(max(0.0, np.linalg.eigvalsh(np.kron(np.eye(len(sc.robots)), Q)).min()))
    if k1 < 1e-12:
        k1 = 0.0
    connected = _connected(a)
    n = len(sc.robots)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-alpha * M, -beta * M]])
    eig = np.linalg.eigvals(A)
    beta_bound = math.sqrt(alpha / u_min) if u_min > 0 else math.inf
    conds: list[tuple[str, bool | None, str]] = []
    conds.append(("graph connected with at least one a_i0 != 0", bool(connected and b.any()),
                  f"connected: {connected}, robots hearing the leader: {[r.id for r in sc.robots if sc.informed(r.id)]}"))
    conds.append(("beta > sqrt(alpha / u_min)", bool(u_min > 0 and beta > beta_bound),
                  f"beta = {beta:g}, sqrt(alpha / u_min) = {beta_bound:.4g} (u_min = {u_min:.4g})"))
    gamma_bound = math.sqrt(k1 / 8.0)
    conds.append(("gamma < sqrt(k_1 / 8)", gamma < gamma_bound,
                  f"k_1 = {k1:g}: Q = [[1,1],[1,1]] is only semi-definite, so k_1 = 0 and no gamma > 0 satisfies it"
                  if k1 == 0 else f"gamma = {gamma:g}, bound {gamma_bound:.4g}"))
    if k1 > 8 * gamma * gamma:
        delta = m_norm * math.sqrt(8 * gamma**2 / (k1 - 8 * gamma**2))
        rhs = (beta**2 * u_min - alpha) / (2 * beta**2)
        conds.append(("delta < (beta^2 u_min - alpha) / (2 beta^2)", delta < rhs, f"delta = {delta:.4g}, bound {rhs:.4g}"))
    else:
        conds.append(("delta < (beta^2 u_min - alpha) / (2 beta^2)", None,
                      "undefined: delta needs k_1 > 8 gamma^2"))
    stable = bool(np.all(eig.real < -1e-12))
    conds.append(("closed loop (19) without trigger errors is stable", stable,
                  f"largest real part {eig.real.max():.4g}"))
    return GainReport(a, b, M, m_norm, u_min, k1, connected, beta_bound, eig, conds)


def trigger_report(sc: Scenario, m_norm: float) -> list[str]:
    """The event rule's parameters, its guaranteed minimum inter-event time and, for rule
    ``dynamic``, the discrete-time condition on theta and lambda (module docstring)."""
    tr, dt = sc.trigger, sc.sim.dt
    alpha, beta = sc.consensus.alpha, sc.consensus.beta
    lines = ["", f"event rule (16)-(17): {tr.rule}, hold {tr.hold}"
             + (f" (horizon {tr.horizon:g} s)" if tr.hold == "linear" else "")
             + f", own state in (35): {sc.consensus.own_state}"]
    if tr.rule == "literal":
        lines.append("  no floor: once the formation has converged the threshold of (17) vanishes and nothing "
                     "bounds the inter-event time away from one tick")
    else:
        rate = m_norm * (2 * alpha * sc.robot_model.v_max + beta * sc.consensus.u_max)
        tau = tr.floor / rate if rate > 0 else math.inf
        lines.append(f"  epsilon = {tr.floor:g}: own-state drift grows at most {rate:.4g}/s "
                     f"(||M|| (2 alpha v_max + beta u_max)), so at least {tau * 1e3:.3g} ms between events "
                     f"{'(below one tick of ' + format(dt * 1e3, 'g') + ' ms: no guarantee beyond the tick)' if tau < dt else ''}".rstrip())
        lines.append("  the leader's term of (17) has no bound: v_0 of (32) jumps with the estimate")
    if tr.rule == "dynamic":
        step = dt * (tr.decay + 1.0 / tr.theta)
        lines.append(f"  dynamic (Girard 2015): theta = {tr.theta:g} s, lambda = {tr.decay:g} 1/s, eta0 = {tr.eta0:g}; "
                     f"never fires before the floor rule would")
        lines.append(f"  [{'holds' if step <= 1 else 'FAILS':>9}] dt (lambda + 1/theta) <= 1 (eta >= 0 in discrete time): "
                     f"{step:.4g}")
    if tr.min_interval > 0:
        lines.append(f"  trigger.min_interval = {tr.min_interval:g} s is a floor on every inter-event time")
    return lines


def format_report(sc: Scenario, rep: GainReport) -> str:
    np.set_printoptions(precision=4, suppress=True)
    mark = {True: "holds", False: "FAILS", None: "undefined"}
    lines = [f"{sc.name}: alpha = {sc.consensus.alpha:g}, beta = {sc.consensus.beta:g}, gamma = {sc.trigger.gamma:g}",
             f"graph at the initial positions (range {sc.radio.range:g} m), robots {[r.id for r in sc.robots]}",
             "M = L + diag(a_i0) =", str(rep.M),
             f"||M|| = {rep.m_norm:.4g}   u_min = lambda_min(M + M^T) = {rep.u_min:.4g}   k_1 = {rep.k1:g}",
             "", "Theorem 1:"]
    for statement, holds, detail in rep.conditions:
        lines.append(f"  [{mark[holds]:>9}] {statement}: {detail}")
    ev = sorted(rep.closed_loop_eigenvalues, key=lambda z: (z.real, z.imag))
    lines += ["", "closed-loop eigenvalues of (19) without trigger errors (per axis):",
              "  " + ", ".join(f"{z.real:.4g}{z.imag:+.4g}j" if abs(z.imag) > 1e-12 else f"{z.real:.4g}" for z in ev)]
    if rep.k1 == 0:
        lines += ["", "Theorem 1 cannot be applied as written (k_1 = 0); stability here rests on the",
                  "beta condition and the closed-loop eigenvalues, and Zeno-freedom on the observed",
                  "inter-event times (`qbot check-gains --measure`, `qbot sim --json`) and trigger.min_interval."]
    lines += trigger_report(sc, rep.m_norm)
    return "\n".join(lines)
