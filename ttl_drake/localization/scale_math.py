"""Scale, depth and position of the subject from a moving camera (paper Sec. III-B, III-C).

Notation follows the paper:

* ``p_v``: the 2D joints in the image frame v (pixels, origin at the principal point).
* ``P_hat``: the normalized 3D pose in camera coordinates (zero mean, unit std; from the lifter).
* ``alpha``: the scale from normalized units to metres (one per subject).
* ``T_hat``: the pose's centroid in camera coordinates divided by alpha (Eq. 3), so the camera-
  frame centroid is ``alpha * T_hat``.
* ``R_w, T_w``: the camera's rotation and position in world (from the drone's navigation system
  and the gimbal), i.e. X_WC.

The subject's world position is the centroid of its joints (``alpha R_w T_hat + T_w``, Eq. 6).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ttl_drake import skeleton as sk
from ttl_drake.motion.bodies import tree_lengths, upright_stature

ANKLE_HEIGHT_FRACTION = sk.ANKLE_HEIGHT_FRACTION
# The paper's plausible stature range for an adult [m].
HEIGHT_RANGE = (1.4, 2.2)
# The paper's threshold on the variance of the per-step scale ratios (Eq. 5), in the paper's
# units: metres per unit of the zero-mean, unit-std normalized pose (about 0.32 for a 1.75 m
# person), so 0.4 rejects windows whose steps are dominated by noise. (Dividing by the mean would
# not work: ratios of pure noise have a relative variance of only ~0.2.)
RATIO_VARIANCE_THRESHOLD = 0.4


def weak_perspective_translation(p_v: np.ndarray, P_hat: np.ndarray, fx: float, fy: float) -> np.ndarray:
    """T_hat (Eq. 3): the camera-frame centroid of the joints per unit of scale alpha.

    Weak perspective: every joint shares the centroid's depth T_z, so
    p_n - p_bar = (alpha / T_z) H (P_hat_n - P_bar). The least-squares image scale
    s = alpha / T_z gives gamma = 1 / s = sum |H dP|^2 / sum (p_n - p_bar) . H dP, the depth
    T_z = alpha gamma, and the centroid's image position p_bar sets its x and y:
    T_hat = (gamma p_bar_x / fx, gamma p_bar_y / fy, gamma). (The paper's Eq. 3 adds P_bar to
    x and y to get the translation of the pose's origin instead of its centroid; a normalized
    pose has P_bar = 0, so the two agree.)

    Args:
        p_v: (N, 2) joints in pixels relative to the principal point.
        P_hat: (N, 3) normalized 3D joints in camera coordinates (x right, y down, z forward).
    Raises:
        ValueError: if the pose projects to a point or flips (no positive image scale).
    """
    p_v, P_hat = np.asarray(p_v, float), np.asarray(P_hat, float)
    H = np.array([[fx, 0.0, 0.0], [0.0, fy, 0.0]])
    p_bar = p_v.mean(axis=0)
    HdP = (P_hat - P_hat.mean(axis=0)) @ H.T
    denominator = np.sum((p_v - p_bar) * HdP)
    if not np.isfinite(denominator) or denominator <= 1e-9:
        raise ValueError("2D and 3D poses do not agree: no positive weak-perspective scale")
    gamma = np.sum(HdP**2) / denominator
    return np.array([gamma * p_bar[0] / fx, gamma * p_bar[1] / fy, gamma])


def subject_reference(
    p_v: np.ndarray, P_hat: np.ndarray, fx: float, fy: float, depth_bias: float = 1.0
) -> np.ndarray:
    """The pelvis (mid-hip) in camera coordinates per metre of stature, from one frame.

    Two changes to the paper's T_hat make alpha constant over a window of a moving body, as
    Eq. 1 assumes: (1) the pose is rescaled to unit stature (bone lengths, which posture does not
    change) instead of unit coordinate std (which grows when the arms go up), so alpha is the
    subject's height in metres; (2) the pelvis is used instead of the joints' centroid, which
    swings with the arms. ``depth_bias``: the lifter's measured depth ratio
    (``Skeleton3d.depth_bias``), divided out. Raises ValueError like weak_perspective_translation.
    """
    P = np.asarray(P_hat, float)
    P = P / normalized_stature(P)
    reference = weak_perspective_translation(p_v, P, fx, fy) + sk.mid_hip(P) - P.mean(axis=0)
    return reference / depth_bias


def subject_position(alpha: float, R_w: np.ndarray, T_hat: np.ndarray, T_w: np.ndarray) -> np.ndarray:
    """Eq. 6: the subject's world position P_w = alpha R_w T_hat + T_w."""
    return alpha * np.asarray(R_w) @ np.asarray(T_hat) + np.asarray(T_w)


@dataclass(frozen=True)
class ScaleEstimate:
    """One window's scale estimate and why it is (not) usable."""

    alpha: float
    height: float  # stature [m] = alpha x the normalized skeleton's stature
    valid: bool
    reason: str  # "ok", or what failed
    ratio_variance: float  # variance of the per-step ratios (Eq. 5 check)
    uncertainty: float  # 1-sigma of alpha: the fit's (errors in variables), else the ratio spread's


def _steps(R_w, T_hat, T_w):
    """Per-step camera-frame displacement directions d_t and camera displacements Delta_t (Eq. 4)."""
    q = np.einsum("tij,tj->ti", np.asarray(R_w, float), np.asarray(T_hat, float))  # R_t T_hat_t
    return np.diff(q, axis=0), np.diff(np.asarray(T_w, float), axis=0)


def scale_ratios(R_w, T_hat, T_w) -> np.ndarray:
    """The per-step ratios |T_{t-1} - T_t| / |R_t T_hat_t - R_{t-1} T_hat_{t-1}| averaged by Eq. 5."""
    d, delta = _steps(R_w, T_hat, T_w)
    return np.linalg.norm(delta, axis=1) / np.maximum(np.linalg.norm(d, axis=1), 1e-12)


def scale_eq5(R_w, T_hat, T_w) -> float:
    """Eq. 5: the mean of the per-step ratios."""
    return float(np.mean(scale_ratios(R_w, T_hat, T_w)))


def scale_least_squares(R_w, T_hat, T_w) -> float:
    """Eq. 4 solved in closed form: min_alpha sum |alpha d_t + Delta_t|^2 -> alpha = -sum d.Delta / sum |d|^2.

    Unlike Eq. 5 it weighs each step by how much it moved and uses the directions, so a step whose
    image motion is mostly noise counts little.
    """
    d, delta = _steps(R_w, T_hat, T_w)
    denominator = np.sum(d * d)
    if denominator <= 1e-12:
        return float("nan")
    return float(-np.sum(d * delta) / denominator)


def scale_anchored(R_w, T_hat, T_w) -> float:
    """Eq. 4 over all pairs of the window, not only consecutive frames: min over alpha and the
    subject's position P of sum_t |alpha R_t T_hat_t + T_t - P|^2 (the static-subject case of Eq. 1,
    where G = 0). Closed form: alpha = -sum (q_t - q_bar) . (T_t - T_bar) / sum |q_t - q_bar|^2.

    Why: the per-step differences of Eq. 4/5 compare 8 cm camera steps with the depth noise of
    each frame, and noise in the regressor biases alpha low (1.5 px of joint noise at 5 m: -35 %);
    spanning the whole 1.2 m manoeuvre makes the same noise a 0.3 % effect.
    """
    q = np.einsum("tij,tj->ti", np.asarray(R_w, float), np.asarray(T_hat, float))
    dq = q - q.mean(axis=0)
    dT = np.asarray(T_w, float) - np.mean(T_w, axis=0)
    denominator = np.sum(dq * dq)
    if denominator <= 1e-12:
        return float("nan")
    return float(-np.sum(dq * dT) / denominator)


# Noise of one frame's reference point (subject_reference x alpha), as shares of its range: along
# the camera ray (the weak-perspective depth from a lifted pose and noisy joints; the subject
# filter measured 8 % with BlazePose on rendered pixels, bias included) and across it (the image
# position of the pelvis). 5 % gave the least error in Fig. 3's trials (3 %: +17 %, 10 %: +11 % at
# 5 m), and the estimate is flat around it.
FIX_NOISE_ALONG_RAY = 0.05
FIX_NOISE_ACROSS_RAY = 0.005
# Navigation position noise per axis assumed when none is configured [m]: a GNSS/EKF position's
# frame-to-frame noise.
DEFAULT_NAV_SIGMA = 0.02


def scale_errors_in_variables(R_w, T_hat, T_w, nav_sigma: float = DEFAULT_NAV_SIGMA, **noise) -> float:
    """alpha of ``errors_in_variables_fit`` (see there; ``noise``: its along / across)."""
    return errors_in_variables_fit(R_w, T_hat, T_w, nav_sigma, **noise)[0]


def errors_in_variables_fit(
    R_w,
    T_hat,
    T_w,
    nav_sigma: float = DEFAULT_NAV_SIGMA,
    along: float = FIX_NOISE_ALONG_RAY,
    across: float = FIX_NOISE_ACROSS_RAY,
) -> tuple[float, float]:
    """(alpha, its 1-sigma) of the static-subject case of Eq. 1 with noise on both sides: the
    maximum likelihood of alpha for alpha q_t + T_t = P, where q_t = R_t T_hat_t carries the
    lifted pose's depth noise and T_t the navigation noise.

    Why: scale_anchored regresses the noise-free-looking camera positions on q_t. Noise in the
    regressor q_t inflates sum |q_t - q_bar|^2 and pulls alpha toward zero (errors-in-variables
    attenuation); the depth noise along each ray is mostly *across* the sideways baseline, so all
    of it counts. In Fig. 3's trials (5 m, 1.2 m baseline, sigma_nav 0.12 m) this bias was -8 cm of
    height with the true 3D pose and -36 cm with the lifted one; here it is -2 and -9 cm.

    For each t the residual r_t = alpha q_t + T_t - P has covariance
    C_t = (alpha |q_t|)^2 (along^2 u u^T + across^2 (I - u u^T)) + nav_sigma^2 I (u: the ray);
    minimizing sum_t r_t^T C_t^-1 r_t over P (a weighted mean) and alpha is the maximum-likelihood
    estimate of the functional model (each frame's true q_t a nuisance parameter), which is
    consistent where least squares is not. alpha is searched on a log grid about the anchored
    estimate, refined by finer grids. The cost is a chi-square in alpha, so its curvature at the
    minimum gives the variance, 2 / J''(alpha) (as good as the noise model; tested against the
    spread over repeated trials).
    """
    q = np.einsum("tij,tj->ti", np.asarray(R_w, float), np.asarray(T_hat, float))
    T = np.asarray(T_w, float)
    alpha0 = scale_anchored(R_w, T_hat, T_w)
    if not np.isfinite(alpha0) or alpha0 <= 0:
        return alpha0, float("nan")
    ranges2 = np.einsum("ti,ti->t", q, q)
    u = q / np.sqrt(ranges2)[:, None]
    along_ray = u[:, :, None] * u[:, None, :]  # u u^T
    nav = max(nav_sigma, 1e-6) ** 2

    def costs(alphas: np.ndarray) -> np.ndarray:
        # C_t has the eigenvalue (alpha |q_t| along)^2 + nav^2 along the ray u_t and the across one
        # on the plane across it, so C_t^-1 = u u^T / l_along + (I - u u^T) / l_across and every
        # term below is written with dot products along u_t, no 3 x 3 matrix per frame.
        squared_range = alphas[:, None] ** 2 * ranges2  # (G, T)
        w_along = 1.0 / (squared_range * along**2 + nav)
        w_across = 1.0 / (squared_range * across**2 + nav)
        r = alphas[:, None, None] * q + T  # (G, T, 3) residuals before P
        r_along = np.einsum("gti,ti->gt", r, u)
        Wr = w_across[..., None] * r + ((w_along - w_across) * r_along)[..., None] * u
        W_sum = np.einsum("gt,tij->gij", w_along - w_across, along_ray) + w_across.sum(axis=1)[
            :, None, None
        ] * np.eye(3)
        P = np.linalg.solve(W_sum, Wr.sum(axis=1)[..., None])[..., 0]  # (G, 3)
        e = r - P[:, None, :]
        e_along = np.einsum("gti,ti->gt", e, u)
        e2 = np.einsum("gti,gti->gt", e, e)
        return np.sum(w_along * e_along**2 + w_across * (e2 - e_along**2), axis=1)

    # A log grid about the anchored estimate (alpha0 e^-1 to alpha0 e), then grids ever finer
    # about the best point, each a vectorized evaluation: every round shrinks the bracket 40-fold,
    # so six leave alpha within 1e-10 of the minimum.
    log_alpha, half_width = np.log(alpha0), 1.0
    for _ in range(6):
        grid = log_alpha + np.linspace(-half_width, half_width, 81)
        log_alpha = grid[int(np.argmin(costs(np.exp(grid))))]
        half_width /= 40.0
    alpha = float(np.exp(log_alpha))
    step = 1e-3 * alpha
    j_minus, j_0, j_plus = costs(np.array([alpha - step, alpha, alpha + step]))
    curvature = (j_plus + j_minus - 2.0 * j_0) / step**2
    sigma = float(np.sqrt(2.0 / curvature)) if curvature > 0 else float("inf")
    return alpha, sigma


SCALE_METHODS = {
    "errors_in_variables": scale_errors_in_variables,
    "anchored": scale_anchored,
    "least_squares": scale_least_squares,
    "eq5": scale_eq5,
}


def scale_with_smoothness(
    p_v, P_hat, R_w, T_w, fx, fy, lam: float, alpha0: float, iterations: int = 15
) -> tuple:
    """Eq. 1: min over alpha, T_0..T_tau of F + lambda G, by Gauss-Newton from the closed form.

    F is the reprojection error of alpha P_hat_t + T_t under full perspective (pixels^2), G the
    squared world displacement of the subject between frames (m^2), so lambda is in px^2 / m^2.
    Returns (alpha, T (tau+1, 3) camera-frame centroids).
    """
    p_v, P_hat = np.asarray(p_v, float), np.asarray(P_hat, float)
    R_w, T_w = np.asarray(R_w, float), np.asarray(T_w, float)
    n = len(p_v)
    T_hat = np.array([weak_perspective_translation(p_v[t], P_hat[t], fx, fy) for t in range(n)])
    x = np.concatenate([[alpha0], (alpha0 * T_hat).ravel()])
    sqrt_lam = np.sqrt(lam)

    def residuals(x):
        alpha, T = x[0], x[1:].reshape(n, 3)
        X = alpha * P_hat + T[:, None, :]  # (n, N, 3) camera-frame joints
        z = np.maximum(X[..., 2], 1e-3)
        proj = np.stack([fx * X[..., 0] / z, fy * X[..., 1] / z], axis=-1)
        world = np.einsum("tij,tj->ti", R_w, T) + T_w
        return np.concatenate([(proj - p_v).ravel(), sqrt_lam * np.diff(world, axis=0).ravel()])

    for _ in range(iterations):
        r = residuals(x)
        # Forward-difference Jacobian: 1 + 3 (tau + 1) unknowns, cheap at tau = 15.
        J = np.empty((len(r), len(x)))
        for k in range(len(x)):
            h = 1e-6 * max(1.0, abs(x[k]))
            xk = x.copy()
            xk[k] += h
            J[:, k] = (residuals(xk) - r) / h
        step = np.linalg.lstsq(J, -r, rcond=None)[0]
        x = x + step
        if np.linalg.norm(step) < 1e-9 * (1 + np.linalg.norm(x)):
            break
    return float(x[0]), x[1:].reshape(n, 3)


def normalized_stature(P_hat: np.ndarray) -> float:
    """Stature of a (normalized) 3D pose in its own units (``bodies.upright_stature``: the
    ankle-knee-hip chain, hip centre to shoulder centre, shoulder centre to crown, plus the
    ankle's height). Bone lengths do not change with posture, so this works for a bending or
    dancing subject."""
    return float(upright_stature(tree_lengths(np.asarray(P_hat, float))))


MIN_TRAVEL = 0.2  # [m] of camera travel in a window (below it the baseline carries no scale)


def scale_spread_limit(nav_sigma: float, displacement: float, frames: int) -> float:
    """The smallest relative spread (standard deviation of alpha / alpha) any unbiased scale fit can
    have when the camera slides ``displacement`` [m] in a straight line at an even pace over
    ``frames`` frames with white navigation noise ``nav_sigma`` [m] per axis, even with exact poses:
    alpha is seen only through the travel, so the best unbiased fit of T_t = P - alpha q_t has
    std(alpha) / alpha = sigma / (alpha sqrt(sum_t |q_t - q_bar|^2)) = sigma / (D sqrt(sum_i (s_i -
    1/2)^2)), s_i = i / (frames - 1), as alpha |q_t - q_bar| is the camera's offset D |s_i - 1/2|
    (the Cramer-Rao bound of this linear Gaussian model). The stature's error is this times the
    stature; its median, 0.674 times that.

    Raises:
        ValueError: fewer than 2 frames or no displacement."""
    if frames < 2 or not displacement > 0:
        raise ValueError(f"need at least 2 frames and a positive displacement, got {frames}, {displacement}")
    s = np.arange(frames) / (frames - 1)
    return float(nav_sigma / (displacement * np.sqrt(np.sum((s - 0.5) ** 2))))


def camera_travel(T_w, chunk: int = 512) -> float:
    """How far the camera moved in a window: the largest distance between two of its positions (a
    window that goes out and comes back has its whole baseline, not its first-to-last distance).
    Rows are compared ``chunk`` at a time (|a - b|^2 = |a|^2 + |b|^2 - 2 a.b), so a whole
    recording's 18000 positions need megabytes, not the N x N x 3 array (8 GB)."""
    T = np.asarray(T_w, float).reshape(-1, 3)
    if len(T) < 2:
        return 0.0
    T = T - T.mean(axis=0)  # centred: the Gram form loses no precision far from the origin
    squared = np.einsum("ij,ij->i", T, T)
    largest = 0.0
    for start in range(0, len(T), chunk):
        block = T[start : start + chunk]
        d2 = squared[start : start + chunk, None] + squared[None, :] - 2.0 * block @ T.T
        largest = max(largest, float(d2.max()))
    return float(np.sqrt(max(largest, 0.0)))


def scale_of(method: str, R_w, T_hat, T_w, nav_sigma: float = DEFAULT_NAV_SIGMA) -> float:
    """alpha by the named method (``SCALE_METHODS``); nav_sigma matters to errors_in_variables."""
    return scale_and_sigma(method, R_w, T_hat, T_w, nav_sigma)[0]


def scale_and_sigma(method: str, R_w, T_hat, T_w, nav_sigma: float = DEFAULT_NAV_SIGMA) -> tuple:
    """(alpha, its 1-sigma) by the named method; the sigma is NaN for the least-squares methods,
    which have no noise model."""
    if method == "errors_in_variables":
        return errors_in_variables_fit(R_w, T_hat, T_w, nav_sigma)
    return SCALE_METHODS[method](R_w, T_hat, T_w), float("nan")


def estimate_scale(
    R_w,
    T_hat,
    T_w,
    statures,
    method: str = "errors_in_variables",
    unit_std_statures=None,
    nav_sigma: float = DEFAULT_NAV_SIGMA,
) -> ScaleEstimate:
    """Scale of one window with the paper's acceptance tests (height range, ratio variance).

    Args:
        R_w, T_hat, T_w: (tau+1, 3, 3), (tau+1, 3), (tau+1, 3) per frame.
        statures: statures of the window's poses in the units of T_hat (normalized_stature; 1 for
            poses rescaled to unit stature, see subject_reference). The height is alpha times their
            median.
        unit_std_statures: the statures of the same poses normalized to unit std, which converts
            the ratio variance to the paper's units; None if T_hat is already in those units.
        method: "errors_in_variables" (Eq. 1 for a static subject, noise on both sides),
            "anchored" (Eq. 4 over the whole window), "least_squares" (Eq. 4, consecutive frames)
            or "eq5" (the paper's ratio mean).
        nav_sigma: the navigation position noise per axis [m] (errors_in_variables).
    """
    ratios = scale_ratios(R_w, T_hat, T_w)
    alpha, sigma = scale_and_sigma(method, R_w, T_hat, T_w, nav_sigma)
    in_paper_units = 1.0 if unit_std_statures is None else float(np.median(unit_std_statures))
    variance = float(np.var(ratios / in_paper_units))
    # The fit's own sigma where it has a noise model, else the ratio spread's standard error.
    uncertainty = sigma if np.isfinite(sigma) else float(np.std(ratios) / np.sqrt(max(len(ratios), 1)))
    height = float(alpha * np.median(statures)) if np.isfinite(alpha) else float("nan")
    moved = camera_travel(T_w)
    if not np.isfinite(alpha) or alpha <= 0:
        reason = "no scale: the camera did not move relative to the subject"
    elif moved < MIN_TRAVEL:
        reason = f"the camera moved only {moved:.2f} m in the window (needs >= {MIN_TRAVEL} m)"
    elif not HEIGHT_RANGE[0] <= height <= HEIGHT_RANGE[1]:
        reason = f"height {height:.2f} m outside {HEIGHT_RANGE[0]}-{HEIGHT_RANGE[1]} m"
    elif variance > RATIO_VARIANCE_THRESHOLD:
        reason = f"ratio variance {variance:.2f} > {RATIO_VARIANCE_THRESHOLD}"
    else:
        reason = "ok"
    return ScaleEstimate(alpha, height, reason == "ok", reason, variance, uncertainty)
