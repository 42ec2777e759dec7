"""The virtual leader, eqs. (8) and (32).

    dx_0/dt = v_0                                 (8)
    v_0(t)  = lambda (p'_s(0, t) - x_0(t))        (32)

lambda is "a step factor" of 0.001 with a 0.001 s sampling time. Read as a velocity gain
in 1/s, the leader would cover about 0.3 m in 20 s and never reach the source, so the
default reading (``step_reading: per_sample``) is a per-sample step
x_0 <- x_0 + lambda (p - x_0), i.e. v_0 = (lambda / dt)(p - x_0). The speed is saturated at
``v_max``. The leader is "installed in" a robot: each informed robot runs its own copy, fed
with its own fused estimate (p'_s(0, t) = p'_s(i, t)).
"""

from __future__ import annotations

import math

import numpy as np


class VirtualLeader:
    """State (x_0, v_0) of the virtual leader hosted by one robot."""

    def __init__(self, position, step: float, dt: float, v_max: float, step_reading: str = "per_sample"):
        self.x = np.array(position, float)
        self.v = np.zeros(2)
        self.gain = step / dt if step_reading == "per_sample" else step
        self.v_max = v_max

    def step(self, target, dt: float) -> None:
        """Advance by dt toward ``target`` (the fused estimate), (32) then (8).

        In floats (it runs every tick): the operations of the array form, in its order.
        """
        tx, ty = float(target[0]), float(target[1])
        if not (math.isfinite(tx) and math.isfinite(ty)):
            return  # no usable estimate: keep moving as before
        x0, x1 = float(self.x[0]), float(self.x[1])
        v0 = self.gain * (tx - x0)  # (32)
        v1 = self.gain * (ty - x1)
        speed = float(np.hypot(v0, v1))  # libm's hypot, as the batch kernels'
        if speed > self.v_max:
            k = self.v_max / speed
            v0 *= k
            v1 *= k
        self.v = np.array([v0, v1])
        self.x = np.array([x0 + v0 * dt, x1 + v1 * dt])  # (8), explicit Euler
