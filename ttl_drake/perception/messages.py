"""Structured messages that travel on the perception stages' abstract ports."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ttl_drake.skeleton import NUM_JOINTS


def _nan(shape) -> np.ndarray:
    return np.full(shape, np.nan)


@dataclass(frozen=True, eq=False)
class Skeleton2d:
    """A 2D skeleton detected in one camera frame (skeleton.JOINT_NAMES order).

    Attributes:
        uv: (14, 2) pixel coordinates in the full-resolution image (u right, v down).
        confidence: (14,) detector confidence in [0, 1] (0 for a joint that was filled in).
        observed: (14,) True where the joint was seen in this frame; False where it was filled
            with the previous frame's value (paper Sec. III-A) or is unknown (then uv is NaN).
        person_found: False for a frame with no person (uv keeps the last known values, if any).
        time: capture time of the image the skeleton was detected in [s].
    """

    uv: np.ndarray = field(default_factory=lambda: _nan((NUM_JOINTS, 2)))
    confidence: np.ndarray = field(default_factory=lambda: np.zeros(NUM_JOINTS))
    observed: np.ndarray = field(default_factory=lambda: np.zeros(NUM_JOINTS, dtype=bool))
    person_found: bool = False
    time: float = float("nan")

    @property
    def complete(self) -> bool:
        """Every joint has a value (observed now or filled from before)."""
        return bool(np.all(np.isfinite(self.uv)))


@dataclass(frozen=True, eq=False)
class Skeleton3d:
    """A normalized 3D pose in camera coordinates (zero mean, unit std: no scale, no depth).

    Attributes:
        joints: (14, 3) in the camera frame C (x right, y down, z forward), normalized.
        valid: False until the lifter has a full window of complete 2D skeletons.
        time: capture time of the newest 2D skeleton it was lifted from [s].
        source: that newest 2D skeleton (localization needs the pair, Eq. 2-3).
        depth_bias: the lifter's measured pelvis depth ratio (its pose placed at the true
            stature, over the truth; ``scripts/calibrate_lifter.py``): the lifted bones come out
            short against the pose's spread, so its depth per metre of stature is too far by
            this factor, and localization divides it out. 1 for a true pose.
    """

    joints: np.ndarray = field(default_factory=lambda: _nan((NUM_JOINTS, 3)))
    valid: bool = False
    time: float = float("nan")
    source: Skeleton2d | None = None
    depth_bias: float = 1.0
