"""The second-order consensus controller with formation offsets, eqs. (18) and (35).

    u_i = sum_{j=0}^{n} a_ij ( alpha ((x_j(t_s^j) - d_j) - (x_i(t_s^i) - d_i))
                             + beta  (v_j(t_s^j) - v_i(t_s^i)) )             (35)

with j = 0 the virtual leader (offset d_0). Every state on the right is the last
*broadcast* one, as the paper writes it, so u_i is piecewise constant: it changes only when
robot i or one of its neighbours triggers. With all offsets zero (35) is (18).
In terms of the formation errors y_i, z_i of the trigger, u_i = alpha y_i + beta z_i.

RobotCore's defaults read it otherwise (docs/design.md section 4): the robot's own state and
its leader's are taken now (``consensus.own_state: current``), and a neighbour's broadcast
position moves on with its broadcast velocity (``trigger.hold: linear``); the functions below
take whatever states they are given, and compute on floats (RobotCore calls them every tick).
"""

from __future__ import annotations

import math

import numpy as np


def formation_errors(x_hat_i, v_hat_i, d_i, neighbours, leader=None) -> tuple[np.ndarray, np.ndarray]:
    """y_i = sum_j a_ij((x_j - d_j) - (x_i - d_i)), z_i = sum_j a_ij(v_j - v_i).

    ``neighbours`` is an iterable of (x_j, v_j, d_j, a_ij); ``leader`` is None or
    (x_0, v_0, d_0, a_i0), added last. The sums run on floats in that order (RobotCore calls
    this every tick; the batch world's kernel adds the same terms the same way).
    """
    ox = float(x_hat_i[0]) - float(d_i[0])
    oy = float(x_hat_i[1]) - float(d_i[1])
    v0, v1 = float(v_hat_i[0]), float(v_hat_i[1])
    y0 = y1 = z0 = z1 = 0.0
    items = neighbours if leader is None else [*neighbours, leader]
    for xj, vj, dj, a in items:
        y0 += a * ((xj[0] - dj[0]) - ox)
        y1 += a * ((xj[1] - dj[1]) - oy)
        z0 += a * (vj[0] - v0)
        z1 += a * (vj[1] - v1)
    return np.array([y0, y1]), np.array([z0, z1])


def consensus_control(y_i, z_i, alpha: float, beta: float, u_max: float = math.inf) -> np.ndarray:
    """Eq. (35) as alpha y_i + beta z_i, its norm saturated at ``u_max``."""
    u0 = alpha * float(y_i[0]) + beta * float(z_i[0])
    u1 = alpha * float(y_i[1]) + beta * float(z_i[1])
    n = float(np.hypot(u0, u1))  # libm's hypot, as the batch kernels'
    if not math.isfinite(n):
        return np.zeros(2)  # a non-finite state never becomes a command
    if n > u_max:
        k = u_max / n
        u0 *= k
        u1 *= k
    return np.array([u0, u1])
