"""Tests for ttl_drake.perception.detector.

References are independent of the code under test: BlazePose's published landmark numbering
(written out here), hand-worked pixel arithmetic, a pinhole projection written out from fx, fy,
cx, cy, the ground-truth joints of a rendered mannequin, and what one sees in two real photos.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.analysis import Simulator
from pydrake.systems.sensors import CameraInfo, ImageRgba8U

from ttl_drake import skeleton as sk
from ttl_drake.perception.detector import (
    CROWN_FACTOR,
    ProjectedKeypointDetector,
    blazepose_to_joints,
    crop_window_around,
    extract_window,
    fill_missing,
)
from ttl_drake.perception.messages import Skeleton2d

# Debian's opencv-doc package ships these photos (apt-get install opencv-doc).
PHOTOS = Path("/usr/share/doc/opencv-doc/examples/data")
J = sk.JOINT_INDEX
LEFT_RIGHT = [(J[f"left_{p}"], J[f"right_{p}"]) for p in ("shoulder", "elbow", "hand", "hip", "knee", "foot")]


def _rgba(rgb: np.ndarray) -> ImageRgba8U:
    image = ImageRgba8U(rgb.shape[1], rgb.shape[0])
    image.mutable_data[:, :, :3] = rgb
    image.mutable_data[:, :, 3] = 255
    return image


def _step(dut, context, simulator, image, k, period):
    """Feeds frame k and processes the update scheduled at k * period."""
    dut.GetInputPort("color_image").FixValue(context, image)
    simulator.AdvanceTo((k + 0.5) * period)
    return dut.GetOutputPort("joints_2d").Eval(context)


# --- Pure functions ---------------------------------------------------------------------------


def test_blazepose_mapping_follows_the_published_landmark_numbering():
    # BlazePose 33 (MediaPipe docs): 0 nose, 11/12 left/right shoulder, 13/14 elbows,
    # 15/16 wrists, 23/24 hips, 25/26 knees, 27/28 ankles.
    expected = {
        "nose": 0,
        "left_shoulder": 11,
        "right_shoulder": 12,
        "left_elbow": 13,
        "right_elbow": 14,
        "left_hand": 15,
        "right_hand": 16,
        "left_hip": 23,
        "right_hip": 24,
        "left_knee": 25,
        "right_knee": 26,
        "left_foot": 27,
        "right_foot": 28,
    }
    landmarks = np.column_stack([np.arange(33) * 10.0, 1000.0 + np.arange(33), np.zeros(33)])
    visibility = np.linspace(0.2, 0.99, 33)
    uv, confidence = blazepose_to_joints(landmarks, visibility)
    for name, index in expected.items():
        np.testing.assert_allclose(uv[J[name]], [10.0 * index, 1000.0 + index])
        assert confidence[J[name]] == pytest.approx(visibility[index])


def test_crown_is_above_the_head_middle_along_the_face_up_direction():
    landmarks = np.zeros((33, 3))
    visibility = np.full(33, 0.9)
    # Upright face: eyes at v = 100, ears at v = 104, mouth 20 px below the eyes.
    landmarks[2, :2], landmarks[5, :2] = (110, 100), (90, 100)  # left, right eye
    landmarks[7, :2], landmarks[8, :2] = (120, 104), (80, 104)  # left, right ear
    landmarks[9, :2], landmarks[10, :2] = (105, 120), (95, 120)  # mouth corners
    visibility[8] = 0.3
    uv, confidence = blazepose_to_joints(landmarks, visibility)
    np.testing.assert_allclose(uv[J["head"]], [100.0, 102.0 - CROWN_FACTOR * 20.0])
    assert confidence[J["head"]] == pytest.approx(0.3)  # the least visible landmark it uses
    # The head lying on its side (up = +u): the crown moves along +u.
    rotated = landmarks.copy()
    rotated[:, 0], rotated[:, 1] = -landmarks[:, 1] + 300, landmarks[:, 0]
    uv, _ = blazepose_to_joints(rotated, visibility)
    np.testing.assert_allclose(uv[J["head"]], [300 - 102.0 + CROWN_FACTOR * 20.0, 100.0])


def test_fill_missing_takes_previous_values_for_unseen_joints():
    previous = np.arange(28, dtype=float).reshape(14, 2)
    previous[3] = np.nan  # never known
    uv = previous + 100.0
    uv[3] = (7.0, 8.0)  # the detector's guess for a joint with no history
    observed = np.ones(14, bool)
    observed[[1, 3, 5]] = False
    out_uv, out_conf = fill_missing(previous, uv, np.full(14, 0.8), observed)
    np.testing.assert_array_equal(out_uv[[1, 5]], previous[[1, 5]])
    np.testing.assert_array_equal(out_conf[[1, 5]], 0.0)
    np.testing.assert_array_equal(out_uv[3], (7.0, 8.0))
    np.testing.assert_array_equal(out_uv[observed], uv[observed])
    np.testing.assert_array_equal(out_conf[observed], 0.8)


def test_extract_window_maps_pixels_with_the_stated_convention():
    rgb = np.zeros((100, 160, 3), np.uint8)
    rgb[40, 155] = 255  # one bright pixel near the right edge
    window = crop_window_around(np.array([145.0, 30.0, 165.0, 50.0]), margin=0.5)
    u0, v0, side = window
    assert (u0, v0, side) == (135, 20, 40)  # 20 px box + 10 px each way, centred on (155, 40)
    crop = extract_window(rgb, window, out_size=160)  # 4x upscale, partly outside the image
    assert crop.shape == (160, 160, 3)
    assert crop[:, 4 * (160 - u0) :].max() == 0  # zero padding beyond the image's right edge
    vv, uu = np.unravel_index(np.argmax(crop[:, :, 0]), crop.shape[:2])
    # Back to the frame: crop pixel i is at continuous (i + 0.5) / 4, pixel centres at +0.5.
    assert u0 + (uu + 0.5) * side / 160 - 0.5 == pytest.approx(155, abs=0.2)
    assert v0 + (vv + 0.5) * side / 160 - 0.5 == pytest.approx(40, abs=0.2)


# --- The BlazePose detector on real photos ------------------------------------------------------


@pytest.fixture(scope="module")
def blazepose_systems():
    from ttl_drake.perception.detector import SkeletonDetector2D

    return {mode: SkeletonDetector2D(period=0.1, mode=mode) for mode in ("downscale", "crop")}


def _photo(name: str) -> np.ndarray:
    path = PHOTOS / name
    if not path.is_file():
        pytest.skip(f"{path} missing: apt-get install opencv-doc")
    import cv2

    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


@pytest.mark.parametrize("mode", ["downscale", "crop"])
@pytest.mark.parametrize("photo", ["messi5.jpg", "basketball1.png"])
def test_real_photo_gives_a_plausible_skeleton(blazepose_systems, mode, photo):
    dut = blazepose_systems[mode]
    context = dut.CreateDefaultContext()
    rgb = _photo(photo)
    skeleton = _step(dut, context, Simulator(dut, context), _rgba(rgb), 0, 0.1)
    assert skeleton.person_found and skeleton.complete
    uv, v = skeleton.uv, skeleton.uv[:, 1]
    h, w = rgb.shape[:2]
    assert np.all((uv > -0.1 * w) & (uv < 1.1 * np.array([w, h])))
    # Both photos: an upright player facing the camera (v grows downwards).
    assert v[J["head"]] < v[J["nose"]] < min(v[J["right_shoulder"]], v[J["left_shoulder"]])
    for side in ("left", "right"):
        assert v[J[f"{side}_shoulder"]] < v[J[f"{side}_hip"]] < v[J[f"{side}_knee"]]
    # Facing the camera, the subject's right side is on the image's left.
    assert uv[J["right_shoulder"], 0] < uv[J["left_shoulder"], 0]
    assert uv[J["right_hip"], 0] < uv[J["left_hip"], 0]


# --- The BlazePose detector on rendered mannequin frames ---------------------------------------


def _project_by_hand(X_WC: RigidTransform, p_W: np.ndarray, fx, fy, cx, cy) -> np.ndarray:
    R, p = X_WC.rotation().matrix(), X_WC.translation()
    p_C = (np.asarray(p_W) - p) @ R  # R^T (p_W - p) for each row
    return np.column_stack([fx * p_C[:, 0] / p_C[:, 2] + cx, fy * p_C[:, 1] / p_C[:, 2] + cy])


@pytest.fixture(scope="module")
def mannequin_frames():
    """Frames of the sim's gimbal camera at the orbit start (640x360, 4.5 m), at two azimuths, and
    one with the gimbal turned up to the sky."""
    from ttl_drake.diagrams import MakeSimDiagram
    from ttl_drake.scenario import LoadScenario

    scenario = LoadScenario()
    scenario.camera.width, scenario.camera.height = 640, 360
    scenario.camera.processing_width, scenario.camera.processing_height = 304, 176
    scenario.flight.radius = 4.5
    f = 0.5 * 360 / np.tan(0.5 * np.radians(scenario.camera.fov_y_deg))
    frames = {}
    for name, azimuth in (("front", 0.0), ("oblique", 35.0)):
        scenario.flight.start_azimuth_deg = azimuth
        sim = MakeSimDiagram(scenario)
        context = sim.diagram.CreateDefaultContext()
        sim.SetInitialConditions(context)
        vehicle = sim.diagram.GetSubsystemByName("vehicle")
        vehicle_context = vehicle.GetMyContextFromRoot(context)
        human = sim.diagram.GetSubsystemByName("human_motion")
        joints = human.GetOutputPort("joints_W").Eval(human.GetMyContextFromRoot(context)).reshape(-1, 3)
        X_WC = vehicle.GetOutputPort("X_WC").Eval(vehicle_context)
        gt = _project_by_hand(X_WC, joints, f, f, 319.5, 179.5)
        frames[name] = (_rgba(vehicle.GetOutputPort("color_image").Eval(vehicle_context).data[:, :, :3]), gt)
        if name == "front":
            gimbal = vehicle.GetSubsystemByName("gimbal")
            yaw, _ = gimbal.GetOutputPort("gimbal_angles").Eval(gimbal.GetMyContextFromRoot(context))
            gimbal.GetMyMutableContextFromRoot(context).SetDiscreteState(np.array([yaw + np.pi, 0.4]))
            sky = vehicle.GetOutputPort("color_image").Eval(vehicle_context).data[:, :, :3]
            frames["sky"] = (_rgba(sky), None)
    return frames


@pytest.mark.parametrize("view", ["front", "oblique"])
@pytest.mark.parametrize("mode", ["downscale", "crop"])
def test_mannequin_joints_match_ground_truth(blazepose_systems, mannequin_frames, mode, view):
    dut = blazepose_systems[mode]
    context = dut.CreateDefaultContext()
    image, gt = mannequin_frames[view]
    skeleton = _step(dut, context, Simulator(dut, context), image, 0, 0.1)
    assert skeleton.person_found
    height = np.ptp(gt[:, 1])
    assert 90 < height < 160  # the subject (crown to ankles) is ~115 px tall here
    errors = np.linalg.norm(skeleton.uv - gt, axis=1)
    # BlazePose's joints sit ~1-2 % of the body height from the mannequin's (shoulder and ankle
    # definitions differ): a few pixels here; the 304x176 input (downscale) costs a little more.
    assert np.median(errors[skeleton.observed]) < (4.0 if mode == "crop" else 6.0)
    assert skeleton.observed.sum() >= 12
    # Left and right: the labelling fits far better than its mirror image.
    for left, right in LEFT_RIGHT:
        direct = errors[left] + errors[right]
        mirrored = np.linalg.norm(skeleton.uv[left] - gt[right]) + np.linalg.norm(
            skeleton.uv[right] - gt[left]
        )
        if np.linalg.norm(gt[left] - gt[right]) > 15:  # sides far enough apart to tell
            assert direct < 0.5 * mirrored, sk.JOINT_NAMES[left]


@pytest.mark.parametrize("mode", ["downscale", "crop"])
def test_frame_without_person_keeps_last_values(blazepose_systems, mannequin_frames, mode):
    dut = blazepose_systems[mode]
    context = dut.CreateDefaultContext()
    simulator = Simulator(dut, context)
    first = _step(dut, context, simulator, mannequin_frames["front"][0], 0, 0.1)
    assert first.person_found
    blank = _rgba(np.full((360, 640, 3), 128, np.uint8))
    for k, image in enumerate([mannequin_frames["sky"][0], blank, ImageRgba8U()], start=1):
        skeleton = _step(dut, context, simulator, image, k, 0.1)
        assert not skeleton.person_found
        assert not skeleton.observed.any()
        np.testing.assert_array_equal(skeleton.uv, first.uv)
        # No region to track from either: the next frame is detected from scratch.
        assert np.all(np.isnan(context.get_discrete_state(1).get_value()))
        assert skeleton.time == pytest.approx(0.1 * k)
    # And it finds the subject again.
    assert _step(dut, context, simulator, mannequin_frames["front"][0], 4, 0.1).person_found


def _counting_detector_calls(frame_detector):
    """Counts the pose detector's runs (a spy on the real method; results unchanged)."""
    pose = frame_detector._pose
    calls = []
    real = pose.detect_person

    def counted(rgb):
        calls.append(rgb.shape)
        return real(rgb)

    pose.detect_person = counted
    return calls


@pytest.mark.parametrize("mode", ["downscale", "crop"])
def test_a_tracked_frame_needs_no_fresh_detection_and_agrees_with_one(mannequin_frames, mode):
    from ttl_drake.perception.detector import SkeletonDetector2D

    image, gt = mannequin_frames["front"]
    tracking = SkeletonDetector2D(period=0.1, mode=mode)
    fresh = SkeletonDetector2D(period=0.1, mode=mode, track=False)
    calls = _counting_detector_calls(tracking._detector)
    context = tracking.CreateDefaultContext()
    simulator = Simulator(tracking, context)
    first = _step(tracking, context, simulator, image, 0, 0.1)
    assert first.person_found and len(calls) >= 1  # crop: the whole frame, then a centred window
    detector_runs = len(calls)
    region = context.get_discrete_state(1).get_value()  # hip centre and scale point, pixels
    hips = 0.5 * (gt[J["left_hip"]] + gt[J["right_hip"]])
    assert np.linalg.norm(region[:2] - (hips + 0.5)) < 0.05 * np.ptp(gt[:, 1])  # continuous px
    second = _step(tracking, context, simulator, image, 1, 0.1)
    assert second.person_found and len(calls) == detector_runs  # no full detection: the region held
    fresh_context = fresh.CreateDefaultContext()
    reference = _step(fresh, fresh_context, Simulator(fresh, fresh_context), image, 0, 0.1)
    # The same frame from the tracked region and from the detector's: within ~1 % of the body.
    difference = np.linalg.norm(second.uv - reference.uv, axis=1)
    assert np.median(difference) < 0.012 * np.ptp(gt[:, 1])
    np.testing.assert_array_equal(second.observed, reference.observed)
    # And against the ground truth, as the fresh detection is checked in
    # test_mannequin_joints_match_ground_truth.
    assert np.median(np.linalg.norm(second.uv - gt, axis=1)[second.observed]) < (
        4.0 if mode == "crop" else 6.0
    )


def test_a_cut_hands_on_no_wrong_skeleton_the_tracked_region_is_checked_against_the_detector():
    # Two real photos as a cut: a basketball player, then Messi elsewhere in the frame. Carried
    # into the second photo, the player's region holds part of the crowd, where the landmark model
    # reports a pose (presence above 0.5): the skeleton must come from a fresh detection instead.
    from ttl_drake.perception.detector import BlazePoseFrameDetector

    def photo(name):
        image = cv2.imread(str(PHOTOS / name))
        if image is None:
            pytest.skip(f"{PHOTOS / name} missing: apt-get install opencv-doc")
        return np.ascontiguousarray(cv2.cvtColor(cv2.resize(image, (640, 400)), cv2.COLOR_BGR2RGB))

    before, after = photo("basketball1.png"), photo("messi5.jpg")

    def mid_hip(detection):
        joints, _ = blazepose_to_joints(detection.landmarks, detection.visibility)
        return 0.5 * (joints[J["left_hip"]] + joints[J["right_hip"]])

    # Messi's hips, read off the 640 x 400 photo by eye: u 260-360, v 240-310 px.
    def on_messi(uv):
        return 260 <= uv[0] <= 360 and 240 <= uv[1] <= 310

    checked = BlazePoseFrameDetector("downscale")
    unchecked = BlazePoseFrameDetector("downscale", verify=False)
    region = checked.detect(before).region
    assert on_messi(mid_hip(checked.detect(after, None, region)))
    # What the check prevents (the region alone hands on a skeleton in the crowd, left of him).
    assert not on_messi(mid_hip(unchecked.detect(after, None, region)))


def test_a_region_without_the_person_falls_back_to_the_detector(mannequin_frames):
    from ttl_drake.perception.detector import BlazePoseFrameDetector

    image, gt = mannequin_frames["front"]
    rgb = np.ascontiguousarray(image.data[:, :, :3])
    frame_detector = BlazePoseFrameDetector("crop")
    calls = _counting_detector_calls(frame_detector)
    # A region in the sky above the subject: the landmark model finds no one there.
    empty_region = np.array([60.0, 20.0, 60.0, 5.0])
    detection = frame_detector.detect(rgb, None, empty_region)
    assert detection is not None and len(calls) >= 1
    joints, _ = blazepose_to_joints(detection.landmarks, detection.visibility)
    assert np.median(np.linalg.norm(joints - gt, axis=1)) < 4.0
    # A region with no numbers is no region.
    calls.clear()
    assert frame_detector.detect(rgb, None, np.full(4, np.nan)) is not None and len(calls) >= 1


# --- ProjectedKeypointDetector -----------------------------------------------------------------

WIDTH, HEIGHT = 1280, 720
INFO = CameraInfo(WIDTH, HEIGHT, np.radians(50.0))
K = np.array([[INFO.focal_x(), 0, INFO.center_x()], [0, INFO.focal_y(), INFO.center_y()], [0, 0, 1]])
# A camera 5 m in front of the subject, looking back along -x_W (columns: right, down, forward).
X_WC = RigidTransform(RotationMatrix(np.array([[0.0, 0, -1], [1, 0, 0], [0, -1, 0]])), [5.0, 0.0, 1.0])


def _joints_W(shift=0.0) -> np.ndarray:
    """A standing 14-joint pose near the origin (any points in view will do)."""
    rng = np.random.default_rng(7)
    return np.column_stack(
        [rng.uniform(-0.2, 0.2, 14), rng.uniform(-0.3, 0.3, 14) + shift, np.linspace(1.7, 0.1, 14)]
    )


def _run_projected(dut, joints_per_frame, X=X_WC, period=0.05):
    context = dut.CreateDefaultContext()
    simulator = Simulator(dut, context)
    dut.GetInputPort("X_WC").FixValue(context, X)
    out = []
    for k, joints in enumerate(joints_per_frame):
        dut.GetInputPort("joints_W").FixValue(context, np.ravel(joints))
        simulator.AdvanceTo((k + 0.5) * period)
        out.append(dut.GetOutputPort("joints_2d").Eval(context))
    return out


def test_projected_zero_noise_is_the_exact_projection():
    dut = ProjectedKeypointDetector(K, (WIDTH, HEIGHT), period=0.05)
    joints = _joints_W()
    (skeleton,) = _run_projected(dut, [joints])
    fx, fy, cx, cy = INFO.focal_x(), INFO.focal_y(), INFO.center_x(), INFO.center_y()
    assert (cx, cy) == (639.5, 359.5)
    np.testing.assert_allclose(skeleton.uv, _project_by_hand(X_WC, joints, fx, fy, cx, cy), atol=1e-9)
    assert skeleton.person_found and skeleton.observed.all()
    np.testing.assert_array_equal(skeleton.confidence, 1.0)


def test_projected_noise_has_the_configured_std_and_is_deterministic_per_seed():
    frames = [_joints_W()] * 300
    exact = _project_by_hand(
        X_WC, frames[0], INFO.focal_x(), INFO.focal_y(), INFO.center_x(), INFO.center_y()
    )

    def run(seed, n=300):
        dut = ProjectedKeypointDetector(K, (WIDTH, HEIGHT), 0.05, pixel_noise_std=2.5, seed=seed)
        return _run_projected(dut, frames[:n])

    out = run(3)
    residual = np.array([s.uv - exact for s in out])  # (300, 14, 2): 8400 samples
    assert residual.std() == pytest.approx(2.5, rel=0.04)
    assert abs(residual.mean()) < 0.1
    np.testing.assert_allclose(residual.std(axis=(0, 1)), 2.5, rtol=0.06)  # on each axis
    for a, b in zip(run(3, 5), out[:5], strict=True):
        np.testing.assert_array_equal(a.uv, b.uv)
    assert not np.allclose(run(4, 1)[0].uv, out[0].uv)


def test_projected_dropout_fills_from_previous_frame():
    # The subject slides 1 cm per frame, so a filled value differs from this frame's projection.
    frames = [_joints_W(0.01 * k) for k in range(200)]
    dut = ProjectedKeypointDetector(K, (WIDTH, HEIGHT), 0.05, dropout_probability=0.3, seed=1)
    out = _run_projected(dut, frames)
    f, c = INFO.focal_x(), INFO.center_x()
    exact = [_project_by_hand(X_WC, j, f, f, c, INFO.center_y()) for j in frames]
    dropped = np.array([~s.observed for s in out])
    assert dropped.mean() == pytest.approx(0.3, abs=0.03)
    for k in range(1, len(out)):
        s, previous = out[k], out[k - 1]
        np.testing.assert_allclose(s.uv[s.observed], exact[k][s.observed], atol=1e-9)
        np.testing.assert_array_equal(s.uv[~s.observed], previous.uv[~s.observed])
        assert np.all(s.confidence[~s.observed] == 0)
    assert np.all(np.isnan(out[0].uv[~out[0].observed]))  # nothing to fill from on the first frame


def test_projected_outliers_and_joints_out_of_view():
    joints = _joints_W()
    exact = _project_by_hand(X_WC, joints, INFO.focal_x(), INFO.focal_y(), INFO.center_x(), INFO.center_y())
    dut = ProjectedKeypointDetector(K, (WIDTH, HEIGHT), 0.05, outlier_probability=1.0, outlier_magnitude=40.0)
    (skeleton,) = _run_projected(dut, [joints])
    np.testing.assert_allclose(np.linalg.norm(skeleton.uv - exact, axis=1), 40.0)
    assert skeleton.observed.all()
    # Frame 2: one joint far to the side (off the image), one behind the camera.
    moved = joints.copy()
    moved[2] = [0.0, 20.0, 1.0]
    moved[9] = [8.0, 0.0, 1.0]
    dut = ProjectedKeypointDetector(K, (WIDTH, HEIGHT), 0.05)
    first, second = _run_projected(dut, [joints, moved])
    assert not second.observed[[2, 9]].any() and second.observed.sum() == 12
    np.testing.assert_array_equal(second.uv[[2, 9]], first.uv[[2, 9]])
    # A camera looking away sees nobody: person_found False, the last values kept.
    away = RigidTransform(RotationMatrix(np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])), [5.0, 0.0, 1.0])
    context = dut.CreateDefaultContext()
    dut.GetInputPort("X_WC").FixValue(context, away)
    dut.GetInputPort("joints_W").FixValue(context, joints.ravel())
    context.SetAbstractState(0, Skeleton2d(uv=first.uv, person_found=True))
    Simulator(dut, context).AdvanceTo(0.01)
    lost = dut.GetOutputPort("joints_2d").Eval(context)
    assert not lost.person_found
    np.testing.assert_array_equal(lost.uv, first.uv)


def test_ports_and_no_direct_feedthrough(blazepose_systems):
    projected = ProjectedKeypointDetector(K, (WIDTH, HEIGHT), 0.05)
    for dut, inputs in (
        (blazepose_systems["crop"], ["color_image"]),
        (projected, ["joints_W", "X_WC"]),
    ):
        assert [dut.get_input_port(i).get_name() for i in range(dut.num_input_ports())] == inputs
        assert dut.GetOutputPort("joints_2d").get_name() == "joints_2d"
        # State output ports: the detectors can sit in a feedback loop (gimbal aim from the image).
        assert not any(dut.HasDirectFeedthrough(i, 0) for i in range(dut.num_input_ports()))
        assert isinstance(dut.GetOutputPort("joints_2d").Allocate().get_value(), Skeleton2d)
