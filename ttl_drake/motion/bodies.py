"""Bodies: the segment lengths of real people, and motions re-posed onto them.

A body is the 15 bone lengths of ``TREE``, the 14 joints plus two virtual ones (the pelvis =
mid-hip and the neck = mid-shoulder), measured on a real skeleton's rest pose (the CMU subjects'
ASF / BVH skeletons, ``models/bodies/bodies.json``, made by ``scripts/import_mocap.py``).

``repose`` puts a motion on another body: every frame keeps the source's bone *directions* and
takes the body's *lengths*, so joint angles (and so the motion) are unchanged while proportions
change; the pelvis path is scaled by the ratio of leg lengths (a longer-legged person covers more
ground with the same steps, so the feet do not slide) and the result is set on the ground again
(the lowest sole over the clip at z = 0).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ttl_drake import skeleton
from ttl_drake.motion.clips import MotionClip
from ttl_drake.resources import models_dir

BODIES_FILE = models_dir() / "bodies" / "bodies.json"

# Kinematic tree over the 14 joints plus pelvis (index 14) and neck (15): (parent, child), every
# parent before its children.
PELVIS, NECK = 14, 15
_J = skeleton.JOINT_INDEX
TREE: tuple[tuple[int, int], ...] = (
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
TREE_NAMES: tuple[str, ...] = (
    "right_pelvis",
    "left_pelvis",
    "right_thigh",
    "right_shin",
    "left_thigh",
    "left_shin",
    "spine",
    "right_clavicle",
    "left_clavicle",
    "right_upper_arm",
    "right_forearm",
    "left_upper_arm",
    "left_forearm",
    "neck_to_crown",
    "neck_to_nose",
)
# Bones that share a length scale in jitter (left and right alike).
BONE_GROUPS: tuple[tuple[int, ...], ...] = ((0, 1), (2, 4), (3, 5), (6,), (7, 8), (9, 11), (10, 12), (13, 14))
LEG = (2, 3)  # right thigh + shin: the leg length that scales the pelvis path


def extended(p: np.ndarray) -> np.ndarray:
    """(..., 16, 3): the joints with pelvis and neck appended."""
    hips = skeleton.mid_hip(p)
    neck = skeleton.mid_shoulder(p)
    return np.concatenate([p, hips[..., None, :], neck[..., None, :]], axis=-2)


def tree_bones(p: np.ndarray) -> np.ndarray:
    """(..., 15, 3) bone vectors (child - parent) of ``TREE``."""
    q = extended(p)
    return np.stack([q[..., c, :] - q[..., a, :] for a, c in TREE], axis=-2)


def tree_lengths(p: np.ndarray) -> np.ndarray:
    """(..., 15) lengths of ``TREE``'s bones."""
    return np.linalg.norm(tree_bones(p), axis=-1)


def build(pelvis: np.ndarray, bones: np.ndarray) -> np.ndarray:
    """(..., 14, 3) joints from the pelvis (..., 3) and ``TREE`` bone vectors (..., 15, 3)."""
    out = np.zeros(pelvis.shape[:-1] + (16, 3))
    out[..., PELVIS, :] = pelvis
    for b, (a, c) in enumerate(TREE):
        out[..., c, :] = out[..., a, :] + bones[..., b, :]
    return out[..., :14, :]


@dataclass(frozen=True)
class Body:
    """A person's proportions: ``lengths`` (15,) bone lengths of ``TREE`` [m] at ``stature`` [m]
    (crown above the soles, standing upright)."""

    name: str
    lengths: np.ndarray
    stature: float
    source: str = ""

    def scaled(self, stature: float) -> Body:
        k = stature / self.stature
        return Body(self.name, self.lengths * k, float(stature), self.source)


def upright_stature(lengths: np.ndarray) -> float | np.ndarray:
    """Crown height of a body standing straight: thigh + shin (the mean of both legs) + spine +
    neck-to-crown (legs and spine vertical, the crown above the neck) plus the ankle's height
    (``skeleton.ANKLE_HEIGHT_FRACTION`` of the stature). Source rest poses differ (CMU's spreads
    the legs by 20 deg), so the stature comes from the lengths."""
    lengths = np.asarray(lengths, float)
    leg = 0.5 * lengths[..., [2, 3, 4, 5]].sum(axis=-1)
    stature = (leg + lengths[..., 6] + lengths[..., 13]) / (1 - skeleton.ANKLE_HEIGHT_FRACTION)
    return float(stature) if stature.ndim == 0 else stature


def body_from_rest(name: str, rest: np.ndarray, source: str = "") -> Body:
    """The body of a rest pose (14, 3) [m] (any posture: only its bone lengths are used)."""
    lengths = tree_lengths(rest)
    return Body(name, lengths, upright_stature(lengths), source)


def load_bodies(path: Path = BODIES_FILE) -> dict[str, Body]:
    """The bodies of ``models/bodies/bodies.json``: {name: Body}."""
    data = json.loads(Path(path).read_text())
    if data.get("bones") != list(TREE_NAMES):
        raise ValueError(f"{path}: 'bones' must list {TREE_NAMES}")
    out = {}
    for b in data["bodies"]:
        lengths = np.array(b["lengths"], float)
        if lengths.shape != (len(TREE),) or not np.all(lengths > 0):
            raise ValueError(f"{path}: body {b.get('name')!r} needs {len(TREE)} positive lengths")
        # The stature from the lengths (the file rounds both; this keeps them consistent).
        out[b["name"]] = Body(b["name"], lengths, upright_stature(lengths), b.get("source", ""))
    return out


def load_body(name: str, path: Path = BODIES_FILE) -> Body:
    bodies = load_bodies(path)
    if name not in bodies:
        raise KeyError(f"no body {name!r} in {path}; bodies: {', '.join(sorted(bodies))}")
    return bodies[name]


def repose_positions(positions: np.ndarray, source_lengths: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """(..., F, 14, 3) ``positions`` of a body with rest lengths ``source_lengths`` put on a body
    with rest lengths ``lengths`` (each (15,) or broadcastable to (..., 1, 15)).

    Every bone keeps its direction and is scaled by lengths / source_lengths (so the non-rigid
    ones, spine and neck, keep their own stretch); the pelvis path is scaled about the origin by
    the leg-length ratio; then the lowest joint over the frames is moved to its source height
    times the overall size ratio (same ground contact)."""
    lengths = np.asarray(lengths, float)
    source_lengths = np.asarray(source_lengths, float)
    ratio = lengths / source_lengths
    bones = tree_bones(positions) * ratio[..., None]
    leg = lambda x: x[..., LEG[0]] + x[..., LEG[1]]  # noqa: E731
    leg_ratio = leg(lengths) / leg(source_lengths)
    out = build(skeleton.mid_hip(positions) * leg_ratio[..., None], bones)
    size_ratio = np.sum(lengths, axis=-1) / np.sum(source_lengths, axis=-1)
    if np.ndim(size_ratio) == positions.ndim - 2:  # lengths with a frame axis of 1
        size_ratio = size_ratio[..., 0]
    low_src = positions[..., 2].min(axis=(-1, -2))
    low_new = out[..., 2].min(axis=(-1, -2))
    out[..., 2] += (low_src * size_ratio - low_new)[..., None, None]
    return out


def repose(clip: MotionClip, body: Body) -> MotionClip:
    """The clip on ``body`` (its rest pose on the body's lengths too): see the module docstring."""
    source = tree_lengths(clip.rest_positions)
    positions = repose_positions(clip.positions, source, body.lengths)
    rest = repose_positions(clip.rest_positions[None], source, body.lengths)[0]
    return MotionClip(
        name=clip.name,
        positions=positions,
        fps=clip.fps,
        rest_positions=rest,
        stature=upright_stature(body.lengths),
        loop=clip.loop,
    )
