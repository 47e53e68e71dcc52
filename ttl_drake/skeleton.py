"""The paper's 14-joint skeleton (Sec. III-A), its bones, and pose normalization.

Every array of joints in ttl_drake is indexed by ``JOINT_NAMES`` (shape ``(14, D)``).
Conventions:

* ``head`` is the crown (top of the head); ``nose`` the tip of the nose, so the pair also
  gives the facing direction of the head.
* ``hand`` is the wrist and ``foot`` the ankle: the points a 2D detector reports.
* "left" and "right" are the subject's own sides.
"""

from __future__ import annotations

import numpy as np

JOINT_NAMES: tuple[str, ...] = (
    "head",
    "nose",
    "right_shoulder",
    "right_elbow",
    "right_hand",
    "left_shoulder",
    "left_elbow",
    "left_hand",
    "right_hip",
    "right_knee",
    "right_foot",
    "left_hip",
    "left_knee",
    "left_foot",
)
NUM_JOINTS = len(JOINT_NAMES)
# Ankle height as a fraction of stature (Drillis & Contini's anthropometric table: 0.039 H): the
# 14-joint chain ends at the ankles, the stature at the soles.
ANKLE_HEIGHT_FRACTION = 0.039
JOINT_INDEX: dict[str, int] = {name: i for i, name in enumerate(JOINT_NAMES)}

# Rigid segments of the body: their lengths are constant over a motion clip.
BONES: tuple[tuple[str, str], ...] = (
    ("head", "nose"),
    ("right_shoulder", "left_shoulder"),
    ("right_shoulder", "right_elbow"),
    ("right_elbow", "right_hand"),
    ("left_shoulder", "left_elbow"),
    ("left_elbow", "left_hand"),
    ("right_hip", "left_hip"),
    ("right_hip", "right_knee"),
    ("right_knee", "right_foot"),
    ("left_hip", "left_knee"),
    ("left_knee", "left_foot"),
)
BONE_INDICES: tuple[tuple[int, int], ...] = tuple((JOINT_INDEX[a], JOINT_INDEX[b]) for a, b in BONES)


def joint(joints: np.ndarray, name: str) -> np.ndarray:
    """Returns the row of ``joints`` (shape (14, D) or (..., 14, D)) for the named joint."""
    return joints[..., JOINT_INDEX[name], :]


def mid_hip(joints: np.ndarray) -> np.ndarray:
    """The pelvis centre: the midpoint of the hips. Used as the subject's position."""
    return 0.5 * (joint(joints, "right_hip") + joint(joints, "left_hip"))


def mid_shoulder(joints: np.ndarray) -> np.ndarray:
    """The midpoint of the shoulders (the base of the neck)."""
    return 0.5 * (joint(joints, "right_shoulder") + joint(joints, "left_shoulder"))


def bone_lengths(joints: np.ndarray) -> np.ndarray:
    """Lengths of ``BONES`` for joints of shape (..., 14, 3); returns (..., len(BONES))."""
    a = joints[..., [i for i, _ in BONE_INDICES], :]
    b = joints[..., [j for _, j in BONE_INDICES], :]
    return np.linalg.norm(a - b, axis=-1)


def normalize_pose(joints: np.ndarray) -> np.ndarray:
    """Zero mean and unit standard deviation over all coordinates of one pose (paper Sec.
    III-A: the lifter's input and output are normalized like this, so scale and depth are lost).

    Args:
        joints: (14, D) joint coordinates, D = 2 or 3.
    Returns:
        The normalized (14, D) array.
    Raises:
        ValueError: if the pose is degenerate (all joints at one point) or not finite.
    """
    joints = np.asarray(joints, dtype=float)
    if joints.shape[-2] != NUM_JOINTS:
        raise ValueError(f"expected {NUM_JOINTS} joints, got shape {joints.shape}")
    if not np.all(np.isfinite(joints)):
        raise ValueError("pose has non-finite coordinates")
    centered = joints - joints.mean(axis=-2, keepdims=True)
    std = centered.std()
    if std < 1e-9:
        raise ValueError("degenerate pose: all joints coincide")
    return centered / std


def facing_heading(joints: np.ndarray) -> float:
    """Heading (rad about world +z from +x) the body faces: perpendicular to the shoulder line,
    horizontal (the paper's Eq. 8 assumption that the shoulders are parallel to the ground)."""
    left = joint(joints, "left_shoulder") - joint(joints, "right_shoulder")
    forward = np.cross(left, [0.0, 0.0, 1.0])
    return float(np.arctan2(forward[1], forward[0]))


def body_facing_heading(joints: np.ndarray) -> float:
    """Like ``facing_heading`` but from the shoulder and the hip lines together: a lifted pose's
    shoulders alone swing with the arms, the hips with the legs."""

    def forward(a, b):
        left = joint(joints, a) - joint(joints, b)
        f = np.cross(left, [0.0, 0.0, 1.0])
        n = np.linalg.norm(f)
        return f / n if n > 1e-9 else np.zeros(3)

    f = forward("left_shoulder", "right_shoulder") + forward("left_hip", "right_hip")
    return float(np.arctan2(f[1], f[0]))
