"""Pelvis depth ratio on a simulated run (`ttl-drake simulate`), split into its 2D and 3D causes.

Usage::

    python scripts/eval_run_depth.py runs/<run folder>

For every detector frame with a lifted pose, the localizer's own weak-perspective step
(``scale_math.subject_reference``) places a pose at the subject's true stature from its 2D
joints; printed is the median of the placed pelvis depth over the true one (camera frame, from
the run's vehicle state, gimbal angles and ground-truth joints) for the four pairings of
{BlazePose 2D, true 2D} x {lifted 3D, true 3D}, and the lifted pose's bone-length stature over the
truth's (both normalized). "true 2D + true 3D" checks the method itself (~1.00). Target for the
lifter: BlazePose 2D + lifted 3D within 1 +- 0.03 (issue 11).
"""

import sys

import numpy as np

from ttl_drake import skeleton as sk
from ttl_drake.camera import intrinsic_matrix
from ttl_drake.localization.scale_math import normalized_stature, subject_reference
from ttl_drake.scenario import LoadScenario
from ttl_drake.world.gimbal import camera_pose
from ttl_drake.world.scene import camera_info

run = sys.argv[1] if len(sys.argv) > 1 else sys.exit(__doc__)
s = np.load(f"{run}/signals.npz")
sc = LoadScenario()
K = intrinsic_matrix(camera_info(sc.camera))
f, c = K[0, 0], K[:2, 2]
t30 = s["frame_t"]
rows = []
for i, t in enumerate(s["joints_2d_capture_t"]):
    if not s["joints_2d_person_found"][i]:
        continue
    # the lifter output whose capture time is t
    j = np.flatnonzero(np.isclose(s["pose_3d_normalized_capture_t"], t) & s["pose_3d_normalized_valid"])
    if not len(j):
        continue
    k = int(np.argmin(np.abs(s["vehicle_state_t"] - t)))
    X_WC = camera_pose(s["vehicle_state"][k], s["gimbal_angles"][k], np.array(sc.gimbal.mount_offset))
    pW = s["joints_W"][k].reshape(14, 3)
    pC = X_WC.inverse().multiply(pW.T).T
    truth_depth = sk.mid_hip(pC)[2]
    height = float(s["true_height"])
    uv_det = s["joints_2d_uv"][i] - c
    uv_gt = s["ground_truth_pixels"][int(np.argmin(np.abs(t30 - t)))] - c
    P_lift = s["pose_3d_normalized"][j[0]]
    P_true = (pC - pC.mean(0)) / (pC - pC.mean(0)).std()
    r = []
    for uv in (uv_det, uv_gt):
        for P in (P_lift, P_true):
            r.append(subject_reference(uv, P, f, f)[2] * height / truth_depth)
    rows.append(r + [normalized_stature(P_lift) / normalized_stature(P_true)])
rows = np.array(rows)
print(f"{run}: {len(rows)} frames; median pelvis depth ratio (estimated / true):")
print(f"  BlazePose 2D + lifted 3D   {np.median(rows[:, 0]):.3f}")
print(f"  BlazePose 2D + true 3D     {np.median(rows[:, 1]):.3f}")
print(f"  true 2D      + lifted 3D   {np.median(rows[:, 2]):.3f}")
print(f"  true 2D      + true 3D     {np.median(rows[:, 3]):.3f}")
print(f"  lifted / true normalized stature {np.median(rows[:, 4]):.3f}")
