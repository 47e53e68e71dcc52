"""Tests for ttl_drake.planning.waypoints (paper Eq. 10).

References are independent of the slerp formula: points rotated about the subject with
Rodrigues' formula, angles from arccos of dot products, and hand-placed geometry.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from ttl_drake.planning.waypoints import arc_midpoint, slerp_waypoints, waypoint_count

SUBJECT = np.array([1.0, -2.0, 1.2])


def _rotate(v, axis, angle):
    """Rodrigues' rotation of ``v`` about unit ``axis`` by ``angle``."""
    axis = axis / np.linalg.norm(axis)
    return (
        v * math.cos(angle) + np.cross(axis, v) * math.sin(angle) + axis * (axis @ v) * (1 - math.cos(angle))
    )


def _angle(a, b):
    return math.acos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0))


def _directions(points, start):
    return np.vstack([start, points]) - SUBJECT


def test_equal_radii_keep_the_distance_with_uniform_angles():
    start = SUBJECT + np.array([3.0, 0.0, 0.5])
    axis = np.array([0.2, 0.3, 1.0])
    goal = SUBJECT + _rotate(start - SUBJECT, axis, math.radians(130))
    n = 7
    points = slerp_waypoints(start, goal, SUBJECT, n)
    assert points.shape == (n, 3)
    radius = np.linalg.norm(start - SUBJECT)
    np.testing.assert_allclose(np.linalg.norm(points - SUBJECT, axis=1), radius, rtol=1e-12)
    offsets = _directions(points, start)
    steps = [_angle(offsets[i], offsets[i + 1]) for i in range(n)]
    theta = _angle(start - SUBJECT, goal - SUBJECT)
    np.testing.assert_allclose(steps, theta / n, rtol=1e-9)
    # On the great circle: each waypoint is the start rotated about the circle's normal.
    normal = np.cross(start - SUBJECT, goal - SUBJECT)
    for i, point in enumerate(points, start=1):
        np.testing.assert_allclose(
            point, SUBJECT + _rotate(start - SUBJECT, normal, i * theta / n), atol=1e-12
        )
    np.testing.assert_allclose(points[-1], goal, atol=1e-12)


def test_different_radii_change_linearly_along_the_arc():
    start = SUBJECT + np.array([2.0, 0.0, 0.0])
    goal = SUBJECT + np.array([0.0, 6.0, 0.0])
    points = slerp_waypoints(start, goal, SUBJECT, 4)
    np.testing.assert_allclose(np.linalg.norm(points - SUBJECT, axis=1), [3.0, 4.0, 5.0, 6.0])
    offsets = _directions(points, start)
    np.testing.assert_allclose([_angle(offsets[i], offsets[i + 1]) for i in range(4)], math.pi / 8, rtol=1e-9)


@pytest.mark.parametrize("n", [4, 5])
def test_antipodal_goes_over_the_top_through_the_semicircle_midpoint(n):
    radius = 3.0
    start = SUBJECT + radius * np.array([1.0, 0.0, 0.0])
    goal = SUBJECT - radius * np.array([1.0, 0.0, 0.0])
    points = slerp_waypoints(start, goal, SUBJECT, n, min_distance=2.5, min_altitude=1.0)
    assert len(points) == 6 if n == 5 else 4  # odd n is rounded up so the midpoint is a waypoint
    top = SUBJECT + np.array([0.0, 0.0, radius])
    assert np.min(np.linalg.norm(points - top, axis=1)) < 1e-12
    np.testing.assert_allclose(np.linalg.norm(points - SUBJECT, axis=1), radius, rtol=1e-12)
    assert np.all(points[:, 2] >= SUBJECT[2] - 1e-12)  # never below the subject's centre
    offsets = _directions(points, start)
    np.testing.assert_allclose(
        [_angle(offsets[i], offsets[i + 1]) for i in range(len(points))], math.pi / len(points), rtol=1e-9
    )
    np.testing.assert_allclose(points[-1], goal, atol=1e-12)


def test_nearly_antipodal_with_different_radii_stays_out_of_min_distance():
    start = SUBJECT + np.array([2.5, 0.0, 0.0])
    goal = SUBJECT + np.array([-4.0, 0.004, 0.0])  # within the antipodal tolerance
    min_distance = 2.2
    points = slerp_waypoints(start, goal, SUBJECT, 8, min_distance=min_distance, min_altitude=1.0)
    assert np.all(np.linalg.norm(points - SUBJECT, axis=1) >= min_distance)
    # Midpoint (n = 8, i = 4) straight above the subject at the mean radius.
    np.testing.assert_allclose(points[3], SUBJECT + np.array([0.0, 0.0, 3.25]), atol=5e-3)


def test_vertical_antipodal_pair_passes_beside_the_subject():
    start = SUBJECT + np.array([0.0, 0.0, 3.0])
    goal = SUBJECT - np.array([0.0, 0.0, 3.0])
    m = arc_midpoint((start - SUBJECT) / 3.0, (goal - SUBJECT) / 3.0)
    assert abs(m[2]) < 1e-12 and np.linalg.norm(m) == pytest.approx(1.0)
    points = slerp_waypoints(start, goal, SUBJECT, 4)
    np.testing.assert_allclose(np.linalg.norm(points - SUBJECT, axis=1), 3.0, rtol=1e-12)


def test_low_cameras_on_opposite_sides_go_over_rather_than_under():
    # Both below the subject's centre, 160 deg apart: the shortest arc passes under the subject.
    start = SUBJECT + 3.0 * np.array([math.cos(-0.2), 0.0, math.sin(-0.2)])
    goal = SUBJECT + 3.0 * np.array([math.cos(math.pi - 0.1), 0.0, math.sin(-0.2)])
    assert _angle(start - SUBJECT, goal - SUBJECT) < math.pi - 0.1
    under = slerp_waypoints(start, goal, SUBJECT, 8)
    assert under[:, 2].min() < 0.0  # the shortest arc passes nearly 3 m under the subject
    over = slerp_waypoints(start, goal, SUBJECT, 8, min_altitude=0.5)
    assert over[:, 2].min() >= 0.5
    assert over[:, 2].max() > SUBJECT[2] + 2.5


def test_small_angle_is_linear_interpolation():
    start = SUBJECT + np.array([2.0, 1.0, 0.5])
    goal = SUBJECT + 2.0 * (start - SUBJECT)  # same direction, twice as far
    points = slerp_waypoints(start, goal, SUBJECT, 4)
    np.testing.assert_allclose(points, start + np.outer(np.arange(1, 5) / 4, goal - start), atol=1e-12)
    # Same position: all waypoints there, no NaN.
    np.testing.assert_allclose(slerp_waypoints(start, start, SUBJECT, 3), np.tile(start, (3, 1)))


def test_waypoints_are_pushed_out_to_min_distance_and_up_to_min_altitude():
    start = SUBJECT + np.array([4.0, 0.0, 0.0])
    goal = SUBJECT + np.array([0.0, 1.0, 0.2])  # 1.02 m from the subject
    min_distance, min_altitude = 2.0, 1.0
    points = slerp_waypoints(start, goal, SUBJECT, 5, min_distance=min_distance, min_altitude=min_altitude)
    distances = np.linalg.norm(points - SUBJECT, axis=1)
    assert np.all(distances >= min_distance - 1e-12)
    assert np.all(points[:, 2] >= min_altitude - 1e-12)
    # The goal was pushed out along its own direction.
    np.testing.assert_allclose(points[-1], SUBJECT + 2.0 * (goal - SUBJECT) / np.linalg.norm(goal - SUBJECT))


def test_raising_to_min_altitude_keeps_min_distance_by_moving_out_horizontally():
    subject = np.array([0.0, 0.0, 1.6])
    start = subject + np.array([2.0, 0.0, 0.0])
    goal = subject + np.array([0.0, 0.0, -2.0])  # straight under the subject, below the floor
    points = slerp_waypoints(start, goal, subject, 2, min_distance=2.0, min_altitude=1.0)
    np.testing.assert_allclose(points[-1, 2], 1.0)
    assert np.linalg.norm(points[-1] - subject) == pytest.approx(2.0)


def test_waypoint_count_from_angle_and_length():
    start = SUBJECT + np.array([3.0, 0.0, 0.0])
    goal = SUBJECT + np.array([0.0, 3.0, 0.0])
    assert waypoint_count(start, goal, SUBJECT, math.radians(30)) == 3
    # 90 deg at 3 m is a 4.71 m arc: 2 m pieces need 3, 1 m pieces 5.
    assert waypoint_count(start, goal, SUBJECT, math.radians(90), max_length=2.0) == 3
    assert waypoint_count(start, goal, SUBJECT, math.radians(90), max_length=1.0) == 5
    assert waypoint_count(start, start, SUBJECT, math.radians(30)) == 1


def test_rejects_nonpositive_count():
    with pytest.raises(ValueError):
        slerp_waypoints(SUBJECT + 1.0, SUBJECT + 2.0, SUBJECT, 0)
