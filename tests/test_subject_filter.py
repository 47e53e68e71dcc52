"""SubjectStateEstimator: the Kalman math against closed forms and batch least squares, and the
system's gating, latency compensation, restarts and loss against synthetic ground truth."""

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator

from ttl_drake.localization.camera_pose_history import PoseHistory
from ttl_drake.localization.localizer import LOC_SIZE, LocalizationStatus
from ttl_drake.localization.subject_filter import (
    STATE_ACCEPTED,
    STATE_POSITION,
    STATE_POSITION_STD,
    STATE_REJECTED,
    STATE_STATUS,
    STATE_VELOCITY,
    STATE_VELOCITY_STD,
    SubjectFilterConfig,
    SubjectStateEstimator,
    fix_covariance,
    predict,
    update,
)


def test_prediction_moves_at_the_velocity_and_grows_by_the_white_acceleration_noise():
    x = np.array([1.0, 2.0, 3.0, 0.5, -1.0, 0.0])
    x1, P1 = predict(x, np.zeros((6, 6)), 2.0, 1.0)
    np.testing.assert_allclose(x1, [2.0, 0.0, 3.0, 0.5, -1.0, 0.0])
    # Hand-worked: q = 1, dt = 2 gives [[dt^3/3, dt^2/2], [dt^2/2, dt]] = [[8/3, 2], [2, 2]] per axis.
    np.testing.assert_allclose(P1[0, 0], 8 / 3)
    np.testing.assert_allclose(P1[0, 3], 2.0)
    np.testing.assert_allclose(P1[3, 3], 2.0)
    assert P1[0, 1] == 0.0  # axes independent


def test_a_fix_is_long_along_the_line_of_sight_and_thin_across_it():
    R = fix_covariance([0.0, 10.0, 0.0], [0.0, 0.0, 0.0], 0.01, 0.04)
    # 10 m range: 0.4 m along y (the ray), 0.1 m across.
    np.testing.assert_allclose(R, np.diag([0.01, 0.16, 0.01]), atol=1e-12)


def test_recursive_filter_equals_batch_least_squares_with_the_same_prior():
    """With no process noise the Kalman filter is recursive least squares: after N fixes its
    estimate is the batch fit of p0 + v t to all of them with the filter's own prior (the first
    fix for p0, v ~ N(0, sigma_v^2)), solved here independently by normal equations."""
    rng = np.random.default_rng(3)
    times = np.linspace(0.0, 3.0, 14)
    truth_p0, truth_v = np.array([1.0, 5.0, 0.9]), np.array([0.4, -0.2, 0.0])
    sigma, sigma_v = 0.2, 1.0
    z = truth_p0 + np.outer(times, truth_v) + rng.normal(0, sigma, (len(times), 3))
    R = sigma**2 * np.eye(3)
    P = np.zeros((6, 6))
    P[:3, :3], P[3:, 3:] = R, sigma_v**2 * np.eye(3)
    x = np.concatenate([z[0], np.zeros(3)])
    for i in range(1, len(times)):
        x, P = predict(x, P, times[i] - times[i - 1], 0.0)
        x, P, accepted, _ = update(x, P, z[i], R, np.inf)
        assert accepted
    # Batch, per axis: unknowns (p0, v); rows are the fixes (the first one doubles as p0's prior)
    # and the velocity prior.
    A = np.vstack([np.column_stack([np.ones_like(times), times]) / sigma, [0.0, 1.0 / sigma_v]])
    for axis in range(3):
        b = np.concatenate([z[:, axis] / sigma, [0.0]])
        # The filter's prior p0 = z[0] is the first fix itself: counted once, as a row above.
        p0, v = np.linalg.lstsq(A, b, rcond=None)[0]
        assert x[axis] == pytest.approx(p0 + v * times[-1], abs=1e-9)
        assert x[3 + axis] == pytest.approx(v, abs=1e-9)


def test_a_fix_beyond_the_gate_changes_nothing():
    x, P = np.zeros(6), np.eye(6) * 0.01
    R = 0.01 * np.eye(3)
    x1, P1, accepted, d2 = update(x, P, [1.0, 0.0, 0.0], R, 16.27)
    # Innovation 1 m, S = 0.02 I: d2 = 1 / 0.02 = 50.
    assert not accepted and d2 == pytest.approx(50.0)
    assert x1 is x and P1 is P
    _, _, accepted, d2 = update(x, P, [0.5, 0.0, 0.0], R, 16.27)
    assert accepted and d2 == pytest.approx(12.5)


CAMERA = np.array([0.0, -5.0, 2.0])


def _history(t_end=20.0):
    t = np.arange(0.0, t_end, 0.02)
    rows = np.column_stack([t, np.tile(np.eye(3).ravel(), (len(t), 1)), np.tile(CAMERA, (len(t), 1))])
    return PoseHistory(rows)


def _fix(p, t_fix, height=1.75):
    v = np.full(LOC_SIZE, np.nan)
    v[0:3], v[3], v[4], v[5] = p, height, LocalizationStatus.LOCALIZED, t_fix
    return v


class Harness:
    """The estimator alone, fed fixes by hand: each fix arrives ``latency`` after its capture."""

    def __init__(self, period=0.2, config=None, lost_timeout=1.0):
        self.system = SubjectStateEstimator(period, config, lost_timeout=lost_timeout, offset=0.01)
        self.sim = Simulator(self.system)
        self.context = self.sim.get_mutable_context()
        self.system.GetInputPort("camera_pose_history").FixValue(self.context, AbstractValue.Make(_history()))
        self.system.GetInputPort("localization").FixValue(self.context, np.full(LOC_SIZE, np.nan))
        self.sim.Initialize()

    def feed(self, fix, until):
        self.system.GetInputPort("localization").FixValue(self.context, fix)
        self.sim.AdvanceTo(until)
        return self.system.GetOutputPort("subject_state").Eval(self.context).copy()

    def localization(self):
        return self.system.GetOutputPort("localization").Eval(self.context).copy()


def _walk(t):
    return np.array([0.0, 0.0, 0.95]) + np.array([0.8, 0.3, 0.0]) * t


def test_a_walking_subject_is_tracked_ahead_of_the_late_fixes_and_smoother_than_them():
    rng = np.random.default_rng(0)
    h = Harness()
    latency, raw_errors, filtered_errors, raw_steps, filtered_steps = 0.35, [], [], [], []
    last_raw = last_filtered = None
    for k in range(60):
        now = 0.2 * k + 0.6
        capture = now - latency
        R = fix_covariance(_walk(capture), CAMERA, 0.01, 0.04)
        z = rng.multivariate_normal(_walk(capture), R)
        out = h.feed(_fix(z, capture), now + 0.02)  # the filter runs just after the fix arrives
        if k >= 15:  # after it has converged
            raw_errors.append(np.linalg.norm(z - _walk(now)))  # a raw fix is what it was then
            filtered_errors.append(np.linalg.norm(out[STATE_POSITION] - _walk(now + 0.01)))
            if last_raw is not None:
                true_step = _walk(now) - _walk(now - 0.2)
                raw_steps.append(np.linalg.norm(z - last_raw - true_step))
                filtered_steps.append(np.linalg.norm(out[STATE_POSITION] - last_filtered - true_step))
            last_raw, last_filtered = z, out[STATE_POSITION]
    assert out[STATE_STATUS] == LocalizationStatus.LOCALIZED
    assert out[STATE_ACCEPTED] == 60 and out[STATE_REJECTED] == 0
    # The velocity is the walk's (0.8, 0.3, 0) m/s within three of its reported deviations (depth
    # noise of 0.2 m a frame at 5 Hz leaves the speed along the ray known to a few dm/s only).
    velocity_error = np.abs(out[STATE_VELOCITY] - [0.8, 0.3, 0.0])
    assert np.all(velocity_error < 3 * out[STATE_VELOCITY_STD]), (velocity_error, out[STATE_VELOCITY_STD])
    # Raw fixes are 0.35 s late (0.30 m at 0.85 m/s) plus their noise; the prediction is neither.
    assert np.median(filtered_errors) < 0.6 * np.median(raw_errors)
    assert np.median(filtered_steps) < 0.5 * np.median(raw_steps)
    # The reported spread covers the error about as often as a 3-D Gaussian should.
    within = [e < 2 * np.linalg.norm(out[STATE_POSITION_STD]) for e in filtered_errors]
    assert np.mean(within) > 0.8
    # The `localization` port is the same estimate in the localizer's layout.
    loc = h.localization()
    np.testing.assert_allclose(loc[0:3], out[STATE_POSITION])
    assert loc[3] == 1.75 and loc[4] == LocalizationStatus.LOCALIZED


def test_outliers_are_rejected_and_counted_and_three_in_a_row_restart_the_filter():
    h = Harness()
    p = np.array([1.0, 0.0, 0.95])
    for k in range(10):
        out = h.feed(_fix(p, 0.2 * k), 0.2 * k + 0.05)
    wrong = p + np.array([0.0, 4.0, 0.0])  # a 4 m depth jump (a wrong detection)
    out = h.feed(_fix(wrong, 2.0), 2.05)
    assert out[STATE_REJECTED] == 1 and out[STATE_ACCEPTED] == 10
    np.testing.assert_allclose(out[STATE_POSITION], p, atol=0.02)
    out = h.feed(_fix(p, 2.2), 2.25)  # back to normal: accepted, the count of rejections stays
    assert out[STATE_ACCEPTED] == 11 and out[STATE_REJECTED] == 1
    # The subject really is elsewhere (the filter was wrong): after three rejections in a row the
    # fourth fix restarts it there.
    for k, t in enumerate([2.4, 2.6, 2.8]):
        out = h.feed(_fix(wrong, t), t + 0.05)
        assert out[STATE_REJECTED] == 2 + k
    out = h.feed(_fix(wrong, 3.0), 3.05)
    np.testing.assert_allclose(out[STATE_POSITION], wrong, atol=1e-9)


def test_a_new_scale_restarts_at_the_fix_and_no_fix_for_the_timeout_is_lost():
    h = Harness()
    p = np.array([1.0, 0.0, 0.95])
    for k in range(10):
        out = h.feed(_fix(p, 0.2 * k), 0.2 * k + 0.05)
    # A new scale window says 1.60 m: every fix moves 9 % closer along its ray at once.
    closer = CAMERA + (p - CAMERA) * 1.60 / 1.75
    out = h.feed(_fix(closer, 2.0, height=1.60), 2.05)
    np.testing.assert_allclose(out[STATE_POSITION], closer, atol=0.01)
    assert out[3] == 1.60 and out[STATE_REJECTED] == 0
    # Nothing new: LOCALIZED until 1 s after the last fix, then LOST, held where it was.
    out = h.feed(_fix(closer, 2.0, height=1.60), 2.9)
    assert out[STATE_STATUS] == LocalizationStatus.LOCALIZED
    out = h.feed(_fix(closer, 2.0, height=1.60), 3.5)
    assert out[STATE_STATUS] == LocalizationStatus.LOST
    np.testing.assert_allclose(out[STATE_POSITION], closer, atol=0.02)


def test_nothing_before_the_first_fix_and_unusable_fixes_are_ignored():
    h = Harness()
    out = h.feed(np.full(LOC_SIZE, np.nan), 1.0)
    assert out[STATE_STATUS] == LocalizationStatus.INITIALIZING and np.isnan(out[0])
    initializing = _fix([1.0, 0.0, 0.9], 0.5)
    initializing[4] = LocalizationStatus.INITIALIZING
    out = h.feed(initializing, 1.5)
    nan_fix = _fix([np.nan, 0.0, 0.9], 1.2)
    out = h.feed(nan_fix, 2.0)
    assert out[STATE_STATUS] == LocalizationStatus.INITIALIZING and out[STATE_ACCEPTED] == 0
    # A fix whose capture time has no navigation pose cannot be weighed: rejected, not used.
    out = h.feed(_fix([1.0, 0.0, 0.9], 25.0), 2.5)
    assert out[STATE_ACCEPTED] == 0 and out[STATE_REJECTED] == 1


def test_the_prediction_stops_at_its_horizon():
    h = Harness(config=SubjectFilterConfig(max_prediction=0.5), lost_timeout=5.0)
    for k in range(20):
        out = h.feed(_fix(_walk(0.2 * k), 0.2 * k), 0.2 * k + 0.05)
    out = h.feed(_fix(_walk(3.8), 3.8), 6.0)  # 2.2 s with no new fix
    # Predicted 0.5 s past the last fix at 0.85 m/s, not 2.2 s.
    np.testing.assert_allclose(out[STATE_POSITION], _walk(4.3), atol=0.05)


def test_a_lost_subject_is_held_then_reacquired_where_it_reappears():
    h = Harness()
    p = np.array([1.0, 0.0, 0.95])
    for k in range(10):
        out = h.feed(_fix(p, 0.2 * k), 0.2 * k + 0.05)
    out = h.feed(_fix(p, 1.8), 5.0)  # no detection for 3 s: lost, held where it was
    assert out[STATE_STATUS] == LocalizationStatus.LOST
    np.testing.assert_allclose(out[STATE_POSITION], p, atol=0.05)
    elsewhere = p + np.array([2.0, 1.5, 0.0])  # it walked off while unseen
    reacquired_after = None
    for fixes, t in enumerate([5.2, 5.4, 5.6, 5.8], start=1):
        out = h.feed(_fix(elsewhere, t), t + 0.05)
        if out[STATE_STATUS] == LocalizationStatus.LOCALIZED and np.linalg.norm(out[0:3] - elsewhere) < 0.1:
            reacquired_after = fixes
            break
    # Within four fixes: at worst three rejections, then the fourth restarts the filter there.
    assert reacquired_after is not None and reacquired_after <= 4
