"""Trains the 2D-to-3D pose lifter (``ttl_drake.perception.lifter.Seq2SeqLifter``, paper Sec. III-A).

Usage::

    /work/venv/bin/python scripts/train_lifter.py [--steps 20000] [--batch 128] [--seed 0]
        [--out models/lifter]

Writes ``<out>/lifter.pt`` (state dict + config), ``<out>/learning_curve.png`` and
``<out>/README.md`` (data, held-out clips, steps, losses, MPJPE).

Data: synthetic, made on the fly from the imported motion clips (``models/motions``). Each
training sample is a window of W consecutive detector frames of one clip seen from a drone:

* subject: a clip other than ``HELD_OUT_CLIPS``, scaled to a stature in [1.4, 2.2] m (uniform
  scaling about the ground origin, as ``clips.retarget_height``), random playback offset;
* frame interval: log-uniform in [1/30, 1/5] s (the detector runs at 5-30 Hz), each interval
  jittered by +-10 % (detector timing is not regular);
* camera: 3-11 m from the subject's centre (the mean of its joints), 1-6 m above the ground,
  any bearing around the subject; the drone drifts (horizontal velocity ~ N(0, 0.7 m/s) per
  axis) and the gimbal aims at the subject's centre in every frame (``gimbal.look_angles``,
  ``gimbal.camera_rotation``) with a per-window aim bias ~ N(0, 2 deg) and per-frame jitter
  ~ N(0, 0.5 deg) on yaw and pitch;
* intrinsics: the default camera, 1280x720, fov_y 50 deg: fx = fy = 360 / tan(25 deg);
* 2D noise like BlazePose on a rendered mannequin: Gaussian, sigma per window (training: none for
  20 % of windows, else U(0.5, 4) px; evaluation "noisy": U(1, 3) px), the same in pixels at any
  distance (so relatively larger on a far subject, the pessimistic reading); dropout: each joint
  of each frame missing with a per-window rate (training: 0 for 30 % of windows, else U(0, 8 %);
  evaluation: 3 %), plus joints outside the image, filled with the previous frame's value and
  flagged not observed (paper Sec. III-A);
* mirror augmentation (training only, p = 0.5): the camera-frame pose reflected in x with left and
  right swapped, which is another plausible person seen by the same camera;
* body augmentation (training only, ``TRAIN_BODY``; the 12 training clips share one body and are
  too few motions on their own): limbs swapped between windows in torso coordinates, elbows and
  knees bent or straightened by up to 40 deg, limbs turned rigidly by up to 40 deg (the upper
  body by up to 24 deg), bone groups scaled by +-8 %, windows played backwards (p = 0.3);
* input: each frame's 2D pose normalized; target: each frame's 3D joints in the camera frame,
  normalized (``skeleton.normalize_pose``).

Evaluation (also ``scripts/eval_lifter.py``): MPJPE of the last frame of each window (the one
``PoseLifter`` outputs) on the held-out clips, after scaling the normalized prediction to the
ground truth by least squares (and, second figure, after a full Procrustes similarity alignment).
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ttl_drake.motion.clips import MOTIONS_DIR, available_clips, cycle_offset, load_clip
from ttl_drake.perception.lifter import (
    DEFAULT_WINDOW,
    LIFTER_WEIGHTS,
    MAX_TRAINED_FRAME_INTERVAL,
    Seq2SeqLifter,
    lift_window,
    normalize_poses,
    save_lifter,
)
from ttl_drake.skeleton import JOINT_NAMES

# Whole clips never seen in training: a dance, a kick and a spin, motions whose nearest
# relatives (dance_a, spinkick/punch, cartwheel) stay in the training set.
HELD_OUT_CLIPS = ("dance_b", "kick", "spin")

# The default camera (scenario.CameraSpec): 1280x720, fov_y 50 deg, pixel (0, 0) the centre of
# the top-left pixel (as CameraInfo(width, height, fov_y) gives).
IMAGE_WIDTH, IMAGE_HEIGHT = 1280, 720
FOCAL = (IMAGE_HEIGHT / 2) / math.tan(math.radians(25.0))
CENTER = ((IMAGE_WIDTH - 1) / 2, (IMAGE_HEIGHT - 1) / 2)

MIN_FRAME_INTERVAL = 1.0 / 30.0
MAX_FRAME_INTERVAL = MAX_TRAINED_FRAME_INTERVAL

# Left/right swap of JOINT_NAMES for mirror augmentation.
MIRROR = np.array(
    [
        JOINT_NAMES.index(n.replace("right", "@").replace("left", "right").replace("@", "left"))
        for n in JOINT_NAMES
    ]
)


@dataclass(frozen=True)
class NoiseModel:
    """2D detector noise of a set of windows (see the module docstring)."""

    sigma_px: tuple[float, float] = (0.0, 0.0)  # per-window Gaussian sigma, uniform in this range
    clean_fraction: float = 1.0  # windows with no pixel noise
    dropout: tuple[float, float] = (0.0, 0.0)  # per-window dropout rate, uniform in this range
    no_dropout_fraction: float = 1.0  # windows with no random dropout
    mirror_probability: float = 0.0


TRAIN_NOISE = NoiseModel((0.5, 4.0), 0.2, (0.0, 0.08), 0.3, 0.5)
EVAL_CLEAN = NoiseModel()
EVAL_NOISY = NoiseModel((1.0, 3.0), 0.0, (0.03, 0.03), 0.0, 0.0)


# Kinematic tree over the 14 joints plus two virtual ones, pelvis (mid-hip, index 14) and neck
# (mid-shoulder, 15): (parent, child) in an order where every parent comes before its children.
PELVIS, NECK = 14, 15
_J = {n: i for i, n in enumerate(JOINT_NAMES)}
TREE = (
    (PELVIS, _J["right_hip"]),
    (PELVIS, _J["left_hip"]),
    (_J["right_hip"], _J["right_knee"]),
    (_J["right_knee"], _J["right_foot"]),
    (_J["left_hip"], _J["left_knee"]),
    (_J["left_knee"], _J["left_foot"]),
    (PELVIS, NECK),
    (NECK, _J["right_shoulder"]),
    (NECK, _J["left_shoulder"]),
    (_J["right_shoulder"], _J["right_elbow"]),
    (_J["right_elbow"], _J["right_hand"]),
    (_J["left_shoulder"], _J["left_elbow"]),
    (_J["left_elbow"], _J["left_hand"]),
    (NECK, _J["head"]),
    (NECK, _J["nose"]),
)
# Body parts that limb mixing swaps between windows (indices into TREE), each expressed in the
# frame of the torso it hangs from (legs: pelvis frame, arms and head: shoulder frame).
LIMBS = {
    "right_leg": (2, 3),
    "left_leg": (4, 5),
    "right_arm": (9, 10),
    "left_arm": (11, 12),
    "head": (13, 14),
}
LIMB_FRAME = {
    "right_leg": "pelvis",
    "left_leg": "pelvis",
    "right_arm": "neck",
    "left_arm": "neck",
    "head": "neck",
}
# Bones that share a length scale in bone-length augmentation (left and right alike).
BONE_GROUPS = ((0, 1), (2, 4), (3, 5), (6,), (7, 8), (9, 11), (10, 12), (13, 14))


@dataclass(frozen=True)
class BodyAugmentation:
    """Variations of the clips' one body and twelve motions (training only): the held-out
    motions are otherwise too far from anything seen (40 mm on training clips vs 120 mm held
    out without it)."""

    limb_mix_probability: float = 0.0  # per window; then each limb swapped with p = 0.5
    bone_scale: float = 0.0  # bone-group lengths scaled by U(1 - b, 1 + b)
    reverse_probability: float = 0.0  # window played backwards
    limb_rotation_deg: float = 0.0  # each limb (and the upper body) turned rigidly, p = 0.5
    flexion_deg: float = 0.0  # elbow/knee bend changed by U(-f, f) in its own plane, p = 0.5


TRAIN_BODY = BodyAugmentation(0.8, 0.08, 0.3, 40.0, 40.0)
NO_BODY_AUGMENTATION = BodyAugmentation()


def _extended(p: np.ndarray) -> np.ndarray:
    """(..., 16, 3): the joints with pelvis and neck appended."""
    hips = 0.5 * (p[..., _J["right_hip"], :] + p[..., _J["left_hip"], :])
    neck = 0.5 * (p[..., _J["right_shoulder"], :] + p[..., _J["left_shoulder"], :])
    return np.concatenate([p, hips[..., None, :], neck[..., None, :]], axis=-2)


def _torso_frames(q: np.ndarray) -> dict[str, np.ndarray]:
    """(..., 3, 3) rotations of the pelvis and shoulder frames of extended poses q (..., 16, 3):
    x toward the subject's left (hip or shoulder line), z up the spine, orthonormalized."""

    def frame(a, b):
        x = q[..., b, :] - q[..., a, :]
        x /= np.linalg.norm(x, axis=-1, keepdims=True) + 1e-9
        up = q[..., NECK, :] - q[..., PELVIS, :]
        z = up - np.sum(up * x, axis=-1, keepdims=True) * x
        z /= np.linalg.norm(z, axis=-1, keepdims=True) + 1e-9
        return np.stack([x, np.cross(z, x), z], axis=-1)

    return {
        "pelvis": frame(_J["right_hip"], _J["left_hip"]),
        "neck": frame(_J["right_shoulder"], _J["left_shoulder"]),
    }


def _random_rotations(rng: np.random.Generator, n: int, max_angle: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations about uniform random axes by angles U(0, max_angle) (Rodrigues)."""
    axis = rng.standard_normal((n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(0.0, 1.0, size=n) * max_angle
    K = np.zeros((n, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    K -= np.swapaxes(K, 1, 2)
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * K @ K


def augment_bodies(p_W: np.ndarray, rng: np.random.Generator, aug: BodyAugmentation) -> np.ndarray:
    """New (n, F, 14, 3) windows: limbs swapped between windows, bones rescaled, time reversed.

    Limb mixing keeps the recipient's torso and takes a donor window's limb motion relative to
    the donor's torso (bone directions in the torso frame, lengths the recipient's), which
    makes body-part combinations that no clip has, with each part still moving smoothly.
    """
    n = p_W.shape[0]
    if aug.reverse_probability > 0:
        rev = rng.random(n) < aug.reverse_probability
        p_W = np.where(rev[:, None, None, None], p_W[:, ::-1], p_W)
    q = _extended(p_W)
    bones = np.stack([q[..., c, :] - q[..., a, :] for a, c in TREE], axis=-2)  # (n, F, 15, 3)
    lengths = np.linalg.norm(bones, axis=-1, keepdims=True)
    if aug.limb_mix_probability > 0:
        frames = _torso_frames(q)
        mixed = rng.random(n) < aug.limb_mix_probability
        for limb, idx in LIMBS.items():
            take = mixed & (rng.random(n) < 0.5)
            if not take.any():
                continue
            donor = rng.integers(n, size=n)
            R = frames[LIMB_FRAME[limb]]
            local = np.einsum("nfji,nfbj->nfbi", R[donor], bones[donor][:, :, idx])
            local /= np.linalg.norm(local, axis=-1, keepdims=True) + 1e-9
            new = np.einsum("nfij,nfbj->nfbi", R, local) * lengths[:, :, idx]
            for j, b in enumerate(idx):
                bones[take, :, b] = new[take, :, j]
    if aug.flexion_deg > 0:
        # Bend or straighten the elbow/knee hinge (in the plane of the two bones, which keeps the
        # bend direction) by an angle constant over the window; flexion stays in [0, 150] deg.
        for limb in ("right_leg", "left_leg", "right_arm", "left_arm"):
            iu, il = LIMBS[limb]
            u, low = bones[:, :, iu], bones[:, :, il]
            u_hat = u / (np.linalg.norm(u, axis=-1, keepdims=True) + 1e-9)
            axis = np.cross(u_hat, low)
            axis_norm = np.linalg.norm(axis, axis=-1, keepdims=True)
            ok = axis_norm[..., 0] > 1e-3 * lengths[:, :, il, 0]  # a straight limb has no hinge plane
            in_plane = np.cross(axis / np.maximum(axis_norm, 1e-12), u_hat)
            theta = np.arctan2(axis_norm[..., 0], np.sum(u_hat * low, axis=-1))
            delta = rng.uniform(-1.0, 1.0, size=n) * np.radians(aug.flexion_deg) * (rng.random(n) < 0.5)
            theta_new = np.clip(theta + delta[:, None], 0.0, np.radians(150.0))
            new_low = lengths[:, :, il] * (
                np.cos(theta_new)[..., None] * u_hat + np.sin(theta_new)[..., None] * in_plane
            )
            bones[:, :, il] = np.where(ok[..., None], new_low, low)
    if aug.limb_rotation_deg > 0:
        # A rigid turn of a whole limb about its root keeps the elbow/knee angle plausible; the
        # upper body's turn about the pelvis adds bends and twists of the spine.
        frames = _torso_frames(q)
        parts = dict(LIMBS, upper_body=tuple(range(6, len(TREE))))
        for limb, idx in parts.items():
            turn = rng.random(n) < 0.5
            limit = aug.limb_rotation_deg * (0.6 if limb == "upper_body" else 1.0)
            R_aug = _random_rotations(rng, n, np.radians(limit) * turn)
            R = frames["pelvis" if limb == "upper_body" else LIMB_FRAME[limb]]
            # v' = R_t R_aug R_t^T v, per frame; the torso frame is the one before the turn.
            M = np.einsum("nfij,njk,nflk->nfil", R, R_aug, R)
            bones[:, :, list(idx)] = np.einsum("nfij,nfbj->nfbi", M, bones[:, :, list(idx)])
    if aug.bone_scale > 0:
        scale = np.ones((n, len(TREE)))
        for group in BONE_GROUPS:
            scale[:, list(group)] = rng.uniform(1 - aug.bone_scale, 1 + aug.bone_scale, size=(n, 1))
        bones = bones * scale[:, None, :, None]
    out = np.empty_like(q)
    out[..., PELVIS, :] = q[..., PELVIS, :]
    for b, (a, c) in enumerate(TREE):
        out[..., c, :] = out[..., a, :] + bones[..., b, :]
    return out[..., :14, :]


class ClipBank:
    """Clips as arrays, sampled at many times at once (vectorized ``clips.sample``).

    Clips whose loop the importer closed (``loop_closed`` in the npz) wrap with their per-cycle
    offset, like ``clips.sample(loop=True)``; the others clamp to their ends, so a window never
    shows the pop of an open loop.
    """

    def __init__(self, names):
        self.names = tuple(names)
        self.clips = [load_clip(n) for n in self.names]
        self.closed = []
        for n in self.names:
            with np.load(MOTIONS_DIR / f"{n}.npz", allow_pickle=False) as d:
                self.closed.append(bool(d["loop_closed"]))
        self.offsets = [cycle_offset(c) for c in self.clips]

    def positions(self, k: int, t: np.ndarray) -> np.ndarray:
        """(..., 14, 3) joints of clip k at times t (...), at the clip's own stature."""
        clip = self.clips[k]
        period = clip.duration
        t = np.asarray(t, float)
        shift = np.zeros(t.shape + (3,))
        if self.closed[k]:
            cycles = np.floor(t / period)
            t = t - cycles * period
            shift = cycles[..., None] * self.offsets[k]
        s = np.clip(t, 0.0, period) * clip.fps
        i = np.minimum(np.floor(s).astype(int), clip.num_frames - 2)
        a = (s - i)[..., None, None]
        return (1.0 - a) * clip.positions[i] + a * clip.positions[i + 1] + shift[..., None, :]


def camera_rotations(yaw: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """(..., 3, 3) R_WC, ``gimbal.camera_rotation`` vectorized (columns: right, down, forward)."""
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    forward = np.stack([cp * cy, cp * sy, sp], axis=-1)
    right = np.stack([sy, -cy, np.zeros_like(cy)], axis=-1)
    down = np.cross(forward, right)
    return np.stack([right, down, forward], axis=-1)


def synth_windows(
    bank: ClipBank,
    rng: np.random.Generator,
    n: int,
    window: int,
    noise: NoiseModel,
    body: BodyAugmentation = NO_BODY_AUGMENTATION,
) -> dict:
    """n windows of W frames of random clips of ``bank`` seen from random drone viewpoints.

    Returns a dict of arrays: ``uv`` (n, W, 14, 2) detector pixels (noisy, gaps filled),
    ``observed`` (n, W, 14), ``uv_true`` (n, W, 14, 2), ``p_C`` (n, W, 14, 3) camera-frame
    joints [m], ``clip`` (n,) index into bank.names, ``interval`` (n,) mean frame interval [s].
    """
    clip_idx = rng.integers(len(bank.names), size=n)
    height = rng.uniform(1.4, 2.2, size=n)
    interval = np.exp(rng.uniform(np.log(MIN_FRAME_INTERVAL), np.log(MAX_FRAME_INTERVAL), size=n))
    # One extra frame before the window: the "previous frame" that fills the first frame's gaps.
    steps = interval[:, None] * rng.uniform(0.9, 1.1, size=(n, window))
    rel_t = np.concatenate([np.zeros((n, 1)), np.cumsum(steps, axis=1)], axis=1)
    span = rel_t[:, -1]
    p_W = np.empty((n, window + 1, 14, 3))
    for k in np.unique(clip_idx):
        sel = np.flatnonzero(clip_idx == k)
        duration = bank.clips[k].duration
        hi = duration if bank.closed[k] else np.maximum(duration - span[sel], 0.0)
        t0 = rng.uniform(0.0, 1.0, size=sel.size) * hi
        p_W[sel] = bank.positions(k, t0[:, None] + rel_t[sel])
    p_W *= (height / np.array([bank.clips[k].stature for k in clip_idx]))[:, None, None, None]
    if body != NO_BODY_AUGMENTATION:
        p_W = augment_bodies(p_W, rng, body)

    # Drone around the subject's centre at mid-window, drifting; gimbal re-aimed every frame.
    centre = p_W.mean(axis=2)  # (n, W+1, 3)
    mid = centre[:, window // 2]
    dist = rng.uniform(3.0, 11.0, size=n)
    cam_z = rng.uniform(1.0, 6.0, size=n)
    horiz = np.sqrt(np.maximum(dist**2 - (cam_z - mid[:, 2]) ** 2, 0.25))
    bearing = rng.uniform(0.0, 2 * np.pi, size=n)
    p_cam0 = np.stack([mid[:, 0] + horiz * np.cos(bearing), mid[:, 1] + horiz * np.sin(bearing), cam_z], -1)
    velocity = rng.normal(0.0, 1.0, size=(n, 3)) * np.array([0.7, 0.7, 0.2])
    dt_mid = rel_t - rel_t[:, window // 2 : window // 2 + 1]
    p_cam = p_cam0[:, None] + dt_mid[..., None] * velocity[:, None]
    d = centre - p_cam
    yaw = np.arctan2(d[..., 1], d[..., 0])
    pitch = np.arctan2(d[..., 2], np.hypot(d[..., 0], d[..., 1]))
    aim_bias = rng.normal(0.0, np.radians(2.0), size=(n, 1, 2))
    aim = aim_bias + rng.normal(0.0, np.radians(0.5), size=(n, window + 1, 2))
    R_WC = camera_rotations(yaw + aim[..., 0], pitch + aim[..., 1])
    # p_C = R_WC^T (p_W - p_cam), with points as rows.
    p_C = np.einsum("nfji,nfkj->nfki", R_WC, p_W - p_cam[:, :, None])
    z = p_C[..., 2:3]
    uv_true = FOCAL * p_C[..., :2] / np.maximum(z, 1e-3) + np.array(CENTER)

    if noise.mirror_probability > 0:
        flip = rng.random(n) < noise.mirror_probability
        p_C[flip] = p_C[flip][:, :, MIRROR] * np.array([-1.0, 1.0, 1.0])
        uv_true[flip] = uv_true[flip][:, :, MIRROR] * np.array([-1.0, 1.0]) + np.array([2 * CENTER[0], 0.0])

    sigma = rng.uniform(*noise.sigma_px, size=n) * (rng.random(n) >= noise.clean_fraction)
    uv = uv_true + sigma[:, None, None, None] * rng.standard_normal(uv_true.shape)
    rate = rng.uniform(*noise.dropout, size=n) * (rng.random(n) >= noise.no_dropout_fraction)
    inside = (uv[..., 0] >= 0) & (uv[..., 0] < IMAGE_WIDTH) & (uv[..., 1] >= 0) & (uv[..., 1] < IMAGE_HEIGHT)
    observed = (rng.random(uv.shape[:3]) >= rate[:, None, None]) & inside & (z[..., 0] > 0.1)
    observed[:, 0] = True  # the frame before the window: its values are the fill source
    for f in range(1, window + 1):
        uv[:, f] = np.where(observed[:, f, :, None], uv[:, f], uv[:, f - 1])
    return {
        "uv": uv[:, 1:],
        "observed": observed[:, 1:],
        "uv_true": uv_true[:, 1:],
        "p_C": p_C[:, 1:],
        "clip": clip_idx,
        "interval": interval,
    }


def batch_tensors(data: dict, use_true_2d: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(normalized 2D input, observed mask, normalized 3D target) tensors of a synth_windows dict."""
    uv = data["uv_true"] if use_true_2d else data["uv"]
    observed = np.ones_like(data["observed"]) if use_true_2d else data["observed"]
    x = torch.as_tensor(normalize_poses(uv), dtype=torch.float32)
    y = torch.as_tensor(normalize_poses(data["p_C"]), dtype=torch.float32)
    return x, torch.as_tensor(observed), y


def scaled_errors(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-joint errors (..., 14) [m] of normalized predictions scaled to the truth.

    The truth is centred on its mean joint (the normalization's origin) and the prediction
    scaled by the least-squares factor s = <P, G> / <P, P>: no rotation, the camera-frame
    orientation must be right.
    """
    g = truth - truth.mean(axis=-2, keepdims=True)
    p = pred - pred.mean(axis=-2, keepdims=True)
    s = np.sum(p * g, axis=(-2, -1), keepdims=True) / np.sum(p * p, axis=(-2, -1), keepdims=True)
    return np.linalg.norm(s * p - g, axis=-1)


def procrustes_errors(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-joint errors (..., 14) [m] after the best similarity transform of pred onto truth
    (rotation without reflection, uniform scale, translation; Umeyama)."""
    g = truth - truth.mean(axis=-2, keepdims=True)
    p = pred - pred.mean(axis=-2, keepdims=True)
    u, sv, vt = np.linalg.svd(np.swapaxes(p, -1, -2) @ g)
    sign = np.sign(np.linalg.det(u @ vt))
    d = np.ones(sv.shape)
    d[..., -1] = sign
    rot = u @ (d[..., :, None] * vt)  # p @ rot best matches g
    scale = np.sum(sv * d, axis=-1)[..., None, None] / np.sum(p * p, axis=(-2, -1), keepdims=True)
    return np.linalg.norm(scale * p @ rot - g, axis=-1)


def make_eval_sets(window: int, n_per_clip: int, seed: int, clips=HELD_OUT_CLIPS) -> dict:
    """Fixed evaluation windows of each held-out clip: {clip: {"clean": data, "noisy": data}}."""
    sets = {}
    for j, name in enumerate(clips):
        bank = ClipBank([name])
        sets[name] = {
            kind: synth_windows(bank, np.random.default_rng([seed, j, i]), n_per_clip, window, noise)
            for i, (kind, noise) in enumerate((("clean", EVAL_CLEAN), ("noisy", EVAL_NOISY)))
        }
    return sets


def predict_last(model: Seq2SeqLifter, data: dict, use_true_2d: bool, batch: int = 512) -> np.ndarray:
    """(n, 14, 3) normalized predictions of the last frame of each window."""
    x, m, _ = batch_tensors(data, use_true_2d)
    model.eval()
    out = []
    with torch.inference_mode():
        for i in range(0, x.shape[0], batch):
            out.append(model(x[i : i + batch], m[i : i + batch])[:, -1].double().numpy())
    return np.concatenate(out)


def evaluate(model: Seq2SeqLifter, eval_sets: dict) -> dict:
    """MPJPE [mm] per clip and overall: {"<clip>|all": {"gt2d"|"noisy2d": (scaled, procrustes)}}."""
    results, pooled = {}, {"gt2d": ([], []), "noisy2d": ([], [])}
    for name, sets in eval_sets.items():
        results[name] = {}
        for kind, data, true_2d in (("gt2d", sets["clean"], True), ("noisy2d", sets["noisy"], False)):
            pred = predict_last(model, data, true_2d)
            truth = data["p_C"][:, -1]
            e_s, e_p = scaled_errors(pred, truth), procrustes_errors(pred, truth)
            pooled[kind][0].append(e_s)
            pooled[kind][1].append(e_p)
            results[name][kind] = (1000 * float(e_s.mean()), 1000 * float(e_p.mean()))
    results["all"] = {
        k: (1000 * float(np.concatenate(a).mean()), 1000 * float(np.concatenate(b).mean()))
        for k, (a, b) in pooled.items()
    }
    model.train()
    return results


def lifter_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean per-joint distance over all frames plus the same for the last frame alone (the
    frame PoseLifter outputs counts twice)."""
    err = (pred - target).pow(2).sum(-1).add(1e-9).sqrt()
    return err.mean() + err[:, -1].mean()


def format_results(results: dict) -> str:
    lines = [
        "| clip | GT 2D | GT 2D, Procrustes | noisy 2D | noisy 2D, Procrustes |",
        "|---|---|---|---|---|",
    ]
    for name, r in results.items():
        cells = [f"{v:.1f}" for kind in ("gt2d", "noisy2d") for v in r[kind]]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_curve(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax1 = plt.subplots(figsize=(7, 4))
    steps = [h["step"] for h in history]
    ax1.plot(steps, [h["train_loss"] for h in history], "k-", label="training loss (normalized units)")
    ax1.set_xlabel("step")
    ax1.set_ylabel("training loss")
    ax1.set_yscale("log")
    ax2 = ax1.twinx()
    ax2.plot(steps, [h["gt2d"] for h in history], "b-", label="held-out MPJPE, GT 2D")
    ax2.plot(steps, [h["noisy2d"] for h in history], "r-", label="held-out MPJPE, noisy 2D")
    ax2.axhline(45, color="b", ls=":", lw=0.8)
    ax2.axhline(60, color="r", ls=":", lw=0.8)
    ax2.set_ylabel("MPJPE [mm] (scaled, no Procrustes)")
    ax2.set_ylim(0, max(150, 1.1 * min(max(h["noisy2d"] for h in history), 400)))
    lines = ax1.get_lines() + ax2.get_lines()[:2]
    ax1.legend(lines, [ln.get_label() for ln in lines], loc="upper right", fontsize=8)
    ax1.set_title("Seq2SeqLifter training")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def runtime_per_call(model: Seq2SeqLifter, calls: int = 300) -> float:
    """Median wall time [ms] of one ``lift_window`` call (normalization + network), as PoseLifter
    makes it, on however many threads torch has (the scripts set one)."""
    data = synth_windows(ClipBank(["walk"]), np.random.default_rng(0), 1, model.window, EVAL_NOISY)
    uv, observed = data["uv"][0], data["observed"][0]
    for _ in range(20):
        lift_window(model, uv, observed)
    times = []
    for _ in range(calls):
        t = time.perf_counter()
        lift_window(model, uv, observed)
        times.append(time.perf_counter() - t)
    return 1000 * float(np.median(times))


def write_readme(
    path: Path,
    args,
    train_clips,
    info: dict,
    results: dict,
    train_results: dict,
    runtime_ms: float,
    size_bytes: int,
) -> None:
    body = (
        ""
        if args.no_body_augmentation
        else ", body augmentation (limb mixing, elbow/knee bends, limb turns, bone scaling, reversal)"
    )
    seen = train_results["all"]
    text = f"""# 2D-to-3D pose lifter weights

`lifter.pt` holds the weights of `ttl_drake.perception.lifter.Seq2SeqLifter` (paper Sec. III-A,
after Hossain & Little, ECCV 2018) and its config; `load_lifter()` reads it. Made by

    /work/venv/bin/python scripts/train_lifter.py {info["argv"]}

## Model
LSTM encoder-decoder over a window of W = {args.window} frames; hidden size {args.hidden},
{args.layers} layer(s); observed mask as input: {not args.no_mask}; decoder also sees frame t's
2D pose: {not args.no_decoder_2d}. Residual decoder steps y_t = normalize(y_(t-1) + A h_t).
{info["params"]} parameters, {size_bytes / 1e6:.2f} MB.

## Data (synthetic, on the fly; see the docstring of scripts/train_lifter.py)
Training clips: {", ".join(train_clips)}.
**Held-out clips (never seen in training): {", ".join(HELD_OUT_CLIPS)}.**
Drone viewpoints: 3-11 m from the subject, camera 1-6 m high, any bearing, gimbal aimed at the
subject's centre with ~2 deg jitter; statures 1.4-2.2 m; frame interval 1/30-1/5 s; 1280x720,
fov_y 50 deg. Training noise: sigma U(0.5, 4) px (20 % clean), dropout up to 8 % (30 % none),
mirror augmentation{body}.

## Training
{args.steps} steps, batch {args.batch}, Adam lr {args.lr} with cosine decay, seed {args.seed},
one CPU thread, {info["minutes"]:.1f} min. Final training loss (mean of the last 200 steps,
normalized units): {info["final_loss"]:.4f}.

## Accuracy on the held-out clips (MPJPE [mm], last frame of each window)
{args.eval_windows} windows per clip; GT 2D = exact projections; noisy 2D = sigma U(1, 3) px and
3 % dropout filled with the previous frame. Normalized prediction scaled by least squares to the
ground truth; "Procrustes" also rotates it (similarity alignment). Targets: 45 mm (GT 2D),
60 mm (noisy 2D).

{format_results(results)}

For comparison, the same evaluation on fresh windows of the *training* clips gives
{seen["gt2d"][0]:.1f} mm (GT 2D) and {seen["noisy2d"][0]:.1f} mm (noisy 2D) ({args.eval_windows // 4} windows
per clip): the gap to the held-out figures is the novelty of the held-out motions, not noise or
viewpoints.

`learning_curve.png`: training loss and the held-out MPJPE (on a smaller set) during training.
The held-out numbers there were only watched, not used to pick the weights (the last step's
weights are the ones saved).

## Run time
{runtime_ms:.2f} ms per `lift_window` call (one window, normalization included) on one CPU
thread of the training machine; the paper's 2D-to-3D stage takes 37.44 ms on the drone's
DJI Manifold (Jetson TK1) GPU (Table I).
"""
    path.write_text(text)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--window", type=int, default=DEFAULT_WINDOW)
    parser.add_argument("--hidden", type=int, default=192)
    parser.add_argument("--layers", type=int, default=1)
    parser.add_argument("--no-mask", action="store_true", help="do not feed the observed mask")
    parser.add_argument("--no-decoder-2d", action="store_true", help="decoder sees only its last output")
    parser.add_argument("--no-body-augmentation", action="store_true", help="no limb mixing etc.")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-every", type=int, default=1000)
    parser.add_argument("--eval-windows", type=int, default=1000, help="final evaluation, per held-out clip")
    parser.add_argument("--out", type=Path, default=LIFTER_WEIGHTS.parent)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    train_clips = [n for n in available_clips() if n not in HELD_OUT_CLIPS]
    bank = ClipBank(train_clips)
    body = NO_BODY_AUGMENTATION if args.no_body_augmentation else TRAIN_BODY
    watch_sets = make_eval_sets(args.window, max(16, args.eval_windows // 4), seed=args.seed + 1000)

    model = Seq2SeqLifter(
        window=args.window,
        hidden_size=args.hidden,
        num_layers=args.layers,
        use_observed_mask=not args.no_mask,
        decoder_sees_2d=not args.no_decoder_2d,
    )
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(s / max(args.steps, 1), 1.0)))
    )
    history, losses = [], []
    start = time.perf_counter()
    bar = tqdm(range(1, args.steps + 1), disable=args.quiet, desc="train lifter", mininterval=2.0)
    for step in bar:
        x, m, y = batch_tensors(synth_windows(bank, rng, args.batch, args.window, TRAIN_NOISE, body))
        loss = lifter_loss(model(x, m), y)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        losses.append(loss.item())
        if step % args.eval_every == 0 or step == args.steps:
            r = evaluate(model, watch_sets)["all"]
            history.append(
                {
                    "step": step,
                    "train_loss": float(np.mean(losses[-args.eval_every :])),
                    "gt2d": r["gt2d"][0],
                    "noisy2d": r["noisy2d"][0],
                }
            )
            bar.set_postfix(loss=f"{history[-1]['train_loss']:.3f}", gt=f"{r['gt2d'][0]:.0f}mm")
    minutes = (time.perf_counter() - start) / 60

    model.eval()
    results = evaluate(model, make_eval_sets(args.window, args.eval_windows, seed=args.seed + 2000))
    train_results = evaluate(
        model, make_eval_sets(args.window, max(8, args.eval_windows // 4), args.seed + 3000, train_clips)
    )
    runtime_ms = runtime_per_call(model)
    args.out.mkdir(parents=True, exist_ok=True)
    info = {
        "argv": " ".join(argv) if argv is not None else " ".join(__import__("sys").argv[1:]),
        "params": sum(p.numel() for p in model.parameters()),
        "minutes": minutes,
        "final_loss": float(np.mean(losses[-200:])),
    }
    training = {
        "steps": args.steps,
        "batch": args.batch,
        "lr": args.lr,
        "seed": args.seed,
        "minutes": round(minutes, 2),
        "final_loss": info["final_loss"],
        "train_clips": list(train_clips),
        "held_out_clips": list(HELD_OUT_CLIPS),
        "mpjpe_mm_all": {k: list(v) for k, v in results["all"].items()},
        "mpjpe_mm_training_clips": {k: list(v) for k, v in train_results["all"].items()},
    }
    weights = args.out / "lifter.pt"
    save_lifter(model, weights, training)
    plot_curve(history, args.out / "learning_curve.png")
    write_readme(
        args.out / "README.md",
        args,
        train_clips,
        info,
        results,
        train_results,
        runtime_ms,
        weights.stat().st_size,
    )
    print(format_results(results))
    print(f"wrote {weights} ({weights.stat().st_size / 1e6:.2f} MB) in {minutes:.1f} min")
    return results


if __name__ == "__main__":
    main()
