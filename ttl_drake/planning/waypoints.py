"""Waypoints on the sphere around the subject between two camera positions (paper Eq. 10).

Choices the paper leaves open:

* **Different radii.** Eq. 10 applied to unnormalized vectors mixes direction and length; here
  the direction is slerped on the unit sphere (uniform angle steps, ``theta / n``) and the
  camera-subject distance is interpolated linearly in the same arc fraction ``i / n``, so the path
  is a spiral that keeps the distance for equal radii and changes it at a constant rate otherwise.
* **Antipodal** (the subject on the segment between the two positions, ``theta`` within
  ``antipodal_tolerance`` of pi): Eq. 10 divides by ``sin(theta) ~ 0`` and every great circle is a
  shortest arc. As the paper does, the semicircle's midpoint is added: the highest point of the
  circle of directions equidistant from both ends (straight above the subject for a horizontal
  pair), so the arc goes over the top and keeps its altitude. The path is then two slerps through
  the midpoint with the same angle step; ``n`` is rounded up to even so the midpoint is a waypoint.
* **Over the top.** The same route is taken for any ``theta`` when the shortest arc would dip below
  ``min_altitude`` (e.g. two low cameras on opposite sides pass under the subject's centre).
* **theta ~ 0** (below ``1e-9`` rad, or a position at the subject): plain linear interpolation.
* **Minimum distance.** Waypoints closer than ``min_distance`` to the subject are pushed out along
  their direction from the subject; then any below ``min_altitude`` is raised to it, and if that
  brought it inside ``min_distance`` again it is pushed out horizontally (keeping the altitude).
  The last waypoint is the (possibly pushed) desired position.
"""

from __future__ import annotations

import math

import numpy as np

_E_Z = np.array([0.0, 0.0, 1.0])
_E_X = np.array([1.0, 0.0, 0.0])
_SMALL_ANGLE = 1e-9
_SMALL_LENGTH = 1e-9
# Samples of a candidate arc used to find its lowest point when choosing the route.
_ROUTE_SAMPLES = 64


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _slerp(u0: np.ndarray, u1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Unit directions at arc fractions ``s`` (k,) from ``u0`` to ``u1`` (not antipodal)."""
    theta = math.acos(float(np.clip(u0 @ u1, -1.0, 1.0)))
    if theta < _SMALL_ANGLE:
        return np.tile(u0, (len(s), 1))
    w0 = np.sin((1.0 - s) * theta) / math.sin(theta)
    w1 = np.sin(s * theta) / math.sin(theta)
    return w0[:, None] * u0 + w1[:, None] * u1


def arc_midpoint(u0, u1) -> np.ndarray:
    """The highest unit direction equidistant (in angle) from unit directions ``u0`` and ``u1``.

    For antipodal ``u0 = -u1`` it is the midpoint of the semicircle through the top; for a
    vertical pair (one straight above, one below) a horizontal direction (+x projected).
    """
    u0, u1 = np.asarray(u0, dtype=float), np.asarray(u1, dtype=float)
    axis = u0 - u1
    axis = _unit(axis) if np.linalg.norm(axis) > _SMALL_LENGTH else u0
    for up in (_E_Z, _E_X, np.array([0.0, 1.0, 0.0])):
        m = up - (up @ axis) * axis
        if np.linalg.norm(m) > 1e-6:
            return _unit(m)
    raise AssertionError("unreachable: three axes cannot all be parallel to one vector")


def _route(u0, u1, via_midpoint: bool, s: np.ndarray) -> np.ndarray:
    """Directions at arc fractions ``s`` along the shortest arc or through ``arc_midpoint``."""
    if not via_midpoint:
        return _slerp(u0, u1, s)
    m = arc_midpoint(u0, u1)
    first = s <= 0.5
    out = np.empty((len(s), 3))
    out[first] = _slerp(u0, m, 2.0 * s[first])
    out[~first] = _slerp(m, u1, 2.0 * s[~first] - 1.0)
    return out


def _apply_floors(points, p_subject, min_distance: float, min_altitude: float | None) -> np.ndarray:
    """Pushes points out to ``min_distance`` from the subject and up to ``min_altitude``."""
    points = np.array(points, dtype=float)
    offsets = points - p_subject
    distances = np.linalg.norm(offsets, axis=1)
    for k in range(len(points)):
        if distances[k] < min_distance:
            direction = offsets[k] / distances[k] if distances[k] > _SMALL_LENGTH else _E_Z
            points[k] = p_subject + min_distance * direction
        if min_altitude is not None and points[k, 2] < min_altitude:
            points[k, 2] = min_altitude
            offset = points[k] - p_subject
            if np.linalg.norm(offset) < min_distance:
                # Keep the altitude; move out horizontally to the minimum distance.
                horizontal = offset[:2]
                norm = np.linalg.norm(horizontal)
                horizontal = horizontal / norm if norm > _SMALL_LENGTH else _E_X[:2]
                reach = math.sqrt(max(min_distance**2 - offset[2] ** 2, 0.0))
                points[k, :2] = p_subject[:2] + reach * horizontal
    return points


def slerp_waypoints(
    p_now,
    p_des,
    p_subject,
    n: int,
    *,
    min_distance: float = 0.0,
    min_altitude: float | None = None,
    antipodal_tolerance: float = 1e-2,
) -> np.ndarray:
    """Eq. 10: waypoints ``i = 1..n`` from ``p_now`` to ``p_des`` on the sphere around ``p_subject``.

    See the module docstring for the radius, antipodal, small-angle and floor rules.

    Args:
        p_now: (3,) current camera position, world frame.
        p_des: (3,) desired camera position.
        p_subject: (3,) subject position (the sphere's centre).
        n: number of waypoints (>= 1); rounded up to even on the route through the midpoint.
        min_distance: waypoints are at least this far from the subject, m.
        min_altitude: waypoints are at least this high, m (None: no floor, no route choice).
        antipodal_tolerance: ``pi - theta`` below which the ends count as antipodal, rad.
    Returns:
        (n, 3) waypoints; the last is ``p_des`` (after the floors).
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    p_now, p_des, p_subject = (np.asarray(p, dtype=float).reshape(3) for p in (p_now, p_des, p_subject))
    a, b = p_now - p_subject, p_des - p_subject
    r0, r1 = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    if r0 < _SMALL_LENGTH or r1 < _SMALL_LENGTH:
        theta = 0.0
    else:
        u0, u1 = a / r0, b / r1
        theta = math.acos(float(np.clip(u0 @ u1, -1.0, 1.0)))
    if theta < _SMALL_ANGLE:
        s = np.arange(1, n + 1) / n
        return _apply_floors(p_now + s[:, None] * (p_des - p_now), p_subject, min_distance, min_altitude)

    via_midpoint = math.pi - theta < antipodal_tolerance
    if not via_midpoint and min_altitude is not None:
        # Take the route over the top when the shortest arc dips below the floor and it is higher.
        s_fine = np.linspace(0.0, 1.0, _ROUTE_SAMPLES)
        radii = np.maximum(r0 + (r1 - r0) * s_fine, min_distance)
        lowest = {
            via: float(np.min(p_subject[2] + radii * _route(u0, u1, via, s_fine)[:, 2]))
            for via in (False, True)
        }
        via_midpoint = lowest[False] < min_altitude and lowest[True] > lowest[False]
    if via_midpoint and n % 2:
        n += 1
    s = np.arange(1, n + 1) / n
    directions = _route(u0, u1, via_midpoint, s)
    radii = r0 + (r1 - r0) * s
    return _apply_floors(p_subject + radii[:, None] * directions, p_subject, min_distance, min_altitude)


def waypoint_count(p_now, p_des, p_subject, max_step: float, max_length: float = math.inf) -> int:
    """Waypoints needed so consecutive ones are at most ``max_step`` rad apart around the subject
    and the path (arc length with the radius change, estimated) is cut into pieces of at most
    ``max_length`` m."""
    a = np.asarray(p_now, dtype=float) - p_subject
    b = np.asarray(p_des, dtype=float) - p_subject
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    if na < _SMALL_LENGTH or nb < _SMALL_LENGTH:
        theta, length = 0.0, float(np.linalg.norm(b - a))
    else:
        theta = math.acos(float(np.clip(a @ b / (na * nb), -1.0, 1.0)))
        length = math.hypot(0.5 * (na + nb) * theta, nb - na)
    return max(1, math.ceil(theta / max_step - 1e-9), math.ceil(length / max_length - 1e-9))
