"""Real pixels of a real person with an independent 3D reference (tests/fixtures/real_footage).

Eight frames of Pose2Sim's calibrated 4-camera capture (BSD-3-Clause; SOURCE.md), as a virtual
camera that cuts to another view every 2 frames (baselines 2.9-6 m), with two other people in
view: the detector, tracking from frame to frame as it does in ``localize``, must find the man
where the pelvis triangulated from all four views projects. The full recordings are scored by
scripts/bench_real_footage.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ttl_drake import skeleton as sk
from ttl_drake.localization.offline import LoadRecording
from ttl_drake.perception.detector import BlazePoseFrameDetector, blazepose_to_joints

FIXTURE = Path(__file__).parent / "fixtures" / "real_footage"


def _projected_pelvis(rec, i: int) -> np.ndarray:
    """The triangulated pelvis (ground_truth.csv) in frame i's pixels (its own intrinsics)."""
    gt = rec.ground_truth
    pelvis = np.array([np.interp(rec.times[i], gt[:, 0], gt[:, k]) for k in (1, 2, 3)])
    p_C = rec.poses[i].inverse().multiply(pelvis)
    K = rec.frame_K[i] if rec.frame_K is not None else rec.K
    uvw = K @ p_C
    return uvw[:2] / uvw[2]


def _mid_hip_errors(rec, frames, detector) -> np.ndarray:
    """Pixels from the detected mid-hip to the projected four-view pelvis, frame by frame, the
    region carried from each frame to the next as localize does (inf: nobody found)."""
    region, errors = None, []
    for i in frames:
        detection = detector.detect(rec.image(i), None, region)
        if detection is None:
            errors.append(np.inf)
            continue
        joints, _ = blazepose_to_joints(detection.landmarks, detection.visibility)
        mid_hip = 0.5 * (joints[sk.JOINT_INDEX["left_hip"]] + joints[sk.JOINT_INDEX["right_hip"]])
        errors.append(np.linalg.norm(mid_hip - _projected_pelvis(rec, i)))
        region = detection.region
    print("mid-hip vs triangulated pelvis [px]:", np.round(errors, 1))
    return np.array(errors)


def test_the_detector_finds_the_real_person_where_four_views_put_him():
    # Frames 0-1: one view (cam04), the man in front. The reference reprojects with a median
    # 6.8 px (p90 12.9 px) at full size; these frames are half size and he is ~400 px tall:
    # 10 px is 2.5 % of him.
    rec = LoadRecording(FIXTURE)
    errors = _mid_hip_errors(rec, [0, 1], BlazePoseFrameDetector("crop"))
    assert np.all(errors < 10.0), errors


@pytest.mark.xfail(
    strict=True,
    reason="issue 35 (several people): after a cut to another view the fresh detection takes the "
    "best-scoring person, here the CG woman in the foreground, 100-300 px from the subject",
)
def test_across_cuts_the_detector_stays_on_the_subject():
    rec = LoadRecording(FIXTURE)
    errors = _mid_hip_errors(rec, range(len(rec.frames)), BlazePoseFrameDetector("crop"))
    assert np.sum(errors < 20.0) >= len(errors) - 1, errors
