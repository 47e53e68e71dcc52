"""`ttl-drake localize` on footage as it comes: any frame rate, jittered timestamps, lens
distortion, a zoom, a navigation-to-camera time offset (recording format v2).

Every recording here is cut from one 60 fps simulated flight (a standing 1.8 m subject, the
sideways initialization manoeuvre at 2.7-4.2 s) and localized with BlazePose on its pixels. The
reference is the clean 10 fps cut; each variant must give the same fix (the issue's bounds)."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix

from ttl_drake.localization.offline import (
    LoadRecording,
    LocalizeRecording,
    RecordingError,
    to_reference_camera,
)
from ttl_drake.scenario import LoadScenario
from ttl_drake.simulate import run_simulation

# The README's example flight (a standing 1.8 m subject, the sideways manoeuvre), at 60 fps.
EXAMPLE = Path(__file__).resolve().parents[1] / "diagrams" / "localize_example.yaml"


def _scenario():
    scenario = LoadScenario(EXAMPLE)
    scenario.camera.fps = 60
    scenario.duration = 8.0
    return scenario


DISTORTION = [-0.28, 0.09, 0.0012, -0.0008, -0.012]  # k1 k2 p1 p2 k3: a moderate barrel
WIDE_LENS = [-0.42, 0.18, 0.0012, -0.0008, -0.03]  # a wide action camera's


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim60")
    run_simulation(_scenario(), out, progress=False)
    rec = LoadRecording(out / "recording")
    cap = cv2.VideoCapture(str(out / "recording" / "video.mp4"))
    frames = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(bgr)
    assert len(frames) >= len(rec.times)
    rows = np.loadtxt(out / "recording" / "poses.csv", delimiter=",", skiprows=1)
    return {"folder": out / "recording", "rec": rec, "frames": frames, "rows": rows}


def cut(source, folder, indices, image=None, camera=None, pose_rows=None, intrinsics=None):
    """A recording of the source's frames ``indices`` (PNG, lossless): ``image(bgr, n)`` changes
    a frame, ``camera`` adds to camera.json, ``pose_rows`` replaces the pose columns, and
    ``intrinsics`` (n, 4) adds the v2 per-frame fx, fy, cx, cy columns."""
    folder.mkdir(parents=True)
    (folder / "frames").mkdir()
    cam = json.loads((source["folder"] / "camera.json").read_text())
    (folder / "camera.json").write_text(json.dumps({**cam, **(camera or {})}))
    shutil.copy(source["folder"] / "ground_truth.csv", folder / "ground_truth.csv")
    rows = source["rows"][indices].copy()
    if pose_rows is not None:
        rows[:, 2:9] = pose_rows
    header = "frame,t,x,y,z,qw,qx,qy,qz" + (",fx,fy,cx,cy" if intrinsics is not None else "")
    with open(folder / "poses.csv", "w") as f:
        f.write(header + "\n")
        for n, (i, r) in enumerate(zip(indices, rows, strict=True)):
            extra = [] if intrinsics is None else list(intrinsics[n])
            f.write(",".join(str(v) for v in [n, f"{r[1]:.6f}", *r[2:9], *extra]) + "\n")
            bgr = source["frames"][i] if image is None else image(source["frames"][i], n)
            cv2.imwrite(str(folder / "frames" / f"{n:06d}.png"), bgr)
    return folder


def localize(folder, out):
    summary = LocalizeRecording(folder, out, progress=False)
    table = np.genfromtxt(out / "localization.csv", delimiter=",", names=True, dtype=None, encoding=None)
    fixed = table["status"] == "localized"
    p = np.column_stack([table["x"], table["y"], table["z"]])[fixed]
    return summary, np.median(p, axis=0) if len(p) else np.full(3, np.nan)


@pytest.fixture(scope="module")
def clean(source, tmp_path_factory):
    root = tmp_path_factory.mktemp("clean")
    folder = cut(source, root / "rec", np.arange(0, len(source["rec"].times), 6))
    summary, p = localize(folder, root / "out")
    assert summary["localized_fraction"] > 0.2, summary
    assert summary["position_error_m"]["median"] < 0.6 and abs(summary["height_estimate_m"] - 1.8) < 0.3
    print("clean 10 fps:", json.dumps(summary))
    return summary, p


def same_fix(a, b, tolerance):
    (sa, pa), (sb, pb) = a, b
    assert sb["localized_fraction"] > 0.2, sb
    assert np.linalg.norm(pa - pb) <= tolerance, (pa, pb)
    assert abs(sa["height_estimate_m"] - sb["height_estimate_m"]) <= tolerance, (sa, sb)
    return float(np.linalg.norm(pa - pb))


def test_timestamps_with_60_ms_of_jitter_give_the_clean_fix(source, clean, tmp_path):
    # A 10 fps recording whose frames were captured up to 60 ms off the 10 Hz grid (the nearest
    # 60 fps frame to grid + U(-60, 60) ms): times, poses and images all of the real capture.
    rng = np.random.default_rng(3)
    times = source["rec"].times
    wanted = np.arange(0, times[-1], 0.1) + rng.uniform(-0.06, 0.06, len(np.arange(0, times[-1], 0.1)))
    indices = np.unique(np.clip(np.round(wanted * 60).astype(int), 0, len(times) - 1))
    steps = np.diff(times[indices])
    assert steps.max() - steps.min() > 0.15  # really jittered: 40 ms to 200 ms apart
    result = localize(cut(source, tmp_path / "rec", indices), tmp_path / "out")
    print("jitter:", same_fix(clean, result, 0.10), json.dumps(result[0]))


def test_a_two_second_60_fps_clip_localizes(source, tmp_path):
    times = source["rec"].times
    indices = np.nonzero((times >= 2.6) & (times < 4.6))[0]
    summary, _ = localize(cut(source, tmp_path / "rec", indices), tmp_path / "out")
    print("60 fps, 2 s:", json.dumps(summary))
    assert summary["frames"] == 120 and summary["frame_stride"] == 2
    assert summary["localized_fraction"] > 0.0, summary.get("no_fix")
    assert summary["position_error_m"]["median"] < 0.6 and abs(summary["height_estimate_m"] - 1.8) < 0.3


def test_a_distorted_off_axis_recording_is_detected_as_the_undistorted_one(source, tmp_path):
    # The camera turned 30 deg so the subject is off-axis (distortion is zero at the principal
    # point, where the gimbal keeps the subject): exact for a pinhole, the image warped by
    # K R K^-1 and the pose turned with it. Then a wide lens: each distorted pixel shows the
    # undistorted image where its ray lands (OpenCV's undistortion of the pixel grid).
    from ttl_drake.perception.detector import BlazePoseFrameDetector, blazepose_to_joints, landmark_box

    cam = source["rec"]
    K, (w, h), D = cam.K, cam.size, np.array(WIDE_LENS)
    R_CCturned = RotationMatrix.MakeYRotation(-np.radians(30.0))
    H = K @ R_CCturned.matrix().T @ np.linalg.inv(K)
    grid = np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1).reshape(-1, 1, 2).astype(np.float64)
    lens = cv2.undistortPoints(grid, K, D, P=K).reshape(h, w, 2).astype(np.float32)
    indices = np.arange(0, len(cam.times), 6)
    poses = []
    for i in indices:
        X = cam.poses[i] @ RigidTransform(R_CCturned, np.zeros(3))
        q = X.rotation().ToQuaternion()
        poses.append([*X.translation(), q.w(), q.x(), q.y(), q.z()])

    def turned(bgr, n):
        return cv2.warpPerspective(bgr, H, (w, h), flags=cv2.INTER_LINEAR)

    def distorted(bgr, n):
        return cv2.remap(turned(bgr, n), lens[..., 0], lens[..., 1], cv2.INTER_LINEAR)

    reference = cut(source, tmp_path / "ref", indices, turned, pose_rows=poses)
    lens_json = {"distortion": {"model": "opencv", "coefficients": WIDE_LENS}}
    folder = cut(source, tmp_path / "rec", indices, distorted, lens_json, poses)
    # What the lifter is given: BlazePose on the distorted pixels, then FrameIntrinsics' mapping,
    # against BlazePose on the undistorted ones (the subject's centre ~220 px off-axis, where
    # this lens moves it by ~27 px and shrinks it by 13 %).
    detector = BlazePoseFrameDetector("crop", (304, 171))
    rec, ref = LoadRecording(folder), LoadRecording(reference)
    seen, truth, boxes = [], [], [None, None]
    for n in range(40):
        for k, (r, out) in enumerate(((rec, seen), (ref, truth))):
            d = detector.detect(r.image(n), boxes[k])
            boxes[k] = landmark_box(d.landmarks)
            out.append(blazepose_to_joints(d.landmarks, d.visibility)[0])
    seen, truth = np.array(seen), np.array(truth)
    corrected = np.array([to_reference_camera(uv, rec.K, rec) for uv in seen])
    error, uncorrected = np.linalg.norm(corrected - truth, axis=-1), np.linalg.norm(seen - truth, axis=-1)
    before, after = np.median(uncorrected), np.median(error)
    print(f"distorted: joints {after:.2f} px median after the lens model, {before:.1f} before")
    assert np.median(uncorrected) > 15.0  # the lens matters here
    assert np.median(error) < 2.5 and np.percentile(error, 90) < 5.0
    # And the whole run localizes. Its fix is not compared with the reference's: BlazePose moves
    # joints ~1.4 px on any re-sampled image (0.46 px for a mere 0.3 px shift, no lens) and the
    # lifter turns that into 13-35 cm (issue 11).
    summary, _ = localize(folder, tmp_path / "out")
    print("distorted run:", json.dumps(summary))
    assert summary["localized_fraction"] > 0.2 and summary["position_error_m"]["median"] < 0.9


def test_a_zoom_with_per_frame_intrinsics_gives_the_fixed_lens_fix(source, clean, tmp_path):
    cam = source["rec"]
    K = cam.K
    indices = np.arange(0, len(cam.times), 6)
    zoom = np.where((np.arange(len(indices)) // 10) % 2 == 1, 1.3, 1.0)  # 1.3x on alternate second

    def zoomed(bgr, n):
        z = zoom[n]
        M = np.array([[z, 0, (1 - z) * K[0, 2]], [0, z, (1 - z) * K[1, 2]]])
        return cv2.warpAffine(bgr, M, (bgr.shape[1], bgr.shape[0]), flags=cv2.INTER_LINEAR)

    intrinsics = np.column_stack(
        [zoom * K[0, 0], zoom * K[1, 1], np.full_like(zoom, K[0, 2]), np.full_like(zoom, K[1, 2])]
    )
    result = localize(cut(source, tmp_path / "rec", indices, zoomed, intrinsics=intrinsics), tmp_path / "out")
    print("zoom:", same_fix(clean, result, 0.05), json.dumps(result[0]))


def test_a_navigation_time_offset_is_compensated(source, clean, tmp_path):
    # Each row's pose is the camera's 0.1 s after the frame's capture (6 frames of 60 fps later):
    # declared as time_offset_s, the frames get their own capture-time poses back.
    cam = source["rec"]
    indices = np.arange(0, len(cam.times) - 6, 6)
    late = source["rows"][indices + 6, 2:9]
    result = localize(
        cut(source, tmp_path / "rec", indices, camera={"time_offset_s": 0.1}, pose_rows=late),
        tmp_path / "out",
    )
    print("time offset:", same_fix(clean, result, 0.05), json.dumps(result[0]))


def _project(K, D, points_C, model):
    rvec = tvec = np.zeros(3)
    if model == "fisheye":
        uv, _ = cv2.fisheye.projectPoints(points_C.reshape(-1, 1, 3), rvec, tvec, K, D)
    else:
        uv, _ = cv2.projectPoints(points_C, rvec, tvec, K, D)
    return uv.reshape(-1, 2)


@pytest.mark.parametrize(
    "model, coefficients",
    [("opencv", DISTORTION), ("opencv", [-0.1, 0.02, 0.0, 0.0]), ("fisheye", [0.05, -0.01, 0.002, -0.0003])],
)
def test_joints_are_moved_to_the_ideal_reference_camera(tmp_path, model, coefficients):
    # Forward model (OpenCV's projectPoints with the frame's zoomed intrinsics and the lens) vs
    # the ideal pinhole of camera.json: to_reference_camera must take the first to the second.
    K = np.array([[500.0, 0, 320], [0, 500, 180], [0, 0, 1]])
    K_frame = np.array([[650.0, 0, 318], [0, 650, 183], [0, 0, 1]])
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-1.2, 1.2, 14), rng.uniform(-0.6, 0.6, 14), rng.uniform(3, 8, 14)])
    D = np.array(coefficients, float)
    seen = _project(K_frame, D, points, model)
    ideal = _project(K, np.zeros(5), points, "opencv")  # the ideal pinhole (a fisheye with D = 0 is not one)
    seen[3] = np.nan  # a missing joint stays missing
    camera = {"width": 640, "height": 360, "fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 180.0}
    camera["distortion"] = {"model": model, "coefficients": list(D)}
    folder = tmp_path / "rec"
    folder.mkdir()
    (folder / "camera.json").write_text(json.dumps(camera))
    (folder / "poses.csv").write_text("frame,t,x,y,z,qw,qx,qy,qz\n0,0,0,0,2,1,0,0,0\n1,0.1,0,0,2,1,0,0,0\n")
    rec = LoadRecording(folder)
    mapped = to_reference_camera(seen, K_frame, rec)
    assert np.all(np.isnan(mapped[3]))
    ok = np.arange(14) != 3
    np.testing.assert_allclose(mapped[ok], ideal[ok], atol=0.05)


@pytest.mark.parametrize(
    "camera, message",
    [
        (
            {"distortion": {"model": "brown", "coefficients": [0.1]}},
            'distortion must be {"model": "opencv" or "fisheye"',
        ),
        (
            {"distortion": {"model": "opencv", "coefficients": [0.1, 0.2]}},
            r"opencv distortion needs k1, k2, p1, p2\[, k3\]",
        ),
        (
            {"distortion": {"model": "fisheye", "coefficients": [0.1, 0.2, 0.3, "x"]}},
            "coefficients must be numbers",
        ),
        ({"time_offset_s": "0.1"}, "time_offset_s must be a finite number of seconds, got '0.1'"),
    ],
)
def test_a_broken_v2_camera_is_named(tmp_path, camera, message):
    folder = tmp_path / "rec"
    folder.mkdir()
    good = {"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5}
    (folder / "camera.json").write_text(json.dumps({**good, **camera}))
    (folder / "poses.csv").write_text("frame,t,x,y,z,qw,qx,qy,qz\n0,0,0,0,2,1,0,0,0\n1,0.1,0,0,2,1,0,0,0\n")
    with pytest.raises(RecordingError, match=message):
        LoadRecording(folder)


@pytest.mark.parametrize(
    "rows, message",
    [
        # x, y, z, w order: the norm is 1 either way, so check the message for a wrong-order unit one
        (
            ["0,0,0,0,2,0,0,0,1.2", "1,0.1,0,0,2,1,0,0,0"],
            r"row 1: quaternion \(qw, qx, qy, qz\) = .* has norm 1.2000, not 1",
        ),
        (
            ["0,0,0,0,2,1,0,0,0,50,50,31.5,23.5", "1,0.1,0,0,2,1,0,0,0,-5,50,31.5,23.5"],
            "row 2: fx, fy must be positive",
        ),
    ],
)
def test_bad_poses_name_the_row(tmp_path, rows, message):
    folder = tmp_path / "rec"
    folder.mkdir()
    (folder / "camera.json").write_text(
        json.dumps({"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5})
    )
    header = "frame,t,x,y,z,qw,qx,qy,qz" + (",fx,fy,cx,cy" if len(rows[0].split(",")) == 13 else "")
    (folder / "poses.csv").write_text(header + "\n" + "\n".join(rows) + "\n")
    with pytest.raises(RecordingError, match=message):
        LoadRecording(folder)


def test_a_frame_joins_the_scale_window_by_time_or_by_camera_baseline():
    from ttl_drake.localization.camera_pose_history import PoseHistory
    from ttl_drake.localization.localizer import Observation, ScaleEstimator
    from ttl_drake.perception.messages import Skeleton3d

    # Camera moving 0.04 m per 1/60 s frame along y; the window's last frame at t = 0.
    t = np.arange(0, 0.2, 1 / 60)
    rows = np.column_stack(
        [t, np.tile(np.eye(3).ravel(), (len(t), 1)), np.zeros_like(t), 0.04 * 60 * t, t * 0]
    )
    history = PoseHistory(rows)
    window = (Observation(0.0, np.eye(3), np.zeros(3), np.zeros(3), 1.0),)
    K = np.diag([500.0, 500.0, 1.0])
    by_time = ScaleEstimator(K, 1 / 60)  # the live loop's rule: 0.129 s apart
    by_baseline = ScaleEstimator(K, 1 / 60, min_step=0.06)
    for k, (time_rule, baseline_rule) in {
        1: (True, True),
        2: (True, False),
        7: (True, False),
        8: (False, False),
    }.items():
        pose = Skeleton3d(time=float(t[k]))
        assert by_time._too_soon(pose, window, history) is time_rule, k  # 8 frames = 0.133 s >= 0.129 s
        assert by_baseline._too_soon(pose, window, history) is baseline_rule, k  # 2 frames = 0.08 m >= 0.06 m
    # No navigation pose at that time: the baseline is unknown, so only the time rule can admit it.
    assert by_baseline._too_soon(Skeleton3d(time=0.5), window, PoseHistory(rows[:3])) is False
    assert by_baseline._too_soon(Skeleton3d(time=0.1), window, PoseHistory(rows[:3])) is True


def test_a_frame_without_a_pose_does_not_take_its_neighbours_poses_with_it():
    from ttl_drake.localization.camera_pose_history import PoseHistory

    row = lambda t, y: [t, *np.eye(3).ravel(), 0.0, y, 2.0]  # noqa: E731
    history = PoseHistory(np.array([row(0.0, 0.0), [0.1, *np.full(12, np.nan)], row(0.2, 0.4)]))
    assert history.at(0.0).translation()[1] == 0.0 and history.at(0.2).translation()[1] == 0.4
    assert history.at(0.1) is None and history.at(0.05) is None
