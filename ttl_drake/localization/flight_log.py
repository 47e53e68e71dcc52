"""Camera poses from a flight's telemetry log: ``ttl-drake localize --log FLIGHT.tlog --video V``.

A MAVLink telemetry log (``.tlog``: what a ground station, or ``ttl-drake fly``, received) holds
the autopilot's LOCAL_POSITION_NED, ATTITUDE_QUATERNION and the gimbal's
GIMBAL_DEVICE_ATTITUDE_STATUS, each stamped with the autopilot's ``time_boot_ms``. The camera
pose at any boot time is the vehicle's (position linear, attitude slerp between the two nearest
messages) composed with the gimbal's angles (the same conversions as the live ``MavlinkVehicle``,
``hardware.frames``) and the mount offset (``world.gimbal.camera_pose``).

The video's frame n was captured at boot time ``time_offset + n / fps``: ``time_offset`` is the
autopilot's boot time [s] at the video's first frame (``ttl-drake fly`` writes it in its
summary as ``autopilot_boot_s_at_start``; for another camera, from a clapperboard moment seen in
both, e.g. the take-off). ``RecordingFromLog`` writes the recording folder of
``localization/offline.py`` from it, so the same localizer runs.

An ArduPilot DataFlash log (``.bin``, the autopilot's own record on its SD card) works the same
way from EKF3's XKF1 and the mount's MNT messages, on the same boot clock.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from ttl_drake.hardware import frames
from ttl_drake.localization.camera_pose_history import interpolate_poses
from ttl_drake.localization.offline import RecordingError, SaveRecording, read_camera
from ttl_drake.world.gimbal import camera_pose

TRACK_TYPES = ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "GIMBAL_DEVICE_ATTITUDE_STATUS")


@dataclass
class TelemetryTrack:
    """A log's pose samples on the autopilot's boot clock [s], in time order."""

    position_t: np.ndarray  # (N,)
    position_ned: np.ndarray  # (N, 3)
    velocity_ned: np.ndarray  # (N, 3)
    attitude_t: np.ndarray  # (M,)
    attitude_q: np.ndarray  # (M, 4) w, x, y, z (NED to FRD body)
    gimbal_t: np.ndarray  # (G,)
    gimbal_angles: np.ndarray  # (G, 2) our [yaw (W), pitch (up)] [rad]


def read_flight_log(path: str | Path) -> TelemetryTrack:
    """A telemetry log (.tlog) or an ArduPilot DataFlash log (.bin), by its suffix."""
    path = Path(path)
    if path.suffix.lower() == ".bin":
        return read_dataflash(path)
    return read_tlog(path)


def _open_log(path: Path):
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    from ttl_drake.hardware.mavlink_protocol import DIALECT  # the link's: reading a log keeps it

    if not path.is_file():
        raise RecordingError(f"flight log not found: {path}")
    try:
        return mavutil.mavlink_connection(str(path), dialect=DIALECT)
    except Exception as e:  # pymavlink raises whatever its reader hits
        raise RecordingError(f"{path}: not a MAVLink or DataFlash log ({type(e).__name__}: {e})") from e


def _tlog_row(msg) -> list | None:
    t = msg.time_boot_ms / 1e3
    kind = msg.get_type()
    if kind == "LOCAL_POSITION_NED":
        return [t, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz]
    if kind == "ATTITUDE_QUATERNION":
        return [t, msg.q1, msg.q2, msg.q3, msg.q4]
    return [t, *msg.q, msg.flags]


def read_tlog(path: str | Path) -> TelemetryTrack:
    """LOCAL_POSITION_NED, ATTITUDE_QUATERNION and GIMBAL_DEVICE_ATTITUDE_STATUS of a .tlog; a
    ``RecordingError`` names the file and what is missing."""
    pos, att, gim = _read_rows(Path(path), TRACK_TYPES, _tlog_row)
    # A vehicle-frame gimbal yaw needs the heading at the gimbal's sample (the nearest attitude).
    nearest = np.clip(np.searchsorted(att[:, 0], gim[:, 0]), 1, len(att) - 1)
    nearest -= (gim[:, 0] - att[nearest - 1, 0]) < (att[nearest, 0] - gim[:, 0])
    angles = np.array(
        [
            frames.gimbal_angles_from_device_quaternion(
                row[1:5], int(row[5]), frames.yaw_world_to_ned(frames.rpy_world_from_ned_quaternion(q)[2])
            )
            for row, q in zip(gim, att[nearest, 1:5], strict=True)
        ]
    )
    return TelemetryTrack(pos[:, 0], pos[:, 1:4], pos[:, 4:7], att[:, 0], att[:, 1:5], gim[:, 0], angles)


DATAFLASH_TYPES = ("XKF1", "MNT")


def _dataflash_row(msg) -> list | None:
    t = msg.TimeUS / 1e6
    if msg.get_type() == "XKF1":
        if int(msg.C) != 0:
            return None  # EKF3's other cores
        q = frames.ned_quaternion_from_euler(*np.radians([msg.Roll, msg.Pitch, msg.Yaw]))
        return [t, msg.PN, msg.PE, msg.PD, msg.VN, msg.VE, msg.VD, *q]
    if int(msg.I) != 0:
        return None  # another mount
    return [t, frames.yaw_ned_to_world(np.radians(msg.YawE)), np.radians(msg.Pitch)]


def read_dataflash(path: str | Path) -> TelemetryTrack:
    """An ArduPilot DataFlash log: EKF3 core 0's XKF1 (PN, PE, PD from the EKF origin, as
    LOCAL_POSITION_NED; VN, VE, VD; Roll, Pitch, Yaw in degrees) and mount 0's MNT (actual Pitch,
    up positive, and YawE, the earth-frame yaw, in degrees), on TimeUS (the boot clock)."""
    ekf, mount = _read_rows(Path(path), DATAFLASH_TYPES, _dataflash_row)
    return TelemetryTrack(
        ekf[:, 0], ekf[:, 1:4], ekf[:, 4:7], ekf[:, 0], ekf[:, 7:11], mount[:, 0], mount[:, 1:3]
    )


def _read_rows(path: Path, types: tuple[str, ...], row_of) -> list[np.ndarray]:
    """One array per message type, rows ``row_of(msg)`` (None: skipped) in time order; a
    ``RecordingError`` if any type has fewer than two."""
    log = _open_log(path)
    rows: dict[str, list] = {name: [] for name in types}
    while (msg := log.recv_match(type=list(types))) is not None:
        row = row_of(msg)
        if row is not None:
            rows[msg.get_type()].append(row)
    log.close()
    missing = [name for name, r in rows.items() if len(r) < 2]
    if missing:
        raise RecordingError(
            f"{path}: needs at least two of each of {', '.join(types)}; too few: {', '.join(missing)}"
        )
    return [_in_time_order(np.array(rows[name], float)) for name in types]


def _in_time_order(rows: np.ndarray) -> np.ndarray:
    """Sorted by time, one sample per time (a message received twice, or a reboot's restart of
    the clock, would otherwise break the interpolation)."""
    rows = rows[np.argsort(rows[:, 0], kind="stable")]
    keep = np.concatenate([[True], np.diff(rows[:, 0]) > 0])
    return rows[keep]


def camera_poses_at(track: TelemetryTrack, times: np.ndarray, mount_offset) -> list[RigidTransform | None]:
    """X_WC at each boot time [s], None outside the span of all three streams."""
    times = np.asarray(times, float)
    body = interpolate_poses(
        track.attitude_t,
        np.zeros((len(track.attitude_t), 3)),
        [RotationMatrix(frames.rotation_from_quaternion(q)) for q in track.attitude_q],
        times,
    )

    # Each stream linear in time at once (the gimbal's yaw unwrapped: the short way round).
    def at(t_samples, values):
        return np.column_stack([np.interp(times, t_samples, v) for v in np.asarray(values).T])

    p_ned, v_ned = at(track.position_t, track.position_ned), at(track.position_t, track.velocity_ned)
    gimbal = at(
        track.gimbal_t, np.column_stack([np.unwrap(track.gimbal_angles[:, 0]), track.gimbal_angles[:, 1]])
    )
    start = max(track.position_t[0], track.attitude_t[0], track.gimbal_t[0])
    end = min(track.position_t[-1], track.attitude_t[-1], track.gimbal_t[-1])
    poses = []
    for i, (t, X_body) in enumerate(zip(times, body, strict=True)):
        if X_body is None or not start - 1e-9 <= t <= end + 1e-9:
            poses.append(None)
            continue
        q = frames.quaternion_from_rotation(X_body.rotation().matrix())
        state = frames.vehicle_state_from_ned(
            p_ned[i], v_ned[i], q, np.zeros(3)
        )  # rates do not move the camera
        angles = np.array([frames.wrap_angle(gimbal[i, 0]), gimbal[i, 1]])
        poses.append(camera_pose(state, angles, mount_offset))
    return poses


OPENCV_SUFFIXES = (".yaml", ".yml", ".xml")


def camera_from_opencv_file(path: str | Path) -> dict:
    """camera.json's content from an OpenCV calibration file (what ``cv2.FileStorage`` writes,
    e.g. OpenCV's calibration sample): ``image_width``, ``image_height``, ``camera_matrix`` and
    ``distortion_coefficients`` (4 or 5: OpenCV's model; ``fisheye: 1`` or 4 coefficients under
    ``D`` for the fisheye model)."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path} is missing")
    try:
        store = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as e:
        raise RecordingError(f"{path}: not an OpenCV calibration file ({e})") from e

    def first(*names):
        for name in names:
            node = store.getNode(name)
            if not node.empty():
                return node
        return None

    K_node = first("camera_matrix", "cameraMatrix", "K")
    D_node = first("distortion_coefficients", "dist_coeffs", "distCoeffs", "D")
    width, height = first("image_width", "width"), first("image_height", "height")
    missing = [
        name
        for name, node in (("camera_matrix", K_node), ("image_width", width), ("image_height", height))
        if node is None
    ]
    if missing:
        raise RecordingError(f"{path}: an OpenCV calibration file needs {', '.join(missing)}")
    K = K_node.mat()
    if K is None or K.shape != (3, 3):
        raise RecordingError(f"{path}: camera_matrix must be 3 x 3, got {None if K is None else K.shape}")
    camera = {
        "width": int(width.real()),
        "height": int(height.real()),
        "fx": float(K[0, 0]),
        "fy": float(K[1, 1]),
        "cx": float(K[0, 2]),
        "cy": float(K[1, 2]),
    }
    if D_node is not None and D_node.mat() is not None:
        D = [float(x) for x in D_node.mat().ravel()]
        fisheye = first("fisheye")
        is_fisheye = (fisheye is not None and fisheye.real() == 1) or (D_node.name() == "D" and len(D) == 4)
        if any(D):
            camera["distortion"] = {"model": "fisheye" if is_fisheye else "opencv", "coefficients": D}
    store.release()
    return camera


def RecordingFromLog(
    log: str | Path,
    video: str | Path,
    camera: str | Path,
    folder: str | Path,
    time_offset: float,
    mount_offset=(0.06, 0.0, -0.08),
    fps: float | None = None,
) -> dict:
    """Writes a recording folder (camera.json, poses.csv, video.mp4 linked to ``video``) from a
    telemetry log: frame n at boot time ``time_offset + n / fps`` (fps: the video's own unless
    given). Frames outside the log's span are left out. Returns what it did."""
    video, camera, folder = Path(video), Path(camera), Path(folder)
    if camera.suffix.lower() in OPENCV_SUFFIXES:
        camera_text = json.dumps(camera_from_opencv_file(camera), indent=2)
    elif camera.is_file():
        camera_text = camera.read_text()
    else:
        raise RecordingError(f"{camera} is missing")
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "camera.json").write_text(camera_text)
    cam = read_camera(folder / "camera.json")  # checked before anything else is written
    track = read_flight_log(log)
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise RecordingError(f"{video}: not a readable video")
    count, video_fps = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), float(cap.get(cv2.CAP_PROP_FPS))
    cap.release()
    fps = float(fps or video_fps)
    if not (count > 0 and fps > 0):
        raise RecordingError(f"{video}: {count} frames at {fps} fps; give --fps if the file does not say")
    times = time_offset + np.arange(count) / fps
    poses = camera_poses_at(track, times, np.asarray(mount_offset, float))
    inside = np.array([X is not None for X in poses])
    if inside.sum() < 2:
        raise RecordingError(
            f"{log}: covers boot time {track.position_t[0]:.2f}-{track.position_t[-1]:.2f} s, the video "
            f"{times[0]:.2f}-{times[-1]:.2f} s (time offset {time_offset} s): fewer than 2 frames overlap"
        )
    frames_used = np.nonzero(inside)[0]
    SaveRecording(
        folder,
        cam["K"],
        cam["size"],
        times[frames_used],
        [poses[i] for i in frames_used],
        frame_numbers=frames_used,
    )
    # camera.json as given (distortion, offsets), the video by a link (no copy of a long file).
    (folder / "camera.json").write_text(camera_text)
    link = folder / "video.mp4"
    if link.exists() or link.is_symlink():
        link.unlink()
    link.symlink_to(video.resolve())
    info = {
        "frames": count,
        "frames_with_pose": int(inside.sum()),
        "fps": fps,
        "video_boot_time_s": [float(times[0]), float(times[-1])],
        "log_boot_time_s": [float(track.position_t[0]), float(track.position_t[-1])],
    }
    (folder / "from_log.json").write_text(
        json.dumps({"log": str(log), "video": str(video), **info}, indent=2)
    )
    return info
