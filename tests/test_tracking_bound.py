"""Tests of the tracking floor (ttl_drake.planning.tracking_bound) against hand-solved cases.

A desired point on a circle of radius R at angular rate w: by symmetry the best follower runs on
a concentric circle in phase, of the largest radius r <= R the limits allow (speed r w <= vmax,
centripetal acceleration r w^2 <= amax), so the error is R - r once the start is forgotten.
"""

import numpy as np
import pytest

from ttl_drake.planning.tracking_bound import best_possible_tracking


def _circle(radius, rate, duration=60.0):
    t = np.arange(0.0, duration, 0.05)
    return t, np.column_stack([radius * np.cos(rate * t), radius * np.sin(rate * t), np.full_like(t, 2.0)])


def test_a_path_within_the_limits_is_followed_exactly():
    t = np.arange(0.0, 20.0, 0.05)
    line = np.column_stack([1.2 * t, 0.3 * t, np.ones_like(t)])  # 1.24 m/s, no acceleration
    assert best_possible_tracking(t, line, 1.5, 1.0).max() < 1e-6


def test_the_speed_limit_costs_the_radius_it_cannot_reach():
    # R w = 2.1 m/s > vmax: r = vmax / w = 2.5 m (its acceleration 0.9 m/s^2 is within amax).
    errors = best_possible_tracking(*_circle(3.5, 0.6), 1.5, 1.0)
    assert np.median(errors) == pytest.approx(3.5 - 1.5 / 0.6, abs=0.01)


def test_the_acceleration_limit_costs_the_radius_it_cannot_turn():
    # R w = 1.32 m/s is within vmax but R w^2 = 1.45 m/s^2 is not: r = amax / w^2.
    errors = best_possible_tracking(*_circle(1.2, 1.1), 1.5, 1.0)
    assert np.median(errors) == pytest.approx(1.2 - 1.0 / 1.1**2, abs=0.01)


def test_bad_input_is_named():
    t, d = _circle(1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="finite"):
        best_possible_tracking(t, np.where(t[:, None] > 0.5, np.nan, d), 1.5, 1.0)
    with pytest.raises(ValueError, match="positive"):
        best_possible_tracking(t, d, 0.0, 1.0)
    with pytest.raises(ValueError, match="fewer than 3"):
        best_possible_tracking(t[:3], d[:3], 1.5, 1.0)
