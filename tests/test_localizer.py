"""ScaleEstimator and SubjectLocalizer systems in isolation, on synthetic ground truth."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from ttl_drake import skeleton as sk
from ttl_drake.localization.camera_pose_history import PoseHistory
from ttl_drake.localization.localizer import (
    LOC_HEIGHT,
    LOC_POSITION,
    LOC_STATUS,
    SCALE_ALPHA,
    SCALE_HEIGHT,
    SCALE_VALID,
    LocalizationStatus,
    ScaleEstimator,
    SubjectLocalizer,
)
from ttl_drake.localization.scale_math import normalized_stature
from ttl_drake.motion.clips import load_clip, retarget_height
from ttl_drake.perception.messages import Skeleton2d, Skeleton3d
from ttl_drake.world.gimbal import camera_rotation, look_angles

F, CX, CY = 772.0, 639.5, 359.5
K = np.array([[F, 0, CX], [0, F, CY], [0, 0, 1.0]])
PERIOD = 2.0 / 14  # 15 frames in 2 s


def _views(height=1.75, distance=5.0, displacement=1.2, frames=15, nav_scale=1.0):
    """A static subject seen from a camera sliding sideways; returns poses and the nav history."""
    c = retarget_height(load_clip("walk"), height)
    body = c.positions[0] - np.array([*sk.mid_hip(c.positions[0])[:2], 0.0])
    centre = body.mean(axis=0)  # the camera aims here
    history = PoseHistory()
    poses = []
    for i, s in enumerate(np.linspace(-displacement / 2, displacement / 2, frames)):
        t = (i + 1) * PERIOD
        p = np.array([-distance, s, 2.5])
        R = camera_rotation(*look_angles(p, centre)).matrix()
        P_C = (body - p) @ R
        uv = F * P_C[:, :2] / P_C[:, 2:3] + [CX, CY]
        # The navigation system may report the camera's motion wrongly scaled (nav_scale).
        history = history.appended(t, R, nav_scale * p, horizon=10.0)
        source = Skeleton2d(
            uv=uv, confidence=np.ones(14), observed=np.ones(14, bool), person_found=True, time=t
        )
        poses.append(Skeleton3d(joints=sk.normalize_pose(P_C), valid=True, time=t, source=source))
    return poses, history, sk.mid_hip(body)


def _run(dut, poses, history, extra=None):
    context = dut.CreateDefaultContext()
    dut.GetInputPort("camera_pose_history").FixValue(context, history)
    if extra:
        extra(context)
    sim = Simulator(dut, context)
    for pose in poses:
        dut.GetInputPort("pose_3d_normalized").FixValue(context, pose)
        sim.AdvanceTo(pose.time + 0.5 * PERIOD)
    return context


def test_scale_from_the_sideways_manoeuvre():
    poses, history, _ = _views(height=1.75)
    dut = ScaleEstimator(K, PERIOD)
    context = _run(dut, poses, history)
    scale = dut.GetOutputPort("scale").Eval(context)
    assert scale[SCALE_VALID] == 1.0
    # alpha is the stature (the pose is rescaled to unit stature): within the anthropometric
    # ankle-height prior (1.5 %) and weak perspective (1 %).
    assert scale[SCALE_HEIGHT] == pytest.approx(1.75, rel=0.025)
    assert scale[SCALE_ALPHA] == scale[SCALE_HEIGHT]


def test_scale_is_invalid_until_the_window_is_full():
    poses, history, _ = _views()
    dut = ScaleEstimator(K, PERIOD)
    context = _run(dut, poses[:14], history)
    assert dut.GetOutputPort("scale").Eval(context)[SCALE_VALID] == 0.0


def test_out_of_range_height_slides_the_window():
    # The navigation claims 1.5x the true motion: the implied subject is 2.6 m tall.
    poses, history, _ = _views(height=1.75, nav_scale=1.5)
    dut = ScaleEstimator(K, PERIOD)
    context = _run(dut, poses, history)
    state = dut.state_of(context)
    assert dut.GetOutputPort("scale").Eval(context)[SCALE_VALID] == 0.0
    assert "height" in state.last_reason
    assert len(state.window) == 14  # slid by one frame, as the paper restarts


def _two_passes(second_nav_scale, second_frames=15):
    """Two manoeuvres one after the other: 15 frames with true navigation, then
    ``second_frames`` whose navigation scales the motion (implying a subject second_nav_scale x
    1.75 m tall)."""
    poses, history, _ = _views(height=1.75)
    more, second, _ = _views(height=1.75, nav_scale=second_nav_scale, frames=second_frames)
    shift = len(poses) * PERIOD
    rows = second.rows.copy()
    rows[:, 0] += shift
    history = PoseHistory(np.vstack([history.rows, rows]))
    for pose in more:
        t = pose.time + shift
        source = Skeleton2d(
            uv=pose.source.uv, confidence=np.ones(14), observed=np.ones(14, bool), person_found=True, time=t
        )
        poses.append(Skeleton3d(joints=pose.joints, valid=True, time=t, source=source))
    return poses, history


def test_windows_inconsistent_with_the_running_estimate_are_rejected_however_many():
    # Window 1: 1.75 m. Window 2's navigation is scaled by 0.85: it implies 1.49 m, a valid height
    # but many sigmas from the first; it is rejected and the estimate stays at window 1's.
    poses, history = _two_passes(0.85)
    dut = ScaleEstimator(K, PERIOD)
    context = _run(dut, poses, history)
    state = dut.state_of(context)
    first = state.history[0][2]
    assert first == pytest.approx(1.75, rel=0.025) and state.windows_accepted == 1
    assert state.last_reason.startswith("inconsistent") and state.inconsistent == 1
    assert dut.GetOutputPort("scale").Eval(context)[SCALE_HEIGHT] == first
    # Without the gate the running estimate takes it in (the behaviour this guards against).
    ungated = ScaleEstimator(K, PERIOD, consistency_sigma=np.inf)
    blended = ungated.GetOutputPort("scale").Eval(_run(ungated, poses, history))[SCALE_HEIGHT]
    assert blended < first - 0.05
    # Three more frames: the window slides on, each attempt as inconsistent (a camera moved by
    # the subject biases every window alike), and the first estimate stays.
    poses, history = _two_passes(0.85, second_frames=18)
    dut = ScaleEstimator(K, PERIOD)
    context = _run(dut, poses, history)
    state = dut.state_of(context)
    assert [r[4].split(":")[0] for r in state.history] == ["ok"] + ["inconsistent"] * 4
    assert state.windows_accepted == 1 and state.inconsistent == 4
    assert dut.GetOutputPort("scale").Eval(context)[SCALE_HEIGHT] == first


def test_no_window_is_taken_while_the_camera_follows_the_subject():
    # Two good manoeuvres: both windows count, unless the mapper says the camera follows the
    # subject (tracking) after the first; before any estimate the flag does not stop the first.
    poses, history = _two_passes(1.0)
    for follows, accepted in ((None, 2), (0.0, 2), (1.0, 1)):
        dut = ScaleEstimator(K, PERIOD)

        def fix(context, follows=follows, dut=dut):
            if follows is not None:
                dut.GetInputPort("camera_follows_subject").FixValue(context, [follows])

        context = _run(dut, poses, history, fix)
        state = dut.state_of(context)
        assert state.windows_accepted == accepted, follows
        if follows == 1.0:
            assert state.last_reason.startswith("the camera follows the subject") and state.window == ()


def test_nan_navigation_pose_is_rejected_not_propagated():
    poses, good, _ = _views()
    rows = good.rows.copy()
    rows[:, 10:13] = np.nan  # the vehicle reports NaN positions
    dut = ScaleEstimator(K, PERIOD)
    context = _run(dut, poses, PoseHistory(rows))
    state = dut.state_of(context)
    assert state.rejected_inputs == len(poses)
    assert "navigation" in state.last_reason
    assert dut.GetOutputPort("scale").Eval(context)[SCALE_VALID] == 0.0


def test_localizer_places_the_subject_and_reports_lost():
    poses, history, pelvis = _views()
    # The scale that maps the unit-stature pose to metres: the true pose's own (chain) stature.
    alpha = normalized_stature(retarget_height(load_clip("walk"), 1.75).positions[0])
    dut = SubjectLocalizer(K, PERIOD, lost_timeout=0.5)

    def fix_scale(context):
        dut.GetInputPort("scale").FixValue(context, [alpha, 1.75, 1.0, 0.0, 1.0])

    context = _run(dut, poses, history, fix_scale)
    loc = dut.GetOutputPort("localization").Eval(context)
    assert loc[LOC_STATUS] == LocalizationStatus.LOCALIZED
    assert np.linalg.norm(loc[LOC_POSITION] - pelvis) < 0.05  # 1 % of the 5 m distance
    assert loc[LOC_HEIGHT] == 1.75
    # No more detections: after the timeout the status says LOST and the position is held.
    Simulator(dut, context).AdvanceTo(context.get_time() + 1.0)
    loc2 = dut.GetOutputPort("localization").Eval(context)
    assert loc2[LOC_STATUS] == LocalizationStatus.LOST
    np.testing.assert_array_equal(loc2[LOC_POSITION], loc[LOC_POSITION])


def test_localizer_waits_for_a_valid_scale():
    poses, history, _ = _views()
    dut = SubjectLocalizer(K, PERIOD)

    def no_scale(context):
        dut.GetInputPort("scale").FixValue(context, [np.nan, np.nan, 0.0, np.nan, 0.0])

    context = _run(dut, poses, history, no_scale)
    loc = dut.GetOutputPort("localization").Eval(context)
    assert loc[LOC_STATUS] == LocalizationStatus.INITIALIZING


def test_depth_bias_corrects_the_height_and_leaves_the_place_alone():
    # A lifter whose pose sits c too far per metre of stature (Skeleton3d.depth_bias = c): the
    # reference point is divided by c, so the camera baseline over its change (alpha) grows by c,
    # and alpha x reference, the subject's place, is unchanged (Eq. 6).
    c = 1.04
    poses, history, pelvis = _views(height=1.75)
    biased = [
        Skeleton3d(joints=p.joints, valid=True, time=p.time, source=p.source, depth_bias=c) for p in poses
    ]
    heights = []
    for run in (poses, biased):
        dut = ScaleEstimator(K, PERIOD)
        heights.append(dut.GetOutputPort("scale").Eval(_run(dut, run, history))[SCALE_HEIGHT])
    assert heights[1] == pytest.approx(c * heights[0], rel=1e-6)
    places = []
    for run, height in zip((poses, biased), heights, strict=True):
        dut = SubjectLocalizer(K, PERIOD)

        def fix_scale(context, dut=dut, height=height):
            dut.GetInputPort("scale").FixValue(context, [height, height, 1.0, 0.0, 1.0])

        places.append(
            dut.GetOutputPort("localization").Eval(_run(dut, run, history, fix_scale))[LOC_POSITION]
        )
    np.testing.assert_allclose(places[1], places[0], atol=1e-6)
    assert np.linalg.norm(places[0] - pelvis) < 0.05
