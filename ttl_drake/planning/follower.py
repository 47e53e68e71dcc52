"""The saturated PD follower: a double integrator chasing a point that moves at constant velocity.

One integrator for two uses: the planner shapes tracking plans by the path it flies
(``planner.FollowerTiming``), and Table II's causal reference measures how well it follows a
desired path knowing only the present (``tracking_bound.causal_reference_tracking``).
"""

from __future__ import annotations

import math

import numpy as np


def follow_moving_point(
    p: np.ndarray,
    v: np.ndarray,
    point: np.ndarray,
    velocity: np.ndarray,
    duration: float,
    kp: float,
    kd: float,
    a_max: float,
    v_max: float,
    dt: float = 0.01,
) -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity after ``duration`` of a double integrator at (p, v) chasing the point
    ``point + velocity * tau`` (tau from 0): acceleration ``kp (point - p) + kd (velocity - v)``
    clipped to ``a_max`` in norm, speed clipped to ``v_max``, semi-implicit Euler steps of at most
    ``dt``. The follower of the planner's follower timing and of ``tracking_bound``'s causal reference."""
    # Plain floats, not numpy: a 3-vector op in numpy costs about a microsecond of overhead, and
    # the planner runs this 100 steps per tracking plan (2.3 ms in numpy against its 1.5 ms).
    px, py, pz = (float(c) for c in p)
    vx, vy, vz = (float(c) for c in v)
    gx, gy, gz = (float(c) for c in point)
    ux, uy, uz = (float(c) for c in velocity)
    tau = 0.0
    # (Branches instead of min/max calls: the builtins were a third of the loop's time.)
    while tau < duration - 1e-12:
        rest = duration - tau
        h = dt if dt < rest else rest
        ax = kp * (gx + ux * tau - px) + kd * (ux - vx)
        ay = kp * (gy + uy * tau - py) + kd * (uy - vy)
        az = kp * (gz + uz * tau - pz) + kd * (uz - vz)
        norm = math.sqrt(ax * ax + ay * ay + az * az)
        if norm > a_max:
            ax, ay, az = ax * (a_max / norm), ay * (a_max / norm), az * (a_max / norm)
        vx, vy, vz = vx + h * ax, vy + h * ay, vz + h * az
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        if speed > v_max:
            vx, vy, vz = vx * (v_max / speed), vy * (v_max / speed), vz * (v_max / speed)
        px, py, pz = px + h * vx, py + h * vy, pz + h * vz
        tau += h
    return np.array([px, py, pz]), np.array([vx, vy, vz])
