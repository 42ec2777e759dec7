"""Compiled kernels of the batch world: one tick of every robot, as loops over arrays.

:class:`~sim_backend.batch.batch_world.BatchWorld` keeps the whole team in arrays over robots
(index ``i`` in scenario order) and, for what a robot knows of the others, over
(receiver ``r``, sender ``s``) pairs. Each kernel below is one phase of
:meth:`qbot_runtime.algorithm.robot.RobotCore.step` for all robots at once, compiled by numba, so a
tick costs a fixed handful of calls whatever the team size.

The kernels restate World's arithmetic operation by operation, in the same order and with
the same C math library (numba's ``math.cos``, ``sin``, ``atan2`` are libm's, as Python's
are), so BatchWorld's numbers are World's bit for bit with two exceptions, both only ever
visible at a threshold: numba's ``math.hypot`` is libm's ``hypot`` (as ``np.hypot``) while
:mod:`qbot_runtime.algorithm.event_trigger` and the range checks use Python's own ``math.hypot``
(the two differ by one ulp in about 0.6 % of the calls), and range tests are made on squared
distances except within a relative 1e-12 of the range, where ``hypot`` decides.

Phases (``RobotCore.step`` order)::

    receive   deliveries of this tick -> neighbour table (last state, seq, loss, expiry)
    sense     body -> pose -> x_i, v_i (3), (4) and the wheel round trip of the encoders
    pf_*      readings; (11)-(14) for every robot: distances, log-weights, shift, moments
    relate    linked sets, fusion (15), virtual leader (32), (8), view-change flags
    act       trigger (16)-(17), broadcast, (35), torques (5)-(7), range mask, dynamics (1)

The particle filters are :func:`qbot_runtime.algorithm.pf_kernels.weigh_row`, the very row code of
World's filters (with :mod:`qbot_runtime.algorithm.vmath`'s vectorised ``log`` and ``exp``), one row
per robot, shared over threads by :mod:`.row_threads` (``pf_rows``).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math
from collections import namedtuple

import numba
import numpy as np

from qbot_runtime.algorithm import pf_kernels as PK
from qbot_runtime.algorithm import vmath
from qbot_runtime.algorithm.jit_cache import bind_to_inlined

from sim_backend.batch import row_threads
from sim_backend.batch.row_threads import claim, finish, row_done

_jit = numba.njit(cache=True, fastmath=False, nogil=True)

# -- parameter vector layout (scalar parameters of ``relate`` and ``act``) -----------------------
P_DT, P_L, P_MASS, P_J, P_WR, P_AXLE, P_JW, P_VMAX, P_OMAX, P_TMAX = range(10)
P_ALPHA, P_BETA, P_GAMMA, P_FLOOR, P_MIN_INT, P_HEART, P_UMAX = range(10, 17)
P_GAIN, P_LVMAX, P_RANGE, P_TIMEOUT = range(17, 21)
P_DYNAMIC, P_THETA, P_DECAY, P_LINEAR, P_HORIZON, P_OWN_NOW, P_BY_SPREAD, P_MIN_SPREAD, P_GATE = range(21, 30)
N_PARAMS = 30

# -- the bundles the kernels take (named, so two arrays of one type cannot be swapped) -----------
#: what every robot of the scenario is configured with
Team = namedtuple("Team", "prm order offsets informed leader_offset include_self share_own")
#: what each robot knows of the others, (receiver, sender) pairs
Tables = namedtuple("Tables", "have rpos rvel rest rspread rseq rtime rstate_t lost received counts linked m_linked "
                              "view_changed view_adj budget moved")
#: the robots' own state, one row per robot
Robots = namedtuple("Robots", "body tau state hand hvel p_s fused leader_init lx lv u_linked xhat vhat lhx "
                              "lhv yz u dirty started last_event events g seq fire sendable m_norm eta eta_t spread fused_spread left_out")
#: packets as the receivers decode them: this tick's broadcasts, or the ones due for delivery
Packets = namedtuple("Packets", "mask pos vel est spread seq")

#: relative band around the range inside which the exact ``hypot`` test decides
_BAND = 1e-12


@numba.njit(inline="always")
def _within(dx, dy, rng, rng2):
    """hypot(dx, dy) < rng, on squared distances away from the boundary."""
    d2 = dx * dx + dy * dy
    if d2 < rng2 * (1.0 - _BAND):
        return True
    if d2 > rng2 * (1.0 + _BAND):
        return False
    return math.hypot(dx, dy) < rng


@numba.njit(inline="always")
def _near_boundary(dx, dy, rng2):
    d2 = dx * dx + dy * dy
    return abs(d2 - rng2) <= rng2 * _BAND


# -- signal sensor --------------------------------------------------------------------------------
# The sensor of World squares with Python's ``**``, i.e. C ``pow(x, 2.0)``, which is not always
# x * x; numba and LLVM would turn ``x ** 2`` into a multiply, so libm's pow is called through
# ctypes. A ctypes pointer cannot be cached on disk: this one small kernel compiles per process.
_libm = ctypes.CDLL(ctypes.util.find_library("m") or "libm.so.6")
_cpow = _libm.pow
_cpow.restype = ctypes.c_double
_cpow.argtypes = [ctypes.c_double, ctypes.c_double]


@numba.njit(nogil=True)
def sensor_d2(hand, sx, sy, min_d2, out):
    """max((hx - sx)**2 + (hy - sy)**2, d_min^2) for every hand (``**`` as Python's: C pow)."""
    for i in range(hand.shape[0]):
        d2 = _cpow(hand[i, 0] - sx, 2.0) + _cpow(hand[i, 1] - sy, 2.0)
        out[i] = d2 if d2 >= min_d2 else min_d2


# -- particle filter (11)-(14): qbot_runtime.algorithm.pf_kernels' fused row, every robot at once ---------
@_jit
def pf_readings(hand, log_d2_sensor, sensor_noise, offset, half_slope, readings, active):
    """The readings o_r = f + sqrt(R) rand (``sensor_noise`` already scaled), and which robots
    update: a finite reading taken at a finite hand."""
    for i in range(hand.shape[0]):
        reading = (offset - half_slope * log_d2_sensor[i]) + sensor_noise[i]
        readings[i] = reading
        active[i] = math.isfinite(reading) and math.isfinite(hand[i, 0]) and math.isfinite(hand[i, 1])


@numba.njit(**PK._FUSED)
def pf_rows(ctrl, helper, P, hand, noise, draw, fns, states, scale, readings, active, offset, half_slope,
            min_d2, inv2r, log_w, weights, ess_min, sums, estimate, code, counted, keys, drawn):
    """(11)-(14) for every active robot, the rows shared by :class:`.row_threads.RowThreads`.

    Row i is :func:`qbot_runtime.algorithm.pf_kernels.weigh_row` of robot i's filter (with ``draw``,
    its noise row first drawn from its own generator, ``fns[i]``, ``states[i]``): the same
    bits as RobotCore's filter, whichever thread computes it. Then per robot ``code``:
    0 = estimate (14) in expectation, Ex/S, Ey/S, written to ``estimate``; 1 = ESS = S^2/Q
    fell below ``ess_min``: resample; 2 = degenerate weights: start again; -1 = no update.
    ``sums[i]`` = (S, Q, Ex, Ey, Er). With ``counted`` (``particle_filter.draws: counter``,
    uniform noise) row i's rand term is draws ``drawn[i]`` .. ``drawn[i] + N - 1`` of robot
    i's counter stream ``keys[i]``, computed in the weighing loop, and ``drawn[i]`` moves on.
    """
    n = log_w.shape[0]
    i = claim(ctrl, n, helper)
    while i >= 0:
        _pf_row(i, P, hand, noise, draw, fns, states, scale, readings, active, offset, half_slope,
                min_d2, inv2r, log_w, weights, ess_min, sums, estimate, code, counted, keys, drawn)
        row_done(ctrl)
        i = claim(ctrl, n, helper)
    finish(ctrl, n, helper)


@numba.njit(inline="always")
def _pf_row(i, P, hand, noise, draw, fns, states, scale, readings, active, offset, half_slope, min_d2,
            inv2r, log_w, weights, ess_min, sums, estimate, code, counted, keys, drawn):
    if not active[i]:
        code[i] = -1
        return
    if counted:  # ParticleFilter's counter kernel, the uniforms of (11) in its loop
        base = drawn[i]
        drawn[i] = base + np.uint64(log_w.shape[1])
        peak, s, q, ex, ey, er = PK.weigh_row_counter(P[i, 0], P[i, 1], hand[i, 0], hand[i, 1], keys[i], base,
                                                      scale, readings[i], offset, half_slope, min_d2, inv2r,
                                                      log_w[i], weights[i])
    else:
        if draw:
            PK.draw_uniform(fns[i], states[i], noise[i])
        peak, s, q, ex, ey, er = PK.weigh_row(P[i, 0], P[i, 1], hand[i, 0], hand[i, 1], noise[i], scale,
                                              readings[i], offset, half_slope, min_d2, inv2r, log_w[i], weights[i])
    if not math.isfinite(peak):
        code[i] = 2
        return
    sums[i, 0] = s
    sums[i, 1] = q
    sums[i, 2] = ex
    sums[i, 3] = ey
    sums[i, 4] = er
    if not (s > 0.0 and math.isfinite(s)):
        code[i] = 2
    elif s * s / q < ess_min:
        code[i] = 1
    else:
        code[i] = 0
        estimate[i, 0] = ex / s
        estimate[i, 1] = ey / s


# -- neighbour table ------------------------------------------------------------------------------
@_jit
def receive(now, inbox, tab, rob, track, timeout, rng):
    """Deliver the frames of ``mask[s, r]`` and expire silent neighbours.

    The rules of :class:`qbot_runtime.comm.neighbour_table.NeighbourTable`: a first frame (or one
    after the entry timed out) creates the entry; otherwise step = (seq - last) mod 256 is a
    duplicate (0), a resync after a long silence (>= 128: stored, losses unknown; deliveries are
    never reordered here) or a newer state with step - 1 losses.

    For ||M||, ``view_adj[r, j, k]`` says whether j and k are within range as r last heard
    them, kept for the pairs of robots in r's view (``m_linked[r]``, its linked set of the
    last tick); a flip, or a pair on the range boundary, flags ``view_changed[r]`` (only
    with ``track``: ||M|| not fixed by the scenario). The pairs are not recomputed at every
    delivery: ``budget[r]`` is the smallest |d_jk - range| over r's view at its last full
    evaluation and ``moved[r]`` the path the view's positions have made since, and as no
    pair distance can have changed by more than ``moved[r]``, the view is evaluated again
    (:func:`_evaluate_view`) only once ``moved[r]`` reaches ``budget[r]``. ``counts`` gets
    (expired, duplicates, resyncs) added.
    """
    mask, m_pos, m_vel, m_est, m_seq = inbox.mask, inbox.pos, inbox.vel, inbox.est, inbox.seq
    have, rpos, rvel, rest, rseq, rtime, lost = tab.have, tab.rpos, tab.rvel, tab.rest, tab.rseq, tab.rtime, tab.lost
    received, counts, dirty = tab.received, tab.counts, rob.dirty
    view_changed, view_adj, m_linked, budget, moved = (tab.view_changed, tab.view_adj, tab.m_linked,
                                                       tab.budget, tab.moved)
    n = have.shape[0]
    members = np.empty(n, np.int64)
    for s in range(n):
        for r in range(n):
            if not mask[s, r]:
                continue
            received[r] += 1
            if have[r, s] and timeout > 0.0 and now - rtime[r, s] > timeout:
                have[r, s] = False
                counts[0] += 1
            store = False
            if not have[r, s]:
                have[r, s] = True
                lost[r, s] = 0
                store = True
                view_changed[r] = True
            else:
                step = (m_seq[s] - rseq[r, s]) % 256
                if step == 0:
                    counts[1] += 1
                    rtime[r, s] = now
                elif step >= 128:
                    # constant latency: every delivery is newer than the stored state, so a
                    # jump of 128 or more is a resync after a long silence (NeighbourTable)
                    counts[2] += 1
                    store = True
                else:
                    lost[r, s] += step - 1
                    store = True
            if not store:
                continue
            p0 = m_pos[s, 0]
            p1 = m_pos[s, 1]
            if track and m_linked[r, s]:
                dx = p0 - rpos[r, s, 0]
                dy = p1 - rpos[r, s, 1]
                moved[r] += math.sqrt(dx * dx + dy * dy)  # a bound: no need for hypot's last bit
            rpos[r, s, 0] = p0
            rpos[r, s, 1] = p1
            rvel[r, s, 0] = m_vel[s, 0]
            rvel[r, s, 1] = m_vel[s, 1]
            rest[r, s, 0] = m_est[s, 0]
            rest[r, s, 1] = m_est[s, 1]
            tab.rspread[r, s] = inbox.spread[s]
            rseq[r, s] = m_seq[s]
            rtime[r, s] = now
            tab.rstate_t[r, s] = now  # the state's own receive time (a duplicate refreshes rtime only)
            dirty[r] = True
            if track and m_linked[r, s] and moved[r] >= budget[r]:
                if _evaluate_view(r, m_linked, rpos, view_adj, rng, budget, members):
                    view_changed[r] = True
                moved[r] = 0.0
    if timeout > 0.0:
        for r in range(n):
            for s in range(n):
                if have[r, s] and now - rtime[r, s] > timeout:
                    have[r, s] = False
                    dirty[r] = True
                    view_changed[r] = True
                    counts[0] += 1


#: the budget is kept this far below the smallest slack (rounding of the distances)
_SLACK_MARGIN = 1e-9


@numba.njit(inline="always")
def _evaluate_view(r, m_linked, rpos, view_adj, rng, budget, members):
    """Every pair of r's view against the range; True if one flipped or sits on the boundary.

    Sets ``budget[r]`` to the smallest |d_jk - range| of the view, less a margin.
    ``members`` is scratch of length n.
    """
    n = m_linked.shape[0]
    v = 0
    for j in range(n):
        if m_linked[r, j]:
            members[v] = j
            v += 1
    rng2 = rng * rng
    lo2 = rng2 * (1.0 - _BAND)
    hi2 = rng2 * (1.0 + _BAND)
    changed = False
    slack = math.inf
    for a_ in range(v):
        j = members[a_]
        xj = rpos[r, j, 0]
        yj = rpos[r, j, 1]
        for b_ in range(a_ + 1, v):
            k = members[b_]
            dx = xj - rpos[r, k, 0]
            dy = yj - rpos[r, k, 1]
            d2 = dx * dx + dy * dy
            if lo2 <= d2 <= hi2:
                a = math.hypot(dx, dy) < rng
                changed = True
            else:
                a = d2 < rng2
            if a != view_adj[r, j, k]:
                view_adj[r, j, k] = a
                view_adj[r, k, j] = a
                changed = True
            slack = min(slack, abs(math.sqrt(d2) - rng))
    budget[r] = slack - _SLACK_MARGIN
    return changed


@_jit
def view_keys(rows, linked, view_adj, informed, order, out):
    """A byte key per robot in ``rows`` that fixes the matrix M of its view of the graph.

    Bits: a_i0 of the robot, its linked row, then a_jk of every pair j < k (by id) of linked
    robots from their received positions. Robots with equal keys have equal M (the robot
    itself comes first, adjacent to every linked robot), so the keys index a shared cache.
    """
    n = linked.shape[0]
    for c in range(rows.shape[0]):
        i = rows[c]
        key = out[c]
        key[:] = 0
        if informed[i]:
            key[0] |= 1
        bit = 1
        for j in range(n):
            if linked[i, j]:
                key[bit >> 3] |= np.uint8(1 << (bit & 7))
            bit += 1
        for jj in range(n):
            j = order[jj]
            if not linked[i, j]:
                continue
            for kk in range(jj + 1, n):
                k = order[kk]
                if linked[i, k]:
                    if view_adj[i, j, k]:
                        key[bit >> 3] |= np.uint8(1 << (bit & 7))
                    bit += 1


@_jit
def view_matrix(i, linked, view_adj, informed, order, out):
    """M = L + diag(a_i0) of robot i's view into ``out[:k, :k]``; returns k.

    The matrix RobotCore._m_norm builds with ``leader_matrix``: the robot itself first,
    adjacent to every linked robot, then the linked robots by id with a_jk as i heard their
    positions; the degrees are sums of ones, so the entries are the same floats.
    """
    n = linked.shape[0]
    lk = np.empty(n, np.int64)  # the linked robots, by id
    v = 0
    for jj in range(n):
        if linked[i, order[jj]]:
            lk[v] = order[jj]
            v += 1
    k = v + 1
    out[0, 0] = float(v) + (1.0 if informed[i] else 0.0)
    for r in range(1, k):
        out[0, r] = -1.0
        out[r, 0] = -1.0
        deg = 1.0
        for c in range(1, k):
            if c != r:
                a = view_adj[i, lk[r - 1], lk[c - 1]]
                out[r, c] = -1.0 if a else 0.0
                deg += 1.0 if a else 0.0
        out[r, r] = deg + (1.0 if informed[lk[r - 1]] else 0.0)
    return k


# -- state estimate -------------------------------------------------------------------------------
@_jit
def sense(body, prm, state, hand, hvel):
    """Direct estimator on a perfect mocap and the wheel encoders, then (3), (4).

    ``state[i] = (theta, nu, omega)`` with nu, omega from the wheel speeds the base reports
    (``kinematics.wheel_speeds`` then ``body_from_wheel_speeds``, a round trip that is not
    exact in floating point).
    """
    L = prm[P_L]
    axle = prm[P_AXLE]
    wr = prm[P_WR]
    for i in range(body.shape[0]):
        x = body[i, 0]
        y = body[i, 1]
        th = body[i, 2]
        nu = body[i, 3]
        om = body[i, 4]
        half = 0.5 * axle * om
        wl = (nu - half) / wr
        wrr = (nu + half) / wr
        vl = wl * wr
        vr = wrr * wr
        nu_e = 0.5 * (vl + vr)
        om_e = (vr - vl) / axle
        state[i, 0] = th
        state[i, 1] = nu_e
        state[i, 2] = om_e
        c = math.cos(th)
        s = math.sin(th)
        hand[i, 0] = x + L * c
        hand[i, 1] = y + L * s
        hvel[i, 0] = c * nu_e - L * s * om_e
        hvel[i, 1] = s * nu_e + L * c * om_e


@numba.njit(inline="always")
def refresh_view(i, linked, m_linked, rpos, view_adj, rng, rng2, budget):
    """Pairs of robot i's view for the robots that joined its linked set this tick; a join
    spends the view's slack budget, so the next delivery evaluates the whole view again."""
    n = linked.shape[0]
    for j in range(n):
        if not linked[i, j] or m_linked[i, j]:
            continue
        budget[i] = -1.0
        for k in range(n):
            if k != j and linked[i, k]:
                a = _within(rpos[i, j, 0] - rpos[i, k, 0], rpos[i, j, 1] - rpos[i, k, 1], rng, rng2)
                view_adj[i, j, k] = a
                view_adj[i, k, j] = a


# -- linked sets, fusion, leader ------------------------------------------------------------------
@numba.njit(inline="always")
def _active_sums(px, py, w, active, nr):
    """fusion._active_sums: sum w, sum w x, sum w y over the active rows 0 .. nr - 1, in order."""
    tw = 0.0
    sx = 0.0
    sy = 0.0
    for j in range(nr):
        if active[j]:
            tw += w[j]
            sx += w[j] * px[j]
            sy += w[j] * py[j]
    return tw, sx, sy


@numba.njit(inline="always")
def _gated_fusion(px, py, w, active, nr, gate):
    """fusion.fuse_by_spread on rows 0 .. nr - 1: the worst row left out while it is gated away
    from the others (at least three rows), then the weighted mean; returns (x, y, sum w)."""
    for j in range(nr):
        active[j] = True
    left = nr
    g2 = gate * gate
    while gate > 0.0 and left >= 3:
        tw, sx, sy = _active_sums(px, py, w, active, nr)
        worst = -1
        worst_r = 1.0
        for j in range(nr):
            if active[j]:
                wo = tw - w[j]
                dx = px[j] - (sx - w[j] * px[j]) / wo
                dy = py[j] - (sy - w[j] * py[j]) / wo
                r = (dx * dx + dy * dy) / (g2 * (1.0 / w[j] + 1.0 / wo))
                if r > worst_r:
                    worst = j
                    worst_r = r
        if worst < 0:
            break
        active[worst] = False
        left -= 1
    tw, sx, sy = _active_sums(px, py, w, active, nr)
    return sx / tw, sy / tw, tw


@_jit
def relate(team, tab, rob, track):
    """a_ij, (15) over the robots heard within range, (32) + (8) for the informed robots."""
    hand, p_s, fused, leader_init, lx, lv = rob.hand, rob.p_s, rob.fused, rob.leader_init, rob.lx, rob.lv
    u_linked, dirty = rob.u_linked, rob.dirty
    have, rpos, rest, linked, m_linked = tab.have, tab.rpos, tab.rest, tab.linked, tab.m_linked
    rspread, fused_spread, left_out = tab.rspread, rob.fused_spread, rob.left_out
    view_changed, view_adj, budget = tab.view_changed, tab.view_adj, tab.budget
    order, informed, offsets, leader_offset = team.order, team.informed, team.offsets, team.leader_offset
    include_self, prm = team.include_self, team.prm
    n = hand.shape[0]
    rx = np.empty(n + 1)  # the rows of the gated fusion: estimates and weights
    ry = np.empty(n + 1)
    rw = np.empty(n + 1)
    act_row = np.empty(n + 1, np.bool_)
    lk = np.empty(n, np.int64)  # robot i's linked robots, by id
    rng = prm[P_RANGE]
    rng2 = rng * rng
    dt = prm[P_DT]
    gain = prm[P_GAIN]
    vmax = prm[P_LVMAX]
    for i in range(n):
        xi = hand[i, 0]
        yi = hand[i, 1]
        count = 0
        for jj in range(n):  # by id, so the loops below go over lk alone
            j = order[jj]
            a = False
            if have[i, j]:
                a = _within(rpos[i, j, 0] - xi, rpos[i, j, 1] - yi, rng, rng2)
            linked[i, j] = a
            if a:
                lk[count] = j
                count += 1
            if a != m_linked[i, j]:
                view_changed[i] = True
            if a != u_linked[i, j]:  # who it is linked to changed: (35) again (RobotCore)
                u_linked[i, j] = a
                dirty[i] = True
        if track and view_changed[i]:
            refresh_view(i, linked, m_linked, rpos, view_adj, rng, rng2, budget)
        # (15): [p_s] + linked estimates (by sender id); own estimate when alone
        by_spread = prm[P_BY_SPREAD] != 0.0
        if by_spread:  # a spread not sent (0) anywhere: equal weights, as fusion.fuse_by_spread
            for c in range(count):
                if not rspread[i, lk[c]] > 0.0:
                    by_spread = False
        if by_spread:  # fusion.fuse_by_spread: w = 1 / max(s, s_min)^2, in row order, gated
            smin = prm[P_MIN_SPREAD]
            nr = 0
            with_own = include_self or count == 0
            if with_own:
                v = rob.spread[i] if rob.spread[i] > smin else smin
                rx[0] = p_s[i, 0]
                ry[0] = p_s[i, 1]
                rw[0] = 1.0 / (v * v)
                nr = 1
            for c in range(count):
                j = lk[c]
                v = rspread[i, j] if rspread[i, j] > smin else smin
                rx[nr] = rest[i, j, 0]
                ry[nr] = rest[i, j, 1]
                rw[nr] = 1.0 / (v * v)
                nr += 1
            fx, fy, tw = _gated_fusion(rx, ry, rw, act_row, nr, prm[P_GATE])
            fused[i, 0] = fx
            fused[i, 1] = fy
            fused_spread[i] = 1.0 / math.sqrt(tw)
            # the detector: ticks in a row in which the team left the own estimate out
            if with_own and not act_row[0]:
                left_out[i] += 1
            else:
                left_out[i] = 0
        else:  # (15) as printed: the mean
            k = 0
            fx = 0.0
            fy = 0.0
            if include_self or count == 0:
                fx = p_s[i, 0]
                fy = p_s[i, 1]
                k = 1
            for c in range(count):
                j = lk[c]
                if k == 0:
                    fx = rest[i, j, 0]
                    fy = rest[i, j, 1]
                else:
                    fx += rest[i, j, 0]
                    fy += rest[i, j, 1]
                k += 1
            fused[i, 0] = fx / k
            fused[i, 1] = fy / k
            fused_spread[i] = rob.spread[i]
        if informed[i]:
            if not leader_init[i]:  # x_0(0): where the formation puts the leader
                lx[i, 0] = (xi - offsets[i, 0]) + leader_offset[0]
                lx[i, 1] = (yi - offsets[i, 1]) + leader_offset[1]
                lv[i, 0] = 0.0
                lv[i, 1] = 0.0
                leader_init[i] = True
            tx = fused[i, 0]
            ty = fused[i, 1]
            if math.isfinite(tx) and math.isfinite(ty):
                vx = gain * (tx - lx[i, 0])  # (32)
                vy = gain * (ty - lx[i, 1])
                speed = math.hypot(vx, vy)
                if speed > vmax:
                    f = vmax / speed
                    vx *= f
                    vy *= f
                lv[i, 0] = vx
                lv[i, 1] = vy
                lx[i, 0] = lx[i, 0] + vx * dt  # (8)
                lx[i, 1] = lx[i, 1] + vy * dt


# -- trigger, consensus, torques, dynamics --------------------------------------------------------
@numba.njit(inline="always")
def _formation(i, t, linked, rpos, rvel, rstate_t, linear, horizon, order, offsets, informed,
               x0, x1, v0, v1, l0, l1, m0, m1, leader_offset, out):
    """y_i, z_i of consensus.formation_errors (neighbours by id, then the leader): the
    neighbours' last states (moved on for min(t - received, horizon) when ``linear``), the
    robot's own (x0, x1, v0, v1) and its leader's (l0, l1, m0, m1) as the caller takes them."""
    y0 = 0.0
    y1 = 0.0
    z0 = 0.0
    z1 = 0.0
    ox = x0 - offsets[i, 0]
    oy = x1 - offsets[i, 1]
    n = linked.shape[0]
    for jj in range(n):
        j = order[jj]
        if linked[i, j]:
            p0 = rpos[i, j, 0]
            p1 = rpos[i, j, 1]
            if linear:
                h = min(t - rstate_t[i, j], horizon)
                p0 = p0 + rvel[i, j, 0] * h
                p1 = p1 + rvel[i, j, 1] * h
            y0 += 1.0 * ((p0 - offsets[j, 0]) - ox)
            y1 += 1.0 * ((p1 - offsets[j, 1]) - oy)
            z0 += 1.0 * (rvel[i, j, 0] - v0)
            z1 += 1.0 * (rvel[i, j, 1] - v1)
    if informed[i]:
        y0 += 1.0 * ((l0 - leader_offset[0]) - ox)
        y1 += 1.0 * ((l1 - leader_offset[1]) - oy)
        z0 += 1.0 * (m0 - v0)
        z1 += 1.0 * (m1 - v1)
    out[0] = y0
    out[1] = y1
    out[2] = z0
    out[3] = z1


@_jit
def act(t, team, tab, rob, out):
    """(16)-(17), the broadcast, (35), (5)-(7) with clamping, the range mask, then (1).

    On return ``fire[i]`` says robot i broadcast, ``sendable[i]`` that its packet could be
    encoded (finite, velocity within int16 mm/s), ``m_*`` hold the packet as the receivers
    decode it (float32 positions and estimates, mm/s velocities) and ``tx_mask[s, r]`` the
    receivers within range of each sender at this tick.
    """
    prm, order, offsets, informed = team.prm, team.order, team.offsets, team.informed
    leader_offset, share_own = team.leader_offset, team.share_own
    linked, rpos, rvel = tab.linked, tab.rpos, tab.rvel
    m_norm, hand, hvel, state, p_s, fused = rob.m_norm, rob.hand, rob.hvel, rob.state, rob.p_s, rob.fused
    lx, lv, xhat, vhat, lhx, lhv, yz, u = rob.lx, rob.lv, rob.xhat, rob.vhat, rob.lhx, rob.lhv, rob.yz, rob.u
    dirty, started, last_event, events, g, seq = rob.dirty, rob.started, rob.last_event, rob.events, rob.g, rob.seq
    eta, eta_t = rob.eta, rob.eta_t
    fire, sendable, body, tau = rob.fire, rob.sendable, rob.body, rob.tau
    m_pos, m_vel, m_est, m_seq, tx_mask = out.pos, out.vel, out.est, out.seq, out.mask
    n = hand.shape[0]
    L = prm[P_L]
    mass = prm[P_MASS]
    J = prm[P_J]
    wr = prm[P_WR]
    axle = prm[P_AXLE]
    Jw = prm[P_JW]
    alpha = prm[P_ALPHA]
    beta = prm[P_BETA]
    gamma = prm[P_GAMMA]
    floor = prm[P_FLOOR]
    dynamic = prm[P_DYNAMIC] != 0.0
    linear = prm[P_LINEAR] != 0.0
    horizon = prm[P_HORIZON]
    own_current = prm[P_OWN_NOW] != 0.0
    rstate_t = tab.rstate_t
    theta = prm[P_THETA]
    decay = prm[P_DECAY]
    rng = prm[P_RANGE]
    rng2 = rng * rng
    tmp = np.empty(4)
    for i in range(n):
        xi0 = hand[i, 0]
        xi1 = hand[i, 1]
        vi0 = hvel[i, 0]
        vi1 = hvel[i, 1]
        lx0 = lx[i, 0] if informed[i] else 0.0
        lx1 = lx[i, 1] if informed[i] else 0.0
        lv0 = lv[i, 0] if informed[i] else 0.0
        lv1 = lv[i, 1] if informed[i] else 0.0
        # (17): drift of the own state since t_s, of the leader's, against the threshold; the
        # states at t_s as the neighbours take them (moved on with hold 'linear', as RobotCore)
        rx0 = xhat[i, 0]
        rx1 = xhat[i, 1]
        rl0 = lhx[i, 0]
        rl1 = lhx[i, 1]
        if linear and started[i]:
            h = min(t - last_event[i], horizon)
            rx0 = xhat[i, 0] + vhat[i, 0] * h
            rx1 = xhat[i, 1] + vhat[i, 1] * h
            rl0 = lhx[i, 0] + lhv[i, 0] * h
            rl1 = lhx[i, 1] + lhv[i, 1] * h
        ex0 = rx0 - xi0
        ex1 = rx1 - xi1
        ev0 = vhat[i, 0] - vi0
        ev1 = vhat[i, 1] - vi1
        drift = m_norm[i] * math.hypot(alpha * ex0 + beta * ev0, alpha * ex1 + beta * ev1)
        if informed[i]:
            e0 = rl0 - lx0
            e1 = rl1 - lx1
            f0 = lhv[i, 0] - lv0
            f1 = lhv[i, 1] - lv1
            drift += 1.0 * math.hypot(alpha * e0 + beta * f0, alpha * e1 + beta * f1)
        threshold = gamma * (alpha * math.hypot(yz[i, 0], yz[i, 1]) + beta * math.hypot(yz[i, 2], yz[i, 3]))
        gi = drift - threshold - floor
        g[i] = gi
        # (16), the dynamic rule firing when theta g_i > eta
        cond = theta * gi > eta[i] if dynamic else gi > 0.0
        h = t - eta_t[i] if started[i] else 0.0  # as EventTrigger: the time since the last sample
        eta_t[i] = t
        if not started[i]:
            f = True  # the first tick announces the robot
            started[i] = True
        else:
            since = t - last_event[i]
            f = (cond and since >= prm[P_MIN_INT] - 1e-12) or (
                prm[P_HEART] > 0.0 and since >= prm[P_HEART] - 1e-12)
        fire[i] = f
        if dynamic:  # eta' = -lambda eta - g_i, g_i after the decision (an event zeroes the drift)
            g_after = -threshold - floor if f else gi
            eta[i] = max(0.0, eta[i] - h * (decay * eta[i] + g_after))
        sendable[i] = False
        if f:
            last_event[i] = t
            events[i] += 1
            xhat[i, 0] = xi0
            xhat[i, 1] = xi1
            vhat[i, 0] = vi0
            vhat[i, 1] = vi1
            lhx[i, 0] = lx0
            lhx[i, 1] = lx1
            lhv[i, 0] = lv0
            lhv[i, 1] = lv1
            # at t_s the references are the states just stored (h = 0)
            _formation(i, t, linked, rpos, rvel, rstate_t, linear, horizon, order, offsets, informed,
                       xi0, xi1, vi0, vi1, lx0, lx1, lv0, lv1, leader_offset, tmp)
            yz[i, 0] = tmp[0]
            yz[i, 1] = tmp[1]
            yz[i, 2] = tmp[2]
            yz[i, 3] = tmp[3]
            # the packet as MavlinkCodec encodes and decodes it
            sx = p_s[i, 0] if share_own else fused[i, 0]
            sy = p_s[i, 1] if share_own else fused[i, 1]
            q0 = np.rint(vi0 * 1000.0)
            q1 = np.rint(vi1 * 1000.0)
            ok = (math.isfinite(xi0) and math.isfinite(xi1) and math.isfinite(vi0)
                  and math.isfinite(vi1) and math.isfinite(sx) and math.isfinite(sy)
                  and -32768.0 <= q0 <= 32767.0 and -32768.0 <= q1 <= 32767.0)
            if ok:
                m_pos[i, 0] = np.float64(np.float32(xi0))
                m_pos[i, 1] = np.float64(np.float32(xi1))
                m_est[i, 0] = np.float64(np.float32(sx))
                m_est[i, 1] = np.float64(np.float32(sy))
                # QBOT_STATE.spread as mavlink_codec.encode_spread writes it (mm, 1..65535; 0 = none)
                sp = rob.spread[i] if share_own else rob.fused_spread[i]
                if math.isfinite(sp):
                    out.spread[i] = min(65535.0, max(1.0, np.rint(sp * 1000.0))) / 1000.0
                else:
                    out.spread[i] = 0.0
                ok = (math.isfinite(m_pos[i, 0]) and math.isfinite(m_pos[i, 1])
                      and math.isfinite(m_est[i, 0]) and math.isfinite(m_est[i, 1]))
                m_vel[i, 0] = q0 / 1000.0
                m_vel[i, 1] = q1 / 1000.0
            m_seq[i] = seq[i]
            sendable[i] = ok
            seq[i] = (seq[i] + 1) & 0xFF
            dirty[i] = True
        if own_current or dirty[i] or linear:
            if own_current:  # (35) with the robot's (and its leader's) state now, every tick
                _formation(i, t, linked, rpos, rvel, rstate_t, linear, horizon, order, offsets, informed,
                           xi0, xi1, vi0, vi1, lx0, lx1, lv0, lv1, leader_offset, tmp)
            elif f:  # (35) on the last broadcast states: those just stored
                for c in range(4):
                    tmp[c] = yz[i, c]
            else:  # the last broadcast states as the neighbours take them (the trigger's reference)
                _formation(i, t, linked, rpos, rvel, rstate_t, linear, horizon, order, offsets, informed,
                           rx0, rx1, vhat[i, 0], vhat[i, 1], rl0, rl1, lhv[i, 0], lhv[i, 1], leader_offset, tmp)
            y0 = tmp[0]
            y1 = tmp[1]
            z0 = tmp[2]
            z1 = tmp[3]
            u0 = alpha * y0 + beta * z0
            u1 = alpha * y1 + beta * z1
            nrm = math.hypot(u0, u1)
            if not math.isfinite(nrm):
                u0 = 0.0
                u1 = 0.0
            elif nrm > prm[P_UMAX]:
                sc = prm[P_UMAX] / nrm
                u0 *= sc
                u1 *= sc
            u[i, 0] = u0
            u[i, 1] = u1
            dirty[i] = False
        # (5): F, tau giving the hand acceleration u; (6), (7): wheel torques; clamp
        th = state[i, 0]
        nu = state[i, 1]
        om = state[i, 2]
        c = math.cos(th)
        s = math.sin(th)
        bx = -nu * om * s - L * om * om * c
        by = nu * om * c - L * om * om * s
        ex = u[i, 0] - bx
        ey = u[i, 1] - by
        F = mass * (c * ex + s * ey)
        T = J / L * (-s * ex + c * ey)
        kk = Jw / wr
        lin = F / mass
        ang = T * axle / (2.0 * J)
        tl = kk * (lin - ang)
        tr = kk * (lin + ang)
        lim = prm[P_TMAX]
        if not (math.isfinite(tl) and math.isfinite(tr)):
            tl = 0.0
            tr = 0.0
        elif abs(tl) > lim or abs(tr) > lim:
            tl = max(-lim, min(lim, tl))
            tr = max(-lim, min(lim, tr))
        tau[i, 0] = tl
        tau[i, 1] = tr
    # who hears each broadcast: receivers within range of the true hands at this tick
    for s_ in range(n):
        for r in range(n):
            tx_mask[s_, r] = False
        if not (fire[s_] and sendable[s_]):
            continue
        for r in range(n):
            if r != s_:
                tx_mask[s_, r] = _within(hand[r, 0] - hand[s_, 0], hand[r, 1] - hand[s_, 1],
                                         rng, rng2)
    step_bodies(body, tau, prm)


@_jit
def step_bodies(body, tau, prm):
    """Eq. (1) by semi-implicit Euler, as sim_backend.dynamics.QbotBody.step."""
    dt = prm[P_DT]
    mass = prm[P_MASS]
    J = prm[P_J]
    wr = prm[P_WR]
    axle = prm[P_AXLE]
    Jw = prm[P_JW]
    vmax = prm[P_VMAX]
    omax = prm[P_OMAX]
    kk = wr / Jw
    for i in range(body.shape[0]):
        tl = tau[i, 0]
        tr = tau[i, 1]
        lin = 0.5 * kk * (tl + tr)
        ang = 0.5 * kk * (tr - tl)
        F = lin * mass
        T = ang * 2.0 * J / axle
        nu = body[i, 3] + F / mass * dt
        om = body[i, 4] + T / J * dt
        nu = max(-vmax, min(vmax, nu))
        om = max(-omax, min(omax, om))
        th = body[i, 2]
        body[i, 3] = nu
        body[i, 4] = om
        body[i, 0] += nu * math.cos(th) * dt
        body[i, 1] += nu * math.sin(th) * dt
        a = th + om * dt
        body[i, 2] = math.atan2(math.sin(a), math.cos(a))


# the filters' kernels inline code of these modules: recompile when one of them changed
bind_to_inlined(globals(), [PK.__file__, vmath.__file__, row_threads.__file__])
