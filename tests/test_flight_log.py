"""Camera poses from a telemetry log (`ttl-drake localize --log`): `ttl-drake fly` against the
MAVLink emulator writes flight.tlog and a recording; the log's poses at the emulator's own
sample times must be the emulator's true camera poses, and the recording the live block wrote
must agree with the log on the boot clock the summary gives.

The emulator is our own stand-in (tests/mavlink_emulator.py); the truth pose is built from its
state with the same MAVLink decoding the live block uses (frames.py, checked against Drake in
test_frames_reference.py), so what this checks is the log itself: writing, reading, the clock
and the interpolation. A DataFlash (.bin) log is not read yet."""

import json
import threading

import numpy as np
import pytest
from test_hardware_diagram import _emulate_vehicle, _scenario, video  # noqa: F401  (fixture)

from ttl_drake import cli
from ttl_drake.errors import EXIT_NO_FIX
from ttl_drake.fly import fly
from ttl_drake.hardware import frames
from ttl_drake.hardware.mavlink_protocol import mavlink
from ttl_drake.localization.flight_log import camera_poses_at, read_tlog
from ttl_drake.localization.offline import LoadRecording, RecordingError
from ttl_drake.world.gimbal import camera_pose

MOUNT = np.array([0.06, 0.0, -0.08])  # the scenario's default gimbal mount


def _true_camera_pose(p, v, rpy, gimbal):
    state = frames.vehicle_state_from_ned(p, v, frames.ned_quaternion_from_euler(*rpy), np.zeros(3))
    q = frames.ned_quaternion_from_euler(0.0, gimbal[1], gimbal[0])  # what the emulator reports
    flags = mavlink.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME | mavlink.GIMBAL_DEVICE_FLAGS_YAW_LOCK
    angles = frames.gimbal_angles_from_device_quaternion(q, flags, rpy[2])
    return camera_pose(state, angles, MOUNT)


def _angle(R1, R2) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R1.matrix().T @ R2.matrix()) - 1) / 2, -1, 1))))


def test_a_flight_log_round_trips_to_the_emulators_camera_poses(video, tmp_path, monkeypatch):  # noqa: F811
    emulators = _emulate_vehicle(monkeypatch)
    truth, stop = [], threading.Event()

    def sample():
        while not stop.wait(0.05):
            if emulators:
                truth.append(emulators[0].truth())

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        summary = fly(_scenario(video, 6.0), tmp_path, wait=5.0, progress=False)
    finally:
        stop.set()
        sampler.join()
        for emu in emulators:
            emu.stop()
    assert summary["outcome"]["ok"], summary["outcome"]
    track = read_tlog(tmp_path / "flight.tlog")
    # Inside the log's span (a truth sample just before the first message has no pose).
    samples = [s for s in truth if track.position_t[0] + 0.1 < s[0] < track.position_t[-1] - 0.1]
    assert len(samples) > 60
    poses = camera_poses_at(track, [s[0] for s in samples], MOUNT)
    moved = np.linalg.norm(samples[-1][1] - samples[0][1])
    assert moved > 1.0  # the initialization manoeuvre: the test covers a moving camera
    position_error = [
        np.linalg.norm(X.translation() - _true_camera_pose(*s[1:]).translation())
        for X, s in zip(poses, samples, strict=True)
    ]
    angle_error = [
        _angle(X.rotation(), _true_camera_pose(*s[1:]).rotation())
        for X, s in zip(poses, samples, strict=True)
    ]
    cm = 100 * np.array(position_error)
    print(f"log vs truth: position {np.median(cm):.2f} cm median, {cm.max():.2f} max; attitude")
    print(f"  {np.median(angle_error):.2f} deg median, {max(angle_error):.2f} max; moved {moved:.2f} m")
    # Telemetry at 30 Hz, interpolated: a few cm at most at ~1 m/s (the emulator's state is
    # sampled between its messages). The gimbal reports at 10 Hz and slews with a 0.1 s time
    # constant when the aim takes over: between two reports the log cannot know the camera's
    # attitude (measured: 0.09 deg median, 0.4 deg p90, 9-14 deg at the worst slew).
    assert np.median(position_error) < 0.02 and max(position_error) < 0.06
    assert np.median(angle_error) < 0.5 and np.percentile(angle_error, 90) < 2.0

    # The recording the live block wrote: its poses are the log's at boot time t + offset.
    boot0 = summary["autopilot_boot_s_at_start"]
    rec = LoadRecording(tmp_path / "recording")
    from_log = camera_poses_at(track, rec.times + boot0, MOUNT)
    pairs = [(X, Y) for X, Y in zip(rec.poses, from_log, strict=True) if Y is not None]
    assert len(pairs) > 0.8 * len(rec.poses)
    error = [np.linalg.norm(X.translation() - Y.translation()) for X, Y in pairs]
    # The live pose is the newest telemetry (up to a 30 Hz period old), the log's interpolated.
    print(f"live recording vs log: {100 * np.median(error):.2f} cm median, {100 * max(error):.2f} max")
    assert np.median(error) < 0.05, np.median(error)

    # The command line builds the recording from the log and localizes it.
    out = tmp_path / "from_log"
    recorded = tmp_path / "recording"
    code = cli.main(
        ["localize", "--log", str(tmp_path / "flight.tlog"), "--video", str(recorded / "video.mp4"),
         "--camera", str(recorded / "camera.json"), "--time-offset", str(boot0 + rec.times[0]),
         "--out", str(out), "--quiet"]
    )  # fmt: skip
    # A few seconds of emulated flight need not localize (exit 5, no fix): what is checked here is
    # the recording built from the log.
    assert code in (0, EXIT_NO_FIX)
    info = json.loads((out / "recording" / "from_log.json").read_text())
    assert info["frames_with_pose"] > 0.8 * info["frames"]
    assert json.loads((out / "summary.json").read_text())["frames"] == info["frames_with_pose"]


def test_a_log_without_the_pose_messages_is_named(tmp_path):
    import os

    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    path = tmp_path / "only_heartbeats.tlog"
    log = mavutil.mavlogfile(str(path), write=True)
    encoder = mavlink.MAVLink(None, 1, 1)
    for _ in range(3):
        msg = encoder.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0
        )
        msg.pack(encoder)
        log.write(b"\x00" * 8 + msg.get_msgbuf())
    log.close()
    with pytest.raises(
        RecordingError,
        match="too few: LOCAL_POSITION_NED, ATTITUDE_QUATERNION, GIMBAL_DEVICE_ATTITUDE_STATUS",
    ):
        read_tlog(path)
    assert cli.main(["localize", "--log", str(path), "--video", "x.mp4", "--quiet"]) == 2


def test_an_opencv_calibration_file_becomes_camera_json(tmp_path):
    import cv2

    from ttl_drake.localization.flight_log import camera_from_opencv_file

    # As OpenCV's calibration sample writes it (cv2.FileStorage), values chosen by hand.
    K = np.array([[912.5, 0.0, 641.2], [0.0, 910.1, 362.7], [0.0, 0.0, 1.0]])
    D = np.array([[-0.31], [0.12], [0.0011], [-0.0004], [-0.02]])
    path = tmp_path / "calibration.yaml"
    store = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    store.write("image_width", 1280)
    store.write("image_height", 720)
    store.write("camera_matrix", K)
    store.write("distortion_coefficients", D)
    store.release()
    camera = camera_from_opencv_file(path)
    assert camera == {
        "width": 1280, "height": 720, "fx": 912.5, "fy": 910.1, "cx": 641.2, "cy": 362.7,
        "distortion": {"model": "opencv", "coefficients": [-0.31, 0.12, 0.0011, -0.0004, -0.02]},
    }  # fmt: skip
    broken = tmp_path / "broken.yaml"
    store = cv2.FileStorage(str(broken), cv2.FILE_STORAGE_WRITE)
    store.write("camera_matrix", K)
    store.release()
    with pytest.raises(RecordingError, match="needs image_width, image_height"):
        camera_from_opencv_file(broken)
