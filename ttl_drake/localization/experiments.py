"""The paper's localization experiments (Sec. III-D, Fig. 3 and Fig. 4) as plain functions.

One trial: a subject (a motion clip, optionally re-posed onto another body, played in place at
1.8 m, the paper's model height) stands
at the origin, or moves on a straight line within a disc of ``moving_radius``; the camera slides
sideways by ``displacement`` at ``distance`` from it, capturing 15 frames in 2 s (7.5 Hz), aiming
at it. The 2D joints are the projections plus detector-like noise; the 3D poses come from the
lifter over the last W frames (with a static pre-roll so the first window is full), or from the
ground truth ("oracle"); the navigation positions get Gaussian noise of ``nav_noise`` per axis.
The scale is estimated from the window and the subject's pelvis localized in the last frame (Eq. 6).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ttl_drake import skeleton as sk
from ttl_drake.geometry import rotation_z
from ttl_drake.localization.scale_math import (
    DEFAULT_NAV_SIGMA,
    SCALE_METHODS,
    scale_of,
    subject_position,
    subject_reference,
)
from ttl_drake.motion.bodies import load_body, repose
from ttl_drake.motion.clips import in_place, load_clip, load_clip_file, retarget_height, sample
from ttl_drake.world.gimbal import camera_rotation, look_angles

# The paper's camera for these experiments is unspecified; ours (1280x720, 50 deg vertical FOV).
F, CX, CY, WIDTH, HEIGHT = 772.02, 639.5, 359.5, 1280, 720
K = np.array([[F, 0, CX], [0, F, CY], [0, 0, 1.0]])
FRAMES, WINDOW_SECONDS, ALTITUDE = 15, 2.0, 2.0


@dataclass(frozen=True)
class Trial:
    clip: str
    distance: float
    displacement: float
    nav_noise: float
    moving_radius: float = 0.0
    pixel_noise_fraction: float = 0.01  # of the subject's image height (BlazePose on the mannequin: ~1.7 %)
    height: float = 1.8
    seed: int = 0
    body: str = ""  # a body of models/bodies/bodies.json to re-pose the clip onto ("" = its own)


def run_trial(trial: Trial, lifter=None) -> dict:
    """Errors of one trial for every scale method: {method: (position error, height error)}."""
    rng = np.random.default_rng(trial.seed)
    clip = load_clip_file(trial.clip) if trial.clip.endswith(".npz") else load_clip(trial.clip)
    if trial.body:
        clip = repose(clip, load_body(trial.body))
    clip = in_place(retarget_height(clip, trial.height))
    window = lifter.window if lifter is not None else 1
    n = FRAMES + window - 1
    dt = WINDOW_SECONDS / (FRAMES - 1)
    t0 = rng.uniform(0, clip.duration)
    heading = rng.uniform(-np.pi, np.pi)
    start, end = _moving_path(trial.moving_radius, rng)
    side = rng.choice([-1.0, 1.0])
    uv, P_true, R_w, T_w, centres = [], [], [], [], []
    for k in range(n):
        i = max(k - (window - 1), 0)  # pre-roll frames hold the first position
        s = i / (FRAMES - 1)
        body = sample(clip, t0 + k * dt) @ rotation_z(heading).T + np.array(
            [*(start + s * (end - start)), 0.0]
        )
        centre = body.mean(axis=0)  # aim at the body's centre
        pelvis = sk.mid_hip(body)
        # The camera slides sideways (perpendicular to the initial line of sight), level.
        p = np.array([trial.distance, side * trial.displacement * (s - 0.5), ALTITUDE])
        R = camera_rotation(*look_angles(p, centre)).matrix()
        P_C = (body - p) @ R
        pixels = F * P_C[:, :2] / P_C[:, 2:3] + [CX, CY]
        sigma = trial.pixel_noise_fraction * np.ptp(pixels[:, 1])
        uv.append(pixels + rng.normal(0, sigma, pixels.shape))
        P_true.append(P_C)
        R_w.append(R)
        T_w.append(p + rng.normal(0, trial.nav_noise, 3))
        centres.append(pelvis)
    uv, P_true = np.array(uv), np.array(P_true)
    last = slice(window - 1, n)  # the 15 frames of the scale window
    if lifter is None:
        P_hat = np.array([sk.normalize_pose(P) for P in P_true[last]])
    else:
        from ttl_drake.perception.lifter import lift_windows

        windows = np.stack([uv[k - window + 1 : k + 1] for k in range(window - 1, n)])
        up = np.array(R_w)[:, 2]  # the world's up in camera coordinates (rows of R_WC)
        ups = np.stack([up[k - window + 1 : k + 1] for k in range(window - 1, n)])
        P_hat = lift_windows(lifter, windows, up=ups)
    depth_bias = 1.0 if lifter is None else lifter.depth_bias  # Skeleton3d.depth_bias
    T_hat = np.array(
        [subject_reference(u - [CX, CY], P, F, F, depth_bias) for u, P in zip(uv[last], P_hat, strict=True)]
    )
    R_w, T_w = np.array(R_w)[last], np.array(T_w)[last]
    results = {}
    for name in SCALE_METHODS:
        alpha = scale_of(name, R_w, T_hat, T_w, max(trial.nav_noise, DEFAULT_NAV_SIGMA))
        p = subject_position(alpha, R_w[-1], T_hat[-1], T_w[-1])
        results[name] = (
            float(np.linalg.norm(p - centres[-1])),
            float(alpha - trial.height),  # alpha is the stature (subject_reference)
        )
    return results


def _moving_path(radius: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """Start and end of a straight walk inside a disc of ``radius`` about the origin."""
    if radius <= 0:
        return np.zeros(2), np.zeros(2)

    def point():
        r, a = radius * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi)
        return r * np.array([np.cos(a), np.sin(a)])

    return point(), point()


# --- As sweep trials (ttl_drake.sweeps): a flat config in, flat metrics out ----------------------
def load_trial_lifter(choice: str = "network"):
    """A sweep worker's setup: the lifter of ``choice`` ('network': models/lifter, 'oracle': None,
    or a weights file)."""
    if choice == "oracle":
        return None
    from ttl_drake.perception.lifter import load_lifter

    return load_lifter(None if choice == "network" else choice)


def localization_trial(config: dict, lifter=None) -> dict:
    """``run_trial`` on a flat config (the fields of ``Trial``): each scale method's position
    error and height error, as columns ``<method>_error_m`` and ``<method>_height_error_m``."""
    result = run_trial(Trial(**config), lifter)
    out = {}
    for name, (position_error, height_error) in result.items():
        out[f"{name}_error_m"] = position_error
        out[f"{name}_height_error_m"] = height_error
    return out
