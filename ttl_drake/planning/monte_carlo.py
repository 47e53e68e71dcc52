"""The safety property as a Monte Carlo sweep trial: a random viewpoint request through the
mapper's Eq. 7 with its limits (``to_world``) and the planner (``replan``), judged on the planned
trajectory sampled every 10 ms (other instants than the planner's own check grid).

One trial (``safety_trial``, a pure function of its seed): a subject anywhere near the origin; the
drone flying (a straight line at up to 1.5 m/s) at 2.1-8 m from it, at or above the floor; a virtual
camera anywhere (any azimuth, elevation -30..89 deg, distance 0.5-12 m, so also too close, too far
and below the floor: the limits must repair it), a random frame heading, beta and field of view.
A feasible plan must keep the floor, the minimum distance, vmax and amax; an infeasible one must
leave the old trajectory in place (the vehicle holds its course). ``scripts/safety_sweep.py`` runs
thousands on Ray.
"""

from __future__ import annotations

import math

import numpy as np
from pydrake.trajectories import PiecewisePolynomial

from ttl_drake.planning.messages import ViewpointRequest
from ttl_drake.planning.min_snap import sample_kinematics
from ttl_drake.planning.planner import PlannerConfig, replan
from ttl_drake.planning.viewpoint import ViewpointLimits, VirtualCamera, to_world

LIMITS = ViewpointLimits(min_altitude=1.0, min_distance=2.0)
CONFIG = PlannerConfig(min_distance=LIMITS.min_distance)
# Slack for the floating-point checks (the planner's own checker uses 1e-6).
_EPS = 1e-6


def _on_sphere(center, radius, azimuth, elevation):
    ce = math.cos(elevation)
    return np.asarray(center) + radius * np.array(
        [ce * math.cos(azimuth), ce * math.sin(azimuth), math.sin(elevation)]
    )


def safety_trial(config: dict, context=None) -> dict:
    """One random request (``config["seed"]``); the trajectory's extremes and the violations."""
    rng = np.random.default_rng(int(config["seed"]))
    subject = np.array([*rng.uniform(-5, 5, 2), rng.uniform(0.8, 1.8)])
    current = _on_sphere(
        subject, rng.uniform(2.1, 8.0), rng.uniform(-math.pi, math.pi), rng.uniform(-0.1, 1.2)
    )
    current[2] = max(current[2], LIMITS.min_altitude + 0.05)
    direction = rng.normal(size=3)
    velocity = direction / np.linalg.norm(direction) * rng.uniform(0.0, 1.5)
    yaw_now = rng.uniform(-4.0, 4.0)
    t0 = 3.0
    knots = np.column_stack(
        [np.append(current - 0.5 * velocity, yaw_now), np.append(current + 0.5 * velocity, yaw_now)]
    )
    old = PiecewisePolynomial.FirstOrderHold([t0 - 0.5, t0 + 0.5], knots)
    fov_real = math.radians(rng.uniform(40.0, 90.0))
    virtual = VirtualCamera(
        rng.uniform(-math.pi, math.pi),
        math.radians(rng.uniform(-30.0, 89.0)),
        rng.uniform(0.5, 12.0),
        fov_real,
    )
    viewpoint = to_world(
        virtual, subject, rng.uniform(-math.pi, math.pi), rng.uniform(0.8, 1.2), fov_real, LIMITS
    )
    request = ViewpointRequest(viewpoint.p_WC, viewpoint.yaw, subject, 7, t0 - 0.1)
    new, status = replan(old, t0, request, CONFIG, active_request_id=6)
    out = {"feasible": bool(status.feasible), "adjusted": len(viewpoint.adjusted), "reason": status.reason}
    if not status.feasible:
        out.update(min_altitude_m=math.nan, min_distance_m=math.nan, max_speed_m_s=math.nan,
                   max_acceleration_m_s2=math.nan, max_yaw_rate_rad_s=math.nan)  # fmt: skip
        out["held"] = new is old and status.active_request_id == 6
        out["violations"] = int(not out["held"])
        return out
    samples = sample_kinematics(new, 0.01)
    limits = CONFIG.limits
    out["min_altitude_m"] = float(samples.position[:, 2].min())
    out["min_distance_m"] = float(np.linalg.norm(samples.position[:, :3] - subject, axis=1).min())
    out["max_speed_m_s"] = float(samples.speed.max())
    out["max_acceleration_m_s2"] = float(samples.acceleration_norm.max())
    out["max_yaw_rate_rad_s"] = float(np.abs(samples.velocity[:, 3]).max())
    out["held"] = False
    out["violations"] = int(
        (out["min_altitude_m"] < limits.min_altitude - _EPS)
        + (out["min_distance_m"] < LIMITS.min_distance - _EPS)
        + (out["max_speed_m_s"] > limits.max_speed * (1 + 2 * _EPS))
        + (out["max_acceleration_m_s2"] > limits.max_acceleration * (1 + 2 * _EPS))
        + (out["max_yaw_rate_rad_s"] > limits.max_yaw_rate * (1 + 2 * _EPS))
    )
    return out
