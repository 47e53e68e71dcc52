"""Tests of the tracking floor (ttl_drake.planning.tracking_bound) against hand-solved cases.

A desired point on a circle of radius R at angular rate w: by symmetry the best follower runs on
a concentric circle in phase, of the largest radius r <= R the limits allow (speed r w <= vmax,
centripetal acceleration r w^2 <= amax), so the error is R - r once the start is forgotten.
"""

import numpy as np
import pytest

from ttl_drake.planning.tracking_bound import (
    best_causal_reference,
    best_possible_tracking,
    causal_reference_tracking,
)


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


# ------------------------------------------------- the causal reference (a saturated PD follower)


def test_the_causal_reference_follows_a_reachable_line_exactly():
    t = np.arange(0.0, 10.0, 0.1)
    line = np.column_stack([1.2 * t, 0.3 * t, np.ones_like(t)])
    assert causal_reference_tracking(t, line, 1.5, 1.0, 1.0, 1.4).max() < 1e-9


def test_the_causal_reference_falls_behind_a_line_faster_than_vmax():
    # 2 m/s against vmax 1.5 m/s, starting on it: the gap opens at 0.5 m/s from the start (the
    # first 10 ms step already clips the speed), so the error at time t is 0.5 t.
    t = np.arange(0.0, 10.0, 0.1)
    line = np.column_stack([2.0 * t, np.zeros_like(t), np.ones_like(t)])
    errors = causal_reference_tracking(t, line, 1.5, 1.0, 1.0, 1.4)
    np.testing.assert_allclose(errors, 0.5 * t, atol=1e-9)


def test_the_causal_reference_lags_a_circle_as_a_linear_second_order_system():
    # Within the limits the error e = d - p obeys e'' + kd e' + kp e = d'': on a circle of radius
    # R at rate w its steady amplitude is R w^2 / |kp - w^2 + i kd w| (hand: 0.3143 m here).
    R, w, kp, kd = 3.5, 0.3, 1.0, 1.4
    t = np.arange(0.0, 60.0, 0.01)
    circle = np.column_stack([R * np.cos(w * t), R * np.sin(w * t), np.full_like(t, 2.0)])
    velocity = np.column_stack([-R * w * np.sin(w * t), R * w * np.cos(w * t), np.zeros_like(t)])
    errors = causal_reference_tracking(t, circle, 1.5, 1.0, kp, kd, desired_velocity=velocity)
    expected = R * w**2 / abs(kp - w**2 + 1j * kd * w)
    assert expected == pytest.approx(0.3143, abs=1e-4)
    assert np.median(errors[t > 30.0]) == pytest.approx(expected, rel=0.01)


def test_the_best_causal_reference_is_no_better_than_the_floor_and_names_bad_input():
    # Knowing only the present cannot beat knowing the future (the floor), on the speed-limited
    # circle of the floor's test.
    t, d = _circle(3.5, 0.6, 30.0)
    errors, _ = best_causal_reference(t, d, 1.5, 1.0)
    floor = best_possible_tracking(t, d, 1.5, 1.0)
    assert errors[t > 15.0].mean() >= np.median(floor) - 0.01
    # Within the limits (R 3.5, w 0.3) the linear amplitude R w^2 / |kp - w^2 + i kd w| falls as
    # kp rises, so the grid's stiffest natural frequency wins: w_n 3 (kp 9), by hand 0.0347 m at
    # damping 1 (kd 6) and 0.0350 m at 0.7 (kd 4.2), 1 % apart, too close to call against the lag
    # its backward-difference velocity adds (samples every 5 ms keep that lag small); the
    # reported error is that amplitude.
    t = np.arange(0.0, 60.0, 0.005)
    d = np.column_stack([3.5 * np.cos(0.3 * t), 3.5 * np.sin(0.3 * t), np.full_like(t, 2.0)])
    errors, (kp, kd) = best_causal_reference(t, d, 1.5, 1.0)
    assert kp == pytest.approx(9.0) and kd in (pytest.approx(4.2), pytest.approx(6.0))
    expected = 3.5 * 0.3**2 / abs(kp - 0.3**2 + 1j * kd * 0.3)
    assert 0.0346 < expected < 0.0351
    assert np.median(errors[t > 30.0]) == pytest.approx(expected, rel=0.05)
    with pytest.raises(ValueError, match="finite"):
        causal_reference_tracking(t, np.where(t[:, None] > 0.5, np.nan, d), 1.5, 1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="positive"):
        causal_reference_tracking(t, d, 1.5, 1.0, 0.0, 1.0)
