"""Trains the 2D-to-3D pose lifter (``ttl_drake.perception.lifter``, paper Sec. III-A).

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
* input: each frame's 2D pose normalized (and, for ``WindowMlpLifter``, the world's up in each
  frame's camera coordinates, ~1 deg noisy, unknown for a tenth of windows); target: each frame's
  3D joints in the camera frame, normalized (``skeleton.normalize_pose``); a network that outputs
  only the last frame is scored on the last frame.

Evaluation (also ``scripts/eval_lifter.py``): MPJPE of the last frame of each window (the one
``PoseLifter`` outputs) on the held-out clips, after scaling the normalized prediction to the
ground truth by least squares (and, second figure, after a full Procrustes similarity alignment).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ttl_drake.motion import bodies
from ttl_drake.motion.clips import (
    MOTIONS_DIR,
    MotionClip,
    available_clips,
    clip_info,
    cycle_offset,
    load_clip_file,
)
from ttl_drake.perception.lifter import (
    DEFAULT_WINDOW,
    LIFTER_WEIGHTS,
    MAX_TRAINED_FRAME_INTERVAL,
    Lifter,
    Seq2SeqLifter,
    WindowMlpLifter,
    lift_window,
    normalize_poses,
    save_lifter,
)
from ttl_drake.skeleton import JOINT_NAMES, mid_hip, mid_shoulder

# Whole clips never seen in training: a dance, a kick and a spin, motions whose nearest
# relatives (dance_a, spinkick/punch, cartwheel) stay in the training set.
HELD_OUT_CLIPS = ("dance_b", "kick", "spin")
# Whole CMU subjects never seen in training, motions and bodies: 02 (walk, run, jump, punch,
# swordplay; own ASF skeleton), 13 (everyday actions, jumping jacks), 90 (cartwheels, flips).
HELD_OUT_SUBJECTS = ("02", "13", "90")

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
    bias_share: float | tuple[float, ...] = 0.0  # per-window joint offset sigma (one or per joint),
    # in shares of the subject's image height
    jitter_share: float | tuple[float, ...] = 0.0  # per-frame joint jitter sigma, same unit
    swap_probability: float = 0.0  # per frame, left and right labels swapped
    share_scale: tuple[float, float] = (1.0, 1.0)  # per-window factor on bias and jitter, uniform
    mean_share: tuple = ()  # (14, 2) offset common to all views (image u, v), same unit; () none


# BlazePose on rendered mannequin frames, measured by ``scripts/eval_perception.py
# --error-model`` (per-joint bias and jitter in shares of the body's image height, swapped frames,
# dropout); without that file, the round figures of its summary (1.7-2 % median error at 3-5 m).
DETECTOR_ERRORS = LIFTER_WEIGHTS.parent / "detector_errors.json"


def detector_errors() -> dict:
    """The measured error model (``DETECTOR_ERRORS``), or round figures if it is missing."""
    if not DETECTOR_ERRORS.is_file():
        return {"bias_share": 0.02, "jitter_share": 0.02, "swap_probability": 0.03, "dropout": 0.05}
    m = json.loads(DETECTOR_ERRORS.read_text())
    if m["joints"] != list(JOINT_NAMES):
        raise ValueError(f"{DETECTOR_ERRORS}: joints {m['joints']} != {JOINT_NAMES}")
    return m


_M = detector_errors()
_BIAS, _JITTER = tuple(np.atleast_1d(_M["bias_share"])), tuple(np.atleast_1d(_M["jitter_share"]))
_MEAN = tuple(map(tuple, _M.get("mean_share", ())))
# Training: the measured errors at 0.25-1.25x their strength per window (weaker and stronger
# detectors), pixel noise, up to 1.5x the measured dropout, mirror augmentation.
TRAIN_NOISE = NoiseModel(
    (0.5, 3.0),
    0.2,
    (0.0, 1.5 * _M["dropout"]),
    0.3,
    0.5,
    _BIAS,
    _JITTER,
    _M["swap_probability"],
    (0.25, 1.25),
    (),  # no view-independent offset: training with it lifted worse (issue 11, run 2)
)
EVAL_CLEAN = NoiseModel()
# "BlazePose-like" 2D (issue 11's 60 mm target): the measured errors at their measured strength.
EVAL_DETECTOR = NoiseModel(
    (1.0, 2.0), 0.0, (_M["dropout"],) * 2, 0.0, 0.0, _BIAS, _JITTER, _M["swap_probability"], mean_share=_MEAN
)


@dataclass(frozen=True)
class ViewModel:
    """Where the drone's camera is (see synth_windows): distance from the subject's centre [m],
    elevation above it [deg], vertical field of view [deg], gimbal roll U(-r, r) [deg]."""

    distance: tuple[float, float] = (3.0, 12.0)
    elevation_deg: tuple[float, float] = (-10.0, 60.0)
    fov_y_deg: tuple[float, float] = (40.0, 90.0)
    roll_deg: float = 5.0
    min_camera_height: float = 0.5


DRONE_VIEWS = ViewModel()
STATURE_RANGE = (1.5, 2.0)
PEOPLE_JITTER = 0.05


PELVIS, NECK, TREE, BONE_GROUPS = bodies.PELVIS, bodies.NECK, bodies.TREE, bodies.BONE_GROUPS
_J = {n: i for i, n in enumerate(JOINT_NAMES)}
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
    q = bodies.extended(p_W)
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
            local = bones[donor][:, :, idx] @ R[donor]
            local /= np.linalg.norm(local, axis=-1, keepdims=True) + 1e-9
            new = (local @ np.swapaxes(R, -1, -2)) * lengths[:, :, idx]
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
            M = R @ R_aug[:, None] @ np.swapaxes(R, -1, -2)
            bones[:, :, list(idx)] = bones[:, :, list(idx)] @ np.swapaxes(M, -1, -2)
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

    ``clips`` are names in ``models/motions`` or paths of clip npz files (the corpus of
    ``scripts/import_mocap.py``). Clips whose loop the importer closed (``loop_closed``) wrap with
    their per-cycle offset, like ``clips.sample(loop=True)``; the others clamp to their ends, so
    a window never shows the pop of an open loop. ``rest_lengths`` (clips, 15): each clip's own
    body (``bodies.TREE``), the source of ``bodies.repose_positions``.
    """

    def __init__(self, clips):
        paths = [Path(c) if str(c).endswith(".npz") else MOTIONS_DIR / f"{c}.npz" for c in clips]
        self.clips: list[MotionClip] = [load_clip_file(p) for p in paths]
        self.names = tuple(c.name for c in self.clips)
        self.closed = []
        for p in paths:
            with np.load(p, allow_pickle=False) as d:
                self.closed.append(bool(d["loop_closed"]))
        self.offsets = [cycle_offset(c) for c in self.clips]
        self.rest_lengths = np.array([bodies.tree_lengths(c.rest_positions) for c in self.clips])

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
    people: np.ndarray | None = None,
    view: ViewModel = DRONE_VIEWS,
) -> dict:
    """n windows of W frames of random clips of ``bank`` seen from random drone viewpoints.

    Returns a dict of arrays: ``uv`` (n, W, 14, 2) detector pixels (noisy, gaps filled),
    ``observed`` (n, W, 14), ``uv_true`` (n, W, 14, 2), ``p_C`` (n, W, 14, 3) camera-frame
    joints [m], ``clip`` (n,) index into bank.names, ``interval`` (n,) mean frame interval [s],
    ``focal`` (n,) [px], ``stature`` (n,) [m].

    ``people`` (B, 15): bodies (``bodies.TREE`` lengths at unit stature); each window re-poses
    its clip onto one of them (``bodies.repose_positions``) with each bone group scaled by
    U(1 - j, 1 + j), j = ``PEOPLE_JITTER``, at a stature U(``STATURE_RANGE``). None: the clip's
    own body scaled to that stature.
    """
    clip_idx = rng.integers(len(bank.names), size=n)
    height = rng.uniform(*STATURE_RANGE, size=n)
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
    if people is None:
        p_W *= (height / np.array([bank.clips[k].stature for k in clip_idx]))[:, None, None, None]
    else:
        target = people[rng.integers(len(people), size=n)].copy()
        for group in BONE_GROUPS:
            target[:, list(group)] *= rng.uniform(1 - PEOPLE_JITTER, 1 + PEOPLE_JITTER, size=(n, 1))
        target *= (height / bodies.upright_stature(target))[:, None]
        p_W = bodies.repose_positions(p_W, bank.rest_lengths[clip_idx, None], target[:, None])
    if body != NO_BODY_AUGMENTATION:
        p_W = augment_bodies(p_W, rng, body)

    # Drone around the subject's centre at mid-window, drifting; gimbal re-aimed every frame.
    centre = p_W.mean(axis=2)  # (n, W+1, 3)
    mid = centre[:, window // 2]
    dist = rng.uniform(*view.distance, size=n)
    elevation = np.radians(rng.uniform(*view.elevation_deg, size=n))
    bearing = rng.uniform(0.0, 2 * np.pi, size=n)
    cam_z = np.maximum(mid[:, 2] + dist * np.sin(elevation), view.min_camera_height)
    horiz = np.sqrt(np.maximum(dist**2 - (cam_z - mid[:, 2]) ** 2, 0.25))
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
    # Gimbal roll (a 2-axis gimbal on a banking drone): about the optical axis, per window.
    roll = np.radians(rng.uniform(-1.0, 1.0, size=n) * view.roll_deg)
    c, r = np.cos(roll), np.sin(roll)
    R_roll = np.zeros((n, 3, 3))
    R_roll[:, 0, 0], R_roll[:, 0, 1], R_roll[:, 1, 0], R_roll[:, 1, 1], R_roll[:, 2, 2] = c, -r, r, c, 1.0
    R_WC = R_WC @ R_roll[:, None]
    focal = (IMAGE_HEIGHT / 2) / np.tan(np.radians(rng.uniform(*view.fov_y_deg, size=n)) / 2)
    # p_C = R_WC^T (p_W - p_cam), with points as rows.
    p_C = (p_W - p_cam[:, :, None]) @ R_WC
    up_C = R_WC[..., 2, :].copy()  # the world's up in the camera frame (the gimbal's IMU knows it)
    z = p_C[..., 2:3]
    uv_true = focal[:, None, None, None] * p_C[..., :2] / np.maximum(z, 1e-3) + np.array(CENTER)

    if noise.mirror_probability > 0:
        flip = rng.random(n) < noise.mirror_probability
        p_C[flip] = p_C[flip][:, :, MIRROR] * np.array([-1.0, 1.0, 1.0])
        up_C[flip] *= np.array([-1.0, 1.0, 1.0])
        uv_true[flip] = uv_true[flip][:, :, MIRROR] * np.array([-1.0, 1.0]) + np.array([2 * CENTER[0], 0.0])

    sigma = rng.uniform(*noise.sigma_px, size=n) * (rng.random(n) >= noise.clean_fraction)
    uv = uv_true + sigma[:, None, None, None] * rng.standard_normal(uv_true.shape)
    if np.any(np.asarray(noise.bias_share) > 0) or np.any(np.asarray(noise.jitter_share) > 0):
        # Errors that scale with the body in the image (the detector's joints are not the
        # mannequin's): a per-window offset of each joint plus per-frame jitter, in shares of the
        # subject's image height.
        extent = uv_true[..., 1].max(axis=-1) - uv_true[..., 1].min(axis=-1)  # (n, W+1)
        size = np.median(extent, axis=1) * rng.uniform(*noise.share_scale, size=n)
        size = size[:, None, None, None]
        bias_sigma = np.reshape(noise.bias_share, (-1, 1))  # (1 or 14, 1)
        jitter_sigma = np.reshape(noise.jitter_share, (-1, 1))
        bias = bias_sigma * rng.standard_normal((n, 1, 14, 2))
        if len(noise.mean_share):
            bias = bias + np.asarray(noise.mean_share)
        uv = uv + size * (bias + jitter_sigma * rng.standard_normal(uv.shape))
    if noise.swap_probability > 0:
        # Left/right label swaps of whole frames (the detector's commonest gross error).
        swap = rng.random((n, window + 1)) < noise.swap_probability
        uv[swap] = uv[swap][:, MIRROR]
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
        "up_C": up_C[:, 1:],
        "clip": clip_idx,
        "interval": interval,
        "focal": focal,
        "stature": height,
    }


def batch_tensors(data: dict, use_true_2d: bool = False) -> tuple[torch.Tensor, ...]:
    """(normalized 2D input, observed mask, normalized 3D target, camera-frame up) tensors of a
    synth_windows dict."""
    uv = data["uv_true"] if use_true_2d else data["uv"]
    observed = np.ones_like(data["observed"]) if use_true_2d else data["observed"]
    x = torch.as_tensor(normalize_poses(uv), dtype=torch.float32)
    y = torch.as_tensor(normalize_poses(data["p_C"]), dtype=torch.float32)
    return x, torch.as_tensor(observed), y, torch.as_tensor(data["up_C"], dtype=torch.float32)


# Training: the attitude behind the up input is an estimate (about a degree), and some footage
# has none; a window's up is then zeros (``lifter.known_up``).
UP_NOISE_RAD = math.radians(1.0)
UP_UNKNOWN_FRACTION = 0.1


def perturb_up(up: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """Training's up input: ~1 deg of attitude error, and unknown (zeros) for a tenth of windows."""
    noisy = up + UP_NOISE_RAD * torch.as_tensor(rng.standard_normal(up.shape), dtype=up.dtype)
    noisy = noisy / noisy.norm(dim=-1, keepdim=True)
    unknown = torch.as_tensor(rng.random(up.shape[0]) < UP_UNKNOWN_FRACTION)
    return torch.where(unknown[:, None, None], torch.zeros_like(noisy), noisy)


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


def corpus_clips(corpus: Path | None) -> list[tuple[Path, str]]:
    """(npz path, CMU subject) of every clip in a ``scripts/import_mocap.py`` corpus folder."""
    if corpus is None:
        return []
    index = json.loads((Path(corpus) / "index.json").read_text())
    return [(Path(corpus) / f"{r['clip']}.npz", r["subject"]) for r in index["clips"]]


def training_clips(corpus: Path | None) -> list[str]:
    """The clips to train on: ``models/motions`` but ``HELD_OUT_CLIPS`` and clips of held-out
    subjects (the shipped ``cmu02_01``), then the corpus's clips of the other subjects (a clip in
    both once)."""
    # Shipped clips of a held-out subject (models/motions/cmu02_01, ...) are held out too.
    clips = [
        n
        for n in available_clips()
        if n not in HELD_OUT_CLIPS and clip_info(MOTIONS_DIR / f"{n}.npz")["subject"] not in HELD_OUT_SUBJECTS
    ]
    clips += [
        str(p)
        for p, subject in corpus_clips(corpus)
        if subject not in HELD_OUT_SUBJECTS and p.stem not in clips  # shipped ones once
    ]
    return clips


def split_people(bodies_file: Path | None) -> tuple[np.ndarray | None, np.ndarray | None, list[str]]:
    """(training bodies, held-out bodies, held-out names): ``bodies.TREE`` lengths at unit stature;
    a body is held out when it belongs to a held-out subject (its name ends in the subject)."""
    if bodies_file is None or not Path(bodies_file).is_file():
        return None, None, []
    people = bodies.load_bodies(bodies_file)
    held_names = {f"cmu{s}" for s in HELD_OUT_SUBJECTS} | {f"cmubvh{s.zfill(3)}" for s in HELD_OUT_SUBJECTS}
    held = [n for n in people if n in held_names]
    unit = {n: b.lengths / b.stature for n, b in people.items()}
    train = np.array([v for n, v in unit.items() if n not in held])
    return train, (np.array([unit[n] for n in held]) if held else None), held


def eval_groups(corpus: Path | None, held_people: np.ndarray | None) -> dict:
    """Held-out evaluation groups: {name: (clip list for ClipBank, people or None)}. The DeepMimic
    held-out clips and the held-out subjects' corpus clips, on held-out bodies where the clip's own
    body is not the subject's (DeepMimic and Jump clips); CMU ASF clips keep their own body."""
    groups = {name: ([name], held_people) for name in HELD_OUT_CLIPS}
    for subject in HELD_OUT_SUBJECTS:
        clips = [p for p, s in corpus_clips(corpus) if s == subject]
        asf = [p for p in clips if p.stem.startswith("cmu")]
        other = [p for p in clips if not p.stem.startswith("cmu")]
        if asf:
            groups[f"cmu{subject}"] = (asf, None)
        if other:
            groups[f"jump{subject}"] = (other, held_people)
    return groups


def make_eval_sets(window: int, n_per_clip: int, seed: int, groups: dict | None = None) -> dict:
    """Fixed evaluation windows per group: {name: {"clean": data, "noisy": data}}; ``groups`` as
    ``eval_groups`` gives (default: the DeepMimic held-out clips on their own body)."""
    if groups is None:
        groups = {name: ([name], None) for name in HELD_OUT_CLIPS}
    sets = {}
    for j, (name, (clips, people)) in enumerate(groups.items()):
        bank = ClipBank(clips)
        sets[name] = {
            kind: synth_windows(
                bank, np.random.default_rng([seed, j, i]), n_per_clip, window, noise, people=people
            )
            for i, (kind, noise) in enumerate((("clean", EVAL_CLEAN), ("noisy", EVAL_DETECTOR)))
        }
    return sets


def predict_last(
    model: Lifter, data: dict, use_true_2d: bool, batch: int = 512, use_up: bool = True
) -> np.ndarray:
    """(n, 14, 3) normalized predictions of the last frame of each window; ``use_up`` False
    lifts them with the up input unknown (zeros, as footage without attitude)."""
    x, m, _, g = batch_tensors(data, use_true_2d)
    g = g if use_up else torch.zeros_like(g)
    model.eval()
    out = []
    with torch.inference_mode():
        for i in range(0, x.shape[0], batch):
            out.append(model(x[i : i + batch], m[i : i + batch], g[i : i + batch])[:, -1].double().numpy())
    return np.concatenate(out)


def evaluate(model: Lifter, eval_sets: dict) -> dict:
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


def bone_lengths(p: torch.Tensor) -> torch.Tensor:
    """(..., 15) lengths of ``bodies.TREE``'s bones of (..., 14, 3) poses (differentiable)."""
    q = torch.cat([p, mid_hip(p)[..., None, :], mid_shoulder(p)[..., None, :]], dim=-2)
    parents, children = [a for a, _ in bodies.TREE], [c for _, c in bodies.TREE]
    return (q[..., children, :] - q[..., parents, :]).pow(2).sum(-1).add(1e-9).sqrt()


def lifter_loss(pred: torch.Tensor, target: torch.Tensor, bone_weight: float = 0.0) -> torch.Tensor:
    """Mean per-joint distance over all frames plus the same for the last frame alone (the
    frame PoseLifter outputs counts twice), plus ``bone_weight`` times the mean error of the bone
    lengths: the height comes from the lifted pose's bone lengths (``bodies.upright_stature``),
    and a pose that is close joint by joint can still have every limb a little short. A network
    that outputs only the last frame, (B, 1, 14, 3), is compared with the last frame alone."""
    target = target[:, -pred.shape[1] :]
    err = (pred - target).pow(2).sum(-1).add(1e-9).sqrt()
    loss = err.mean() + err[:, -1].mean()
    if bone_weight:
        loss = loss + bone_weight * (bone_lengths(pred) - bone_lengths(target)).abs().mean()
    return loss


def format_results(results: dict) -> str:
    lines = [
        "| clip | GT 2D | GT 2D, Procrustes | noisy 2D | noisy 2D, Procrustes |",
        "|---|---|---|---|---|",
    ]
    for name, r in results.items():
        cells = [f"{v:.1f}" for kind in ("gt2d", "noisy2d") for v in r[kind]]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_curve(history: list[dict], path: Path, title: str) -> None:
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
    ax1.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def runtime_per_call(model: Lifter, calls: int = 300) -> float:
    """Median wall time [ms] of one ``lift_window`` call (normalization + network), as PoseLifter
    makes it, on however many threads torch has (the scripts set one)."""
    data = synth_windows(ClipBank(["walk"]), np.random.default_rng(0), 1, model.window, EVAL_DETECTOR)
    uv, observed, up = data["uv"][0], data["observed"][0], data["up_C"][0]
    for _ in range(20):
        lift_window(model, uv, observed, up)
    times = []
    for _ in range(calls):
        t = time.perf_counter()
        lift_window(model, uv, observed, up)
        times.append(time.perf_counter() - t)
    return 1000 * float(np.median(times))


def write_readme(
    path: Path,
    args,
    model,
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
    if args.arch == "window_mlp":
        up = "" if args.no_gravity else " and the world's up in camera coordinates"
        model_text = (
            f"Residual MLP over the whole window of W = {args.window} frames (after Martinez et al.,"
            f" ICCV 2017): width {args.width}, {args.blocks} residual blocks, dropout {args.dropout}."
            f" Per frame it reads the normalized 2D pose, the observed flags{up}; it outputs the last"
            " frame's normalized 3D pose."
            + ("" if args.no_gravity else " Training: ~1 deg attitude noise, up unknown for 10 % of windows.")
        )
    else:
        model_text = (
            f"LSTM encoder-decoder over a window of W = {args.window} frames (paper Sec. III-A, after"
            f" Hossain & Little, ECCV 2018); hidden size {args.hidden}, {args.layers} layer(s); observed"
            f" mask as input: {not args.no_mask}; decoder also sees frame t's 2D pose:"
            f" {not args.no_decoder_2d}. Residual decoder steps y_t = normalize(y_(t-1) + A h_t)."
        )
    text = f"""# 2D-to-3D pose lifter weights

`lifter.pt` holds the weights of `ttl_drake.perception.lifter.{type(model).__name__}` and its
config; `load_lifter()` reads it. Made by

    .venv/bin/python scripts/train_lifter.py {info["argv"]}

## Model
{model_text}
{info["params"]} parameters, {size_bytes / 1e6:.2f} MB.

## Data (synthetic, on the fly; see the docstring of scripts/train_lifter.py)
Training clips ({len(train_clips)}): {", ".join(Path(c).stem for c in train_clips)}.
**Held out (never seen in training): the clips {", ".join(HELD_OUT_CLIPS)} and CMU subjects
{", ".join(HELD_OUT_SUBJECTS)} (their motions and their bodies).**
People: each window's motion re-posed onto one of the training bodies (`models/bodies/bodies.json`,
bone groups jittered by {PEOPLE_JITTER:.0%}), statures {STATURE_RANGE[0]}-{STATURE_RANGE[1]} m.
Drone viewpoints: {DRONE_VIEWS.distance[0]:g}-{DRONE_VIEWS.distance[1]:g} m from the subject, elevation
{DRONE_VIEWS.elevation_deg[0]:g} to {DRONE_VIEWS.elevation_deg[1]:g} deg, any bearing, field of view
{DRONE_VIEWS.fov_y_deg[0]:g}-{DRONE_VIEWS.fov_y_deg[1]:g} deg, gimbal roll +-{DRONE_VIEWS.roll_deg:g} deg,
aimed at the subject's centre with ~2 deg jitter; frame interval 1/30-1/5 s. Training noise:
BlazePose's measured errors (`detector_errors.json`, from `scripts/eval_perception.py
--error-model`: per-joint offset held over a window, {min(_BIAS):.1%}-{max(_BIAS):.1%} of the body's
image height, per-frame jitter {min(_JITTER):.1%}-{max(_JITTER):.1%}, {_M["swap_probability"]:.1%} of frames
left/right swapped) at 0.25-1.25x per window, plus sigma U(0.5, 3) px (20 % without), dropout up
to {1.5 * _M["dropout"]:.0%} (30 % none), mirror augmentation{body}.

## Training
{args.steps} steps, batch {args.batch}, Adam(W) lr {args.lr} with cosine decay, seed {args.seed},
bone-length loss weight {args.bone_weight},
one CPU thread, {info["minutes"]:.1f} min. Final training loss (mean of the last 200 steps,
normalized units): {info["final_loss"]:.4f}.

## Accuracy on the held-out clips (MPJPE [mm], last frame of each window)
{args.eval_windows} windows per group; GT 2D = exact projections; noisy 2D = "BlazePose-like":
the measured errors at their measured strength, sigma U(1, 2) px, {_M["dropout"]:.1%} dropout filled
with the previous frame. Groups: the DeepMimic held-out clips and the Jump
clips of held-out subjects on the held-out bodies; cmuNN = that subject's own ASF clips and body.
Normalized prediction scaled by least squares to the
ground truth; "Procrustes" also rotates it (similarity alignment). Targets: 45 mm (GT 2D),
60 mm (noisy 2D).

{format_results(results)}

For comparison, the same evaluation on fresh windows of the *training* clips gives
{seen["gt2d"][0]:.1f} mm (GT 2D) and {seen["noisy2d"][0]:.1f} mm (noisy 2D) ({args.eval_windows}
windows): the gap to the held-out figures is what novelty of motion and body costs.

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
    parser.add_argument("--arch", choices=("window_mlp", "seq2seq"), default="window_mlp")
    parser.add_argument("--lr", type=float, default=None, help="default 1e-3 (window_mlp), 2e-3 (seq2seq)")
    parser.add_argument("--window", type=int, default=DEFAULT_WINDOW)
    parser.add_argument("--width", type=int, default=512, help="window_mlp: layer width")
    parser.add_argument("--blocks", type=int, default=2, help="window_mlp: residual blocks")
    parser.add_argument("--dropout", type=float, default=0.1, help="window_mlp: dropout")
    parser.add_argument("--no-gravity", action="store_true", help="window_mlp: no up input")
    parser.add_argument("--hidden", type=int, default=192, help="seq2seq: LSTM size")
    parser.add_argument("--layers", type=int, default=1, help="seq2seq: LSTM layers")
    parser.add_argument("--no-mask", action="store_true", help="seq2seq: do not feed the observed mask")
    parser.add_argument(
        "--no-decoder-2d", action="store_true", help="seq2seq: decoder sees only its last output"
    )
    parser.add_argument("--no-body-augmentation", action="store_true", help="no limb mixing etc.")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--bone-weight", type=float, default=0.0, help="weight of the bone-length loss")
    parser.add_argument("--eval-every", type=int, default=1000)
    parser.add_argument("--eval-windows", type=int, default=1000, help="final evaluation, per held-out clip")
    parser.add_argument("--out", type=Path, default=LIFTER_WEIGHTS.parent)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--corpus", type=Path, help="clips of scripts/import_mocap.py (CMU mocap)")
    parser.add_argument("--bodies", type=Path, default=bodies.BODIES_FILE, help="people to re-pose onto")
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    train_clips = training_clips(args.corpus)
    bank = ClipBank(train_clips)
    train_people, held_people, held_names = split_people(args.bodies)
    groups = eval_groups(args.corpus, held_people)
    body = NO_BODY_AUGMENTATION if args.no_body_augmentation else TRAIN_BODY
    if train_people is not None and body != NO_BODY_AUGMENTATION:
        body = dataclasses.replace(body, bone_scale=0.0)  # the people's own variety instead
    watch_sets = make_eval_sets(args.window, max(16, args.eval_windows // 4), args.seed + 1000, groups)
    print(
        f"{len(bank.names)} training clips, "
        f"{0 if train_people is None else len(train_people)} training bodies; "
        f"held out: {', '.join(groups)} on {', '.join(held_names) or 'their own bodies'}"
    )

    if args.arch == "window_mlp":
        model = WindowMlpLifter(args.window, args.width, args.blocks, args.dropout, not args.no_gravity)
        args.lr = args.lr or 1e-3
    else:
        model = Seq2SeqLifter(
            window=args.window,
            hidden_size=args.hidden,
            num_layers=args.layers,
            use_observed_mask=not args.no_mask,
            decoder_sees_2d=not args.no_decoder_2d,
        )
        args.lr = args.lr or 2e-3
    model.train()
    opt = torch.optim.AdamW(
        model.parameters(), lr=args.lr, weight_decay=1e-4 if args.arch == "window_mlp" else 0.0
    )
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(s / max(args.steps, 1), 1.0)))
    )
    history, losses = [], []
    start = time.perf_counter()
    bar = tqdm(range(1, args.steps + 1), disable=args.quiet, desc="train lifter", mininterval=2.0)
    for step in bar:
        data = synth_windows(bank, rng, args.batch, args.window, TRAIN_NOISE, body, train_people)
        x, m, y, g = batch_tensors(data)
        up = perturb_up(g, rng) if model.use_gravity else None  # no draws for a seq2seq run
        loss = lifter_loss(model(x, m, up), y, args.bone_weight)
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
    results = evaluate(model, make_eval_sets(args.window, args.eval_windows, args.seed + 2000, groups))
    seen = {"training clips": (train_clips, train_people)}
    train_results = evaluate(model, make_eval_sets(args.window, args.eval_windows, args.seed + 3000, seen))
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
        "train_clips": [Path(c).stem for c in train_clips],
        "held_out_clips": list(HELD_OUT_CLIPS),
        "held_out_subjects": list(HELD_OUT_SUBJECTS),
        "held_out_bodies": held_names,
        "mpjpe_mm_all": {k: list(v) for k, v in results["all"].items()},
        "mpjpe_mm_training_clips": {k: list(v) for k, v in train_results["all"].items()},
    }
    weights = args.out / "lifter.pt"
    save_lifter(model, weights, training)
    plot_curve(history, args.out / "learning_curve.png", f"{type(model).__name__} training")
    write_readme(
        args.out / "README.md",
        args,
        model,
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
