"""Scale, depth and localization math (paper Eq. 1-6) against synthetic ground truth."""

import numpy as np
import pytest

from ttl_drake import skeleton as sk
from ttl_drake.localization.scale_math import (
    errors_in_variables_fit,
    estimate_scale,
    normalized_stature,
    scale_anchored,
    scale_eq5,
    scale_errors_in_variables,
    scale_least_squares,
    scale_ratios,
    scale_spread_limit,
    scale_with_smoothness,
    subject_position,
    weak_perspective_translation,
)
from ttl_drake.motion.clips import load_clip, retarget_height
from ttl_drake.world.gimbal import camera_rotation, look_angles

F = 772.0  # 1280x720 at 50 deg vertical field of view


def _body(height=1.75, frame=0, clip="walk"):
    c = retarget_height(load_clip(clip), height)
    return c.positions[frame] - np.array([*sk.mid_hip(c.positions[frame])[:2], 0.0])


def _camera(p_W, target):
    yaw, pitch = look_angles(p_W, target)
    return camera_rotation(yaw, pitch).matrix(), np.asarray(p_W, float)


def _to_camera(R, T, joints_W):
    return (joints_W - T) @ R  # R^T (p - T) row-wise


def _project(P_C, weak=False):
    """Pinhole (or weak perspective: every joint at the centroid's depth), written out by hand."""
    z = np.full(len(P_C), P_C[:, 2].mean()) if weak else P_C[:, 2]
    return F * P_C[:, :2] / z[:, None]


def _sideways_frames(
    distance, displacement=1.2, frames=15, height=1.75, nav_noise=0.0, px_noise=0.0, weak=False, seed=0
):
    """A static subject; the camera slides sideways at 2.5 m altitude aiming at it (the paper manoeuvre)."""
    rng = np.random.default_rng(seed)
    body = _body(height)
    centre = body.mean(axis=0)
    R_w, T_hat, T_w, statures = [], [], [], []
    for s in np.linspace(-displacement / 2, displacement / 2, frames):
        p = np.array([-distance, s, 2.5])
        R, T = _camera(p, centre)
        P_C = _to_camera(R, T, body)
        uv = _project(P_C, weak) + rng.normal(0, px_noise, (14, 2))
        P_hat = sk.normalize_pose(P_C)
        T_hat.append(weak_perspective_translation(uv, P_hat, F, F))
        R_w.append(R)
        T_w.append(T + rng.normal(0, nav_noise, 3))
        statures.append(normalized_stature(P_hat))
    alpha_true = np.std(body - body.mean(axis=0))  # the normalization's divisor
    return np.array(R_w), np.array(T_hat), np.array(T_w), np.array(statures), alpha_true, centre


def test_weak_perspective_translation_is_exact_under_weak_perspective():
    body = _body()
    R, T = _camera([-5.0, 1.0, 3.0], body.mean(axis=0))
    P_C = _to_camera(R, T, body)
    alpha = np.std(P_C - P_C.mean(axis=0))
    T_hat = weak_perspective_translation(_project(P_C, weak=True), sk.normalize_pose(P_C), F, F)
    np.testing.assert_allclose(alpha * T_hat, P_C.mean(axis=0), rtol=1e-9, atol=1e-12)


def test_weak_perspective_translation_close_under_full_perspective():
    body = _body()
    R, T = _camera([-5.0, 1.0, 3.0], body.mean(axis=0))
    P_C = _to_camera(R, T, body)
    alpha = np.std(P_C - P_C.mean(axis=0))
    T_hat = weak_perspective_translation(_project(P_C), sk.normalize_pose(P_C), F, F)
    assert np.linalg.norm(alpha * T_hat - P_C.mean(axis=0)) / 5.0 < 0.02


def test_flipped_pose_is_rejected():
    body = _body()
    R, T = _camera([-5.0, 0.0, 2.0], body.mean(axis=0))
    P_C = _to_camera(R, T, body)
    with pytest.raises(ValueError, match="weak-perspective"):
        weak_perspective_translation(-_project(P_C), sk.normalize_pose(P_C), F, F)


@pytest.mark.parametrize(
    "estimator", [scale_errors_in_variables, scale_anchored, scale_least_squares, scale_eq5]
)
def test_exact_scale_and_position_from_noise_free_weak_projections(estimator):
    R_w, T_hat, T_w, _, alpha_true, centre = _sideways_frames(5.0, weak=True)
    alpha = estimator(R_w, T_hat, T_w)
    assert alpha == pytest.approx(alpha_true, rel=1e-9)
    for R, Th, T in zip(R_w, T_hat, T_w, strict=True):
        np.testing.assert_allclose(subject_position(alpha, R, Th, T), centre, atol=1e-9)


def test_height_from_normalized_stature():
    # The chain-based stature of the true (metric) pose, times nothing, is the subject's height
    # within the anthropometric ankle-height prior (3.9 % of stature vs the clip's own 3.1 %).
    for h in (1.5, 1.75, 2.1):
        assert normalized_stature(_body(h)) == pytest.approx(h, rel=0.015)
    R_w, T_hat, T_w, statures, _, _ = _sideways_frames(5.0, height=1.62, weak=True)
    est = estimate_scale(R_w, T_hat, T_w, statures)
    assert est.valid and est.height == pytest.approx(1.62, rel=0.015)


def test_full_eq1_is_exact_under_full_perspective():
    # With perspective projections of a static subject, F = G = 0 at the truth: Eq. 1 recovers it
    # exactly, starting from the (weak-perspective-biased) closed form.
    rng = np.random.default_rng(1)
    body = _body()
    centre = body.mean(axis=0)
    p_v, P_hat, R_w, T_w = [], [], [], []
    for s in np.linspace(-0.6, 0.6, 15):
        R, T = _camera([-4.0, s, 2.5], centre + rng.normal(0, 0.05, 3))
        P_C = _to_camera(R, T, body)
        p_v.append(_project(P_C))
        P_hat.append(sk.normalize_pose(P_C))
        R_w.append(R)
        T_w.append(T)
    alpha_true = np.std(body - body.mean(axis=0))
    T_hat = np.array([weak_perspective_translation(a, b, F, F) for a, b in zip(p_v, P_hat, strict=True)])
    alpha0 = scale_least_squares(np.array(R_w), T_hat, np.array(T_w))
    alpha, T = scale_with_smoothness(
        np.array(p_v), np.array(P_hat), np.array(R_w), np.array(T_w), F, F, 1e3, alpha0
    )
    assert abs(alpha0 / alpha_true - 1) > 1e-4  # the closed form is biased here...
    assert alpha == pytest.approx(alpha_true, rel=1e-6)  # ...Eq. 1 is not


def _median_localization_error(distance, nav_noise, trials=40):
    errors = []
    for seed in range(trials):
        R_w, T_hat, T_w, statures, _, centre = _sideways_frames(
            distance, nav_noise=nav_noise, px_noise=1.5, seed=seed
        )
        alpha = scale_anchored(R_w, T_hat, T_w)
        # Localize with the last frame's (noisy) navigation pose, as the pipeline does after init.
        errors.append(np.linalg.norm(subject_position(alpha, R_w[-1], T_hat[-1], T_w[-1]) - centre))
    return float(np.median(errors))


def test_error_grows_with_nav_noise_and_distance_like_fig3():
    assert _median_localization_error(5.0, 0.12) > _median_localization_error(5.0, 0.0)
    assert _median_localization_error(11.0, 0.08) > _median_localization_error(3.0, 0.08)


def test_out_of_range_height_invalidates_the_window():
    R_w, T_hat, T_w, statures, _, _ = _sideways_frames(5.0, weak=True)
    est = estimate_scale(R_w, T_hat, T_w, statures * 1.5)  # a 2.6 m "subject"
    assert not est.valid and "height" in est.reason


def test_no_camera_motion_invalidates_the_window():
    R_w, T_hat, T_w, statures, _, _ = _sideways_frames(5.0, displacement=0.05, weak=True)
    est = estimate_scale(R_w, T_hat, T_w, statures)
    assert not est.valid and "moved" in est.reason


def test_noisy_ratios_fail_the_variance_check():
    R_w, T_hat, T_w, statures, _, _ = _sideways_frames(5.0, nav_noise=0.6, seed=3)
    assert np.var(scale_ratios(R_w, T_hat, T_w)) > 0.4
    # The ratio variance is the window's, whatever the estimator; anchored's alpha here is in the
    # height range, so the variance is what rejects the window.
    est = estimate_scale(R_w, T_hat, T_w, statures, method="anchored")
    assert not est.valid and "variance" in est.reason
    # A clean window passes the same check.
    R_w, T_hat, T_w, statures, _, _ = _sideways_frames(5.0, nav_noise=0.02, px_noise=1.0, seed=3)
    assert estimate_scale(R_w, T_hat, T_w, statures).valid


def test_anchored_beats_per_step_estimators_under_pixel_noise():
    errors = {f: [] for f in (scale_anchored, scale_least_squares, scale_eq5)}
    for seed in range(30):
        R_w, T_hat, T_w, _, alpha_true, _ = _sideways_frames(5.0, nav_noise=0.04, px_noise=1.5, seed=seed)
        for f in errors:
            errors[f].append(abs(f(R_w, T_hat, T_w) / alpha_true - 1))
    medians = {f.__name__: np.median(e) for f, e in errors.items()}
    assert medians["scale_anchored"] < 0.05
    assert medians["scale_anchored"] < min(medians["scale_least_squares"], medians["scale_eq5"])


def _with_depth_noise(T_hat, share, rng):
    """Each frame's reference point moved along its camera ray by share x its range (the lifted
    pose's depth error: T_hat = gamma (x, y, 1) scales as a whole with the depth gamma)."""
    return T_hat * (1.0 + rng.normal(0, share, (len(T_hat), 1)))


def _noisy_window(seed, depth_share, nav_noise, noise_seed):
    """The sideways window of ``seed`` (5 m, weak perspective) with depth noise on each reference
    point and navigation noise (0: none) from ``noise_seed``: (R_w, T_hat clean, T_hat noisy,
    T_w noisy, alpha_true)."""
    rng = np.random.default_rng(noise_seed)
    R_w, T_hat, T_w, _, alpha_true, _ = _sideways_frames(5.0, weak=True, seed=seed)
    noisy = _with_depth_noise(T_hat, depth_share, rng)
    T_nav = T_w + rng.normal(0, nav_noise, T_w.shape) if nav_noise else T_w
    return R_w, T_hat, noisy, T_nav, alpha_true


def test_depth_noise_biases_the_anchored_scale_low_by_the_attenuation_factor():
    # Errors in the regressor q_t = R_t T_hat_t shrink least squares by S / (S + N): S the signal's
    # sum of squares about its mean, N the noise's, (n - 1) x its per-frame variance (worked by
    # hand from E[sum |q - q_bar|^2]). The errors-in-variables estimate has no such bias.
    ratios = {"anchored": [], "eiv": [], "predicted": []}
    for seed in range(40):
        R_w, T_hat, noisy, T_nav, alpha_true = _noisy_window(seed, 0.05, 0.04, noise_seed=seed)
        q_clean = np.einsum("tij,tj->ti", R_w, T_hat)
        signal = np.sum((q_clean - q_clean.mean(axis=0)) ** 2)
        noise = (len(T_hat) - 1) * np.mean(np.sum(q_clean**2, axis=1)) * 0.05**2
        ratios["anchored"].append(scale_anchored(R_w, noisy, T_nav) / alpha_true)
        ratios["eiv"].append(scale_errors_in_variables(R_w, noisy, T_nav, nav_sigma=0.04) / alpha_true)
        ratios["predicted"].append(signal / (signal + noise))
    median = {k: float(np.median(v)) for k, v in ratios.items()}
    assert median["predicted"] < 0.85  # the case matters: a 1.2 m baseline at 5 m
    assert median["anchored"] == pytest.approx(median["predicted"], abs=0.04)
    assert median["eiv"] == pytest.approx(1.0, abs=0.03)


def test_errors_in_variables_tolerates_misjudged_noise():
    # Twice the depth noise it assumes (10 % against 5 %), and no navigation noise where it
    # assumes 0.04 m: it errs low by about a tenth (under-weighting the regressor's noise), where
    # least squares loses two thirds.
    eiv, anchored = [], []
    for seed in range(40):
        R_w, _, noisy, T_w, alpha_true = _noisy_window(seed, 0.10, 0.0, noise_seed=100 + seed)
        eiv.append(scale_errors_in_variables(R_w, noisy, T_w, nav_sigma=0.04) / alpha_true)
        anchored.append(scale_anchored(R_w, noisy, T_w) / alpha_true)
    assert 0.85 < np.median(eiv) < 1.0
    assert np.median(anchored) < 0.4


def test_errors_in_variables_sigma_matches_the_spread_over_repeated_windows():
    # The fit's 1-sigma (the cost's curvature) against the spread of alpha over 200 windows with
    # the noise it models (5 % depth along each ray, 4 cm navigation): the same within a quarter.
    alphas, sigmas = [], []
    for seed in range(200):
        R_w, _, noisy, T_nav, alpha_true = _noisy_window(seed, 0.05, 0.04, noise_seed=1000 + seed)
        alpha, sigma = errors_in_variables_fit(R_w, noisy, T_nav, 0.04)
        alphas.append(alpha / alpha_true)
        sigmas.append(sigma / alpha_true)
    spread = np.std(alphas)
    assert 0.75 < np.median(sigmas) / spread < 1.33, (np.median(sigmas), spread)


def test_camera_travel_is_the_windows_spread_not_its_first_to_last_distance():
    from ttl_drake.localization.scale_math import camera_travel

    # Out 1 m east and back: first-to-last 0, the baseline 1 m.
    there_and_back = [[0, 0, 2], [0.5, 0, 2], [1.0, 0, 2], [0.5, 0, 2], [0.0, 0, 2]]
    assert camera_travel(there_and_back) == pytest.approx(1.0)
    # An L: 3 m then 4 m: the largest distance is the hypotenuse, 5 m.
    assert camera_travel([[0, 0, 0], [3, 0, 0], [3, 4, 0]]) == pytest.approx(5.0)
    assert camera_travel([[1, 2, 3]]) == 0.0


def test_scale_spread_under_navigation_noise_is_the_manoeuvres_information_limit():
    # Exact poses and pixels, only the navigation positions noisy (sigma per axis, white per
    # frame, as Fig. 3's): the scale is seen only through the camera's sideways travel, so the
    # best unbiased fit of T_t = P - alpha q_t has the relative spread, worked by hand,
    # sigma / (alpha sqrt(sum_t |q_t - q_bar|^2)) = sigma / (D sqrt(sum_i (s_i - 1/2)^2)), with
    # s_i = i / 14 over 15 frames: 0.12 / (1.2 * 1.1952) = 8.37 % (a median height error of
    # 0.674 * 8.37 % * 1.8 m = 10.2 cm for the paper's model, at any distance).
    sigma, displacement, frames = 0.12, 1.2, 15
    bound = scale_spread_limit(sigma, displacement, frames)
    assert bound == pytest.approx(0.0837, abs=1e-4)
    anchored, eiv = [], []
    for seed in range(800):
        R_w, T_hat, T_w, _, alpha_true, _ = _sideways_frames(
            5.0, displacement, frames, nav_noise=sigma, weak=True, seed=seed
        )
        anchored.append(scale_anchored(R_w, T_hat, T_w) / alpha_true)
        eiv.append(scale_errors_in_variables(R_w, T_hat, T_w, sigma) / alpha_true)
    # The least-squares fit is that estimator: its spread is the bound (800 windows: +-2.5 % at
    # one standard error) and it is unbiased.
    assert 0.9 < np.std(anchored) / bound < 1.1, np.std(anchored)
    assert abs(np.mean(anchored) - 1.0) < 4 * bound / np.sqrt(800)
    # The pipeline's fit (it also weighs each fix's depth noise, so it is a little biased and may
    # spread a few percent less): near the bound, not above it by more than a fifth.
    assert 0.85 < np.std(eiv) / bound < 1.2, np.std(eiv)
    assert abs(np.mean(eiv) - 1.0) < 0.03
