"""The safe set every target stays in, and the "carrot" that follows a plan inside it.

Pure functions of the request, the vehicle's measured state and the limits (world frame W: x, y
horizontal, z up; metres, seconds, radians); the same rules for a simulated vehicle (the safety
layer in front of it) and a real one (``MavlinkVehicle`` streams the carrot as its targets):

* ``project_position``: the nearest-ish safe position (altitude band, distance to the subject,
  a geofence cylinder about the start point).
* ``limit_setpoint``: one step of the carrot, a point mass whose position, velocity and
  acceleration belong to one smooth motion that follows the plan within the speed, acceleration
  and yaw-rate limits, never jumps, never steps into the keep-out nor out of the band and fence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ttl_drake.control.autopilot_model import sqrt_controller
from ttl_drake.control.tracking_controller import (
    SETPOINT_ACCELERATION,
    SETPOINT_POSITION,
    SETPOINT_SIZE,
    SETPOINT_VELOCITY,
    SETPOINT_YAW,
    SETPOINT_YAW_RATE,
)
from ttl_drake.hardware import config, frames

_EPS = 1e-9
# The carrot's correction gains: position -> velocity [1/s] and velocity -> acceleration [1/s],
# critically damped (4 x); each a square-root controller beyond its linear range (ArduPilot's
# sqrt_controller), limited by half the acceleration limit and by the jerk limit.
_POSITION_GAIN = 1.25
_VELOCITY_GAIN = 5.0


# --- Safety limits -------------------------------------------------------------------------------
@dataclass(frozen=True)
class SafetyLimits:
    """Limits every sent target obeys (world frame W, metres, seconds, radians)."""

    center_xy: tuple[float, float] = (0.0, 0.0)  # the geofence's centre: the start point
    geofence_radius: float = 30.0
    min_altitude: float = 1.0
    max_altitude: float = 10.0
    min_subject_distance: float = 2.0
    max_speed: float = 1.5
    max_acceleration: float = 2.5
    max_yaw_rate: float = math.radians(90.0)
    max_jerk: float = 5.0  # [m/s^3] of the sent acceleration (ArduCopter's shaper: PSC_JERK_NE 5)
    max_descent_speed: float = 1.0  # [m/s] (PX4's MPC_Z_VEL_MAX_DN is 1.5)
    max_climb_speed: float = 1.5  # [m/s] (ArduCopter WPNAV_SPEED_UP 2.5, PX4 MPC_Z_VEL_MAX_UP 3)
    # Braking deceleration for descents near the floor [m/s^2]: 1 m/s at 2 m above it, 0.5 m/s at 0.5 m.
    descent_braking: float = 0.25

    @classmethod
    def FromSpec(cls, spec: config.MavlinkVehicle, center_xy) -> SafetyLimits:
        return cls(
            center_xy=(float(center_xy[0]), float(center_xy[1])),
            geofence_radius=spec.geofence_radius,
            min_altitude=max(1.0, spec.min_altitude),  # the project's 1 m floor, whatever the file says
            max_altitude=spec.max_altitude,
            min_subject_distance=spec.min_subject_distance,
            max_speed=spec.max_speed,
            max_acceleration=spec.max_acceleration,
            max_yaw_rate=math.radians(spec.max_yaw_rate_deg),
            max_jerk=spec.max_jerk,
        )


@dataclass(frozen=True, eq=False)
class SafeTarget:
    """A target that passed the limits (W): a state of one smooth motion (see ``limit_setpoint``)."""

    position: np.ndarray
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    acceleration: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw: float = 0.0
    yaw_rate: float = 0.0
    limited: tuple[str, ...] = ()  # which limits changed the request


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v


def project_position(p, limits: SafetyLimits, subject=None, away_from=None) -> tuple[np.ndarray, list[str]]:
    """The nearest-ish safe position to ``p``: altitude band, then subject distance (horizontally,
    so the altitude stays as decided), then the geofence (which wins a conflict with the subject).

    ``away_from`` gives the direction to push in when ``p`` is straight above/below the subject.
    """
    p = np.array(p, float)
    why = []
    z = min(max(p[2], limits.min_altitude), limits.max_altitude)
    if z != p[2]:
        why.append("altitude")
        p[2] = z
    if subject is not None and np.all(np.isfinite(subject)) and limits.min_subject_distance > 0:
        s = np.asarray(subject, float)
        dz = p[2] - s[2]
        need = limits.min_subject_distance**2 - dz**2
        d_xy = p[:2] - s[:2]
        if need > 0 and d_xy @ d_xy < need:
            direction = d_xy
            if np.linalg.norm(direction) < 1e-6 and away_from is not None:
                direction = np.asarray(away_from, float)[:2] - s[:2]
            if np.linalg.norm(direction) < 1e-6:
                direction = np.array([1.0, 0.0])
            p[:2] = s[:2] + direction / np.linalg.norm(direction) * math.sqrt(need) * (1 + 1e-9)
            why.append("subject distance")
    c = np.asarray(limits.center_xy, float)
    r = p[:2] - c
    if np.linalg.norm(r) > limits.geofence_radius:
        p[:2] = c + r / np.linalg.norm(r) * limits.geofence_radius
        why.append("geofence")
    return p, why


def _remove_outward(v: np.ndarray, p: np.ndarray, limits: SafetyLimits, subject) -> np.ndarray:
    """Drops the components of a velocity/acceleration that push through an active limit."""
    v = np.array(v, float)
    if p[2] <= limits.min_altitude + 1e-6 and v[2] < 0:
        v[2] = 0.0
    if p[2] >= limits.max_altitude - 1e-6 and v[2] > 0:
        v[2] = 0.0
    r = p[:2] - np.asarray(limits.center_xy, float)
    rn = np.linalg.norm(r)
    if rn >= limits.geofence_radius - 1e-6 and rn > 0:
        out = v[:2] @ (r / rn)
        if out > 0:
            v[:2] -= out * r / rn
    if subject is not None and np.all(np.isfinite(subject)) and limits.min_subject_distance > 0:
        d = p - np.asarray(subject, float)
        dn = np.linalg.norm(d)
        if 0 < dn <= limits.min_subject_distance + 1e-6:
            inward = v @ (d / dn)
            if inward < 0:
                v -= inward * d / dn
    return v


def _sqrt_controller_3d(error: np.ndarray, gain: float, limit: float, dt: float) -> np.ndarray:
    """ArduPilot's square-root controller on a vector error (along it, on its length)."""
    n = float(np.linalg.norm(error))
    return error * (sqrt_controller(n, gain, limit, dt) / n) if n > _EPS else np.zeros(3)


def _finite(x) -> np.ndarray:
    """Non-finite components as 0."""
    return np.nan_to_num(np.asarray(x, float), nan=0.0, posinf=0.0, neginf=0.0)


def _inside_band_and_fence(p, limits: SafetyLimits) -> bool:
    r = np.linalg.norm(np.asarray(p[:2]) - np.asarray(limits.center_xy, float))
    band = limits.min_altitude - 1e-9 <= p[2] <= limits.max_altitude + 1e-9
    return bool(band and r <= limits.geofence_radius * (1 + 1e-9))


def _fraction_outside(p0: np.ndarray, step: np.ndarray, subject: np.ndarray, radius: float) -> float:
    """The largest fraction of ``step`` from ``p0`` that stays outside the sphere about ``subject``
    (1 if the whole step does, or if ``p0`` is already inside: then only moving in is blocked)."""
    d = p0 - subject
    if d @ d < radius * radius:
        return 1.0
    # |d + f step|^2 = r^2: the first root in [0, 1], if any.
    a, b, c = step @ step, 2.0 * d @ step, d @ d - radius * radius
    disc = b * b - 4 * a * c
    if a < _EPS or disc < 0 or b >= 0:
        return 1.0
    f = (-b - math.sqrt(disc)) / (2 * a)
    return 1.0 if f >= 1.0 else max(f - 1e-9, 0.0)


def limit_setpoint(
    setpoint,
    previous: SafeTarget | None,
    current_position,
    current_yaw: float,
    limits: SafetyLimits,
    dt: float,
    subject=None,
    current_velocity=None,
) -> SafeTarget:
    """The target to send for a flat ``setpoint`` [p, v, a, j, yaw, yaw_rate] (W), one step of ``dt``.

    The target is a point mass (the "carrot") that follows the setpoint within the limits, so that
    what is sent is always one smooth, consistent path (position, velocity and acceleration of the
    same motion), whatever the request does:

    1. The requested position is projected into the safe set (``project_position``); the request's
       velocity and acceleration lose their components through an active limit.
    2. The carrot follows the request with a jerk-limited shaper: the velocity that can still
       brake within half of ``max_acceleration`` toward the goal (a square-root controller,
       gain ``_POSITION_GAIN``) plus the request's velocity, capped at ``max_speed``; the
       acceleration reaching it that can be taken back at ``max_jerk`` (gain ``_VELOCITY_GAIN``)
       plus the request's, capped at ``max_acceleration``; the change of acceleration capped at
       ``max_jerk``. On a feasible
       trajectory the corrections are zero and the sent velocity and acceleration are the
       trajectory's own (a smooth feed-forward); after a jump (engagement, a subject that steps
       closer) the carrot closes the gap within the limits, jerk included, never faster.
    3. Near the ground: the descent speed is at most ``sqrt(2 a_down h)`` for the height ``h`` of
       the lower of the carrot and the measured vehicle above the floor (so it can always stop at
       the floor, and slows down as the vehicle nears it), and at most ``max_descent_speed``. A
       vehicle measured below the floor is never asked to descend. Near the ceiling the same
       for climbs, judged by the higher of the carrot and the vehicle (its overshoot counted);
       a vehicle measured above the ceiling is only asked to descend, one measured outside the
       geofence only to come back in.
    4. The yaw moves toward the requested yaw at most ``max_yaw_rate``.

    The first target (``previous`` None) starts from the vehicle's measured position and velocity.
    A non-finite setpoint position holds the carrot where it is (braking to rest).
    """
    sp = np.asarray(setpoint, float)
    why: list[str] = []
    measured = np.asarray(current_position, float)
    if previous is not None:
        p0, v0, a0, yaw0 = previous.position, previous.velocity, previous.acceleration, previous.yaw
    else:
        p0 = measured.copy()
        v0 = np.zeros(3) if current_velocity is None else _finite(current_velocity)
        v0 = _clip_norm(v0, limits.max_speed)
        a0 = np.zeros(3)
        yaw0 = float(current_yaw) if np.isfinite(current_yaw) else 0.0
    dt = max(float(dt), _EPS)
    amax, vmax = limits.max_acceleration, limits.max_speed
    valid = sp.shape == (SETPOINT_SIZE,) and np.all(np.isfinite(sp[SETPOINT_POSITION]))
    if not valid:
        why.append("non-finite setpoint: hold")
        # Brake to rest from where the carrot is going (a goal behind it would bring it back).
        goal, v_sp, a_sp = p0 + v0 * dt, np.zeros(3), np.zeros(3)
    else:
        goal, w = project_position(sp[SETPOINT_POSITION], limits, subject, away_from=p0)
        why += w
        # A feed-forward beyond the limits is not the request of a feasible trajectory: clip it.
        v_sp = _clip_norm(_finite(sp[SETPOINT_VELOCITY]), vmax)
        a_sp = _clip_norm(_finite(sp[SETPOINT_ACCELERATION]), amax)
        v_sp = _remove_outward(v_sp, goal, limits, subject)
        a_sp = _remove_outward(a_sp, goal, limits, subject)

    # The carrot follows the request with a jerk-limited shaper (ArduPilot's square-root
    # controllers, at our gains): a velocity toward the goal that can still brake at half the
    # acceleration limit, then the acceleration reaching that velocity that can be taken back at
    # the jerk limit; the request's own velocity and acceleration are the feed-forward (on a
    # feasible plan the corrections vanish and the carrot is the plan). Critically damped and
    # jerk-aware, it neither overshoots a goal nor oscillates under the jerk limit (a linear PD
    # with the same jerk limit did: the default scenario's carrot swung 0.1-1.5 m/s at rest).
    # The carrot is a state at t - dt and the request the state at t: compare the request with
    # where the carrot's own motion takes it by t (ArduPilot's update_pos_vel_accel, then shape).
    jerk = limits.max_jerk
    p_pred, v_pred = p0 + v0 * dt + 0.5 * a0 * dt * dt, v0 + a0 * dt
    # A late update steps by up to 0.3 s: the gains' time constants stay at least two steps
    # (the discrete loop of a 0.2 s time constant stepped at 0.3 s overshoots).
    kp, kv = min(_POSITION_GAIN, 0.125 / dt), min(_VELOCITY_GAIN, 0.5 / dt)
    e = goal - p_pred
    v_corr = _sqrt_controller_3d(e, kp, 0.5 * amax, dt)
    # ... and no faster than it can still stop from within the distance when the braking must
    # first be reached at the jerk limit (a swing of up to max_acceleration first): v^2 / 2 a_b +
    # v t_j <= d with a_b = amax / 2, t_j = amax / J. Without it the carrot overshot a goal 2 m away
    # by 0.5 m at 2 m/s.
    braking, t_j = 0.5 * amax, amax / jerk
    stoppable = braking * (math.sqrt(t_j * t_j + 2.0 * float(np.linalg.norm(e)) / braking) - t_j)
    v_des = v_sp + _clip_norm(v_corr, stoppable)
    if np.linalg.norm(v_des) > vmax + 1e-9:
        why.append("speed")
        v_des = _clip_norm(v_des, vmax)
    a = a_sp + _clip_norm(_sqrt_controller_3d(v_des - v_pred, kv, jerk, dt), amax)
    if np.linalg.norm(a) > amax + 1e-9:
        why.append("acceleration")
        a = _clip_norm(a, amax)
    # The acceleration changes at most max_jerk: a feed-forward the autopilot's own shaper can
    # follow (ArduCopter shapes at PSC_JERK_NE = 5 m/s^3; plans' 13-29 m/s^3 swings made its
    # position-tracking shaper fly 2.2-3.2 m/s on 1.35-1.48 m/s targets).
    step = a - a0
    if np.linalg.norm(step) > jerk * dt + 1e-9:
        why.append("jerk")
        a = a0 + _clip_norm(step, jerk * dt)
    v = _clip_norm(v0 + a * dt, vmax)

    # Near the ground: a descent the carrot can always stop from, slower as the vehicle nears it.
    low = min(p0[2], measured[2]) if np.isfinite(measured[2]) else p0[2]
    height = max(low - limits.min_altitude, 0.0)
    max_descent = min(limits.max_descent_speed, math.sqrt(2.0 * limits.descent_braking * height))
    if np.isfinite(measured[2]) and measured[2] < limits.min_altitude:
        max_descent = 0.0
        if "below the floor: climbing" not in why:
            why.append("below the floor: climbing")
    if v[2] < -max_descent:
        v[2] = -max_descent
        why.append("descent near the ground")
    # Near the ceiling, the same: a climb it can stop from before the ceiling, judged by the higher
    # of the carrot and the measured vehicle (an autopilot overshoots its targets); a vehicle
    # measured above the ceiling is only asked to descend.
    high = max(p0[2], measured[2]) if np.isfinite(measured[2]) else p0[2]
    headroom = max(limits.max_altitude - high, 0.0)
    max_climb = min(limits.max_climb_speed, math.sqrt(2.0 * limits.descent_braking * headroom))
    if np.isfinite(measured[2]) and measured[2] > limits.max_altitude:
        max_climb = -min(limits.max_descent_speed, measured[2] - limits.max_altitude)
        why.append("above the ceiling: descending")
    if v[2] > max_climb:
        v[2] = max_climb
        why.append("climb near the ceiling")
    # A vehicle measured outside the geofence (its own overshoot) is only asked to come back in.
    if np.all(np.isfinite(measured[:2])):
        r = measured[:2] - np.asarray(limits.center_xy, float)
        rn = float(np.linalg.norm(r))
        if rn > limits.geofence_radius and rn > 0:
            outward = float(v[:2] @ (r / rn))
            inward_speed = min(limits.max_speed, rn - limits.geofence_radius)
            if outward > -inward_speed:
                v[:2] -= (outward + inward_speed) * r / rn
                why.append("outside the geofence: returning")
    # What the band and the fence ask for stays within the speed limit too.
    v = _clip_norm(v, vmax)
    # Keep out of the subject: no velocity into it once at its boundary, no step into it.
    v = _remove_outward(v, p0, limits, subject)
    # Trapezoidal: the step is the mean velocity over it (the exact path of a constant acceleration).
    p = p0 + 0.5 * (v0 + v) * dt
    stopped = False
    if _inside_band_and_fence(p0, limits):
        # Once inside the altitude band and the fence, stay: the projection onto that convex set
        # never lengthens the step (a stop at the fence may brake harder than max_acceleration).
        p, w = project_position(p, limits)
        why += [f"{x} (stop)" for x in w]
        stopped = bool(w)
    if subject is not None and np.all(np.isfinite(subject)) and limits.min_subject_distance > 0:
        fraction = _fraction_outside(p0, p - p0, np.asarray(subject, float), limits.min_subject_distance)
        if fraction < 1.0:
            why.append("subject distance (stop)")
            p, stopped = p0 + fraction * (p - p0), True
    if stopped:
        v = (p - p0) / dt
    # The acceleration of the motion actually sent (= a unless a limit bound; never above amax).
    a = _clip_norm((v - v0) / dt, amax)

    yaw_sp = (
        float(sp[SETPOINT_YAW]) if sp.shape == (SETPOINT_SIZE,) and np.isfinite(sp[SETPOINT_YAW]) else yaw0
    )
    yaw_rate = float(sp[SETPOINT_YAW_RATE]) if sp.shape == (SETPOINT_SIZE,) else 0.0
    yaw_rate = 0.0 if not np.isfinite(yaw_rate) else yaw_rate
    step = float(frames.wrap_angle(yaw_sp - yaw0))
    if abs(step) > limits.max_yaw_rate * dt + 1e-9:
        why.append("yaw rate")
        step = math.copysign(limits.max_yaw_rate * dt, step)
        yaw_rate = step / dt
    elif abs(yaw_rate) > limits.max_yaw_rate:
        why.append("yaw rate")
        yaw_rate = math.copysign(limits.max_yaw_rate, yaw_rate)
    return SafeTarget(p, v, a, float(frames.wrap_angle(yaw0 + step)), yaw_rate, tuple(dict.fromkeys(why)))
