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

ArduPilot's DataFlash logs (.bin) are not read yet (their position, attitude and mount messages
differ: XKF1 / ATT / MNT).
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
from ttl_drake.localization.offline import RecordingError, SaveRecording, _read_camera
from ttl_drake.world.gimbal import camera_pose

TRACK_TYPES = ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "GIMBAL_DEVICE_ATTITUDE_STATUS")


@dataclass
class TelemetryTrack:
    """The log's samples on the autopilot's boot clock [s], in the order received."""

    position_t: np.ndarray  # (N,)
    position_ned: np.ndarray  # (N, 3)
    velocity_ned: np.ndarray  # (N, 3)
    attitude_t: np.ndarray  # (M,)
    attitude_q: np.ndarray  # (M, 4) w, x, y, z (NED to FRD body)
    body_rates: np.ndarray  # (M, 3) FRD
    gimbal_t: np.ndarray  # (G,)
    gimbal_q: np.ndarray  # (G, 4)
    gimbal_flags: np.ndarray  # (G,)


def read_tlog(path: str | Path) -> TelemetryTrack:
    """Reads the pose messages of a .tlog; a ``RecordingError`` names the file and what is missing."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"telemetry log not found: {path}")
    try:
        log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    except Exception as e:  # pymavlink raises whatever its reader hits
        raise RecordingError(f"{path}: not a MAVLink telemetry log ({type(e).__name__}: {e})") from e
    rows: dict[str, list] = {name: [] for name in TRACK_TYPES}
    while True:
        msg = log.recv_match(type=list(TRACK_TYPES))
        if msg is None:
            break
        kind = msg.get_type()
        if kind == "LOCAL_POSITION_NED":
            rows[kind].append([msg.time_boot_ms / 1e3, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz])
        elif kind == "ATTITUDE_QUATERNION":
            rows[kind].append(
                [
                    msg.time_boot_ms / 1e3,
                    msg.q1,
                    msg.q2,
                    msg.q3,
                    msg.q4,
                    msg.rollspeed,
                    msg.pitchspeed,
                    msg.yawspeed,
                ]
            )
        else:
            rows[kind].append([msg.time_boot_ms / 1e3, *msg.q, msg.flags])
    log.close()
    missing = [name for name in TRACK_TYPES if len(rows[name]) < 2]
    if missing:
        raise RecordingError(
            f"{path}: needs at least two of each of {', '.join(TRACK_TYPES)}; too few: {', '.join(missing)}"
        )
    pos, att, gim = (_in_time_order(np.array(rows[name], float)) for name in TRACK_TYPES)
    return TelemetryTrack(
        pos[:, 0],
        pos[:, 1:4],
        pos[:, 4:7],
        att[:, 0],
        att[:, 1:5],
        att[:, 5:8],
        gim[:, 0],
        gim[:, 1:5],
        gim[:, 5],
    )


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
    # The gimbal's angles at its own samples (a vehicle-frame yaw needs the heading then), then
    # linear in time with the yaw unwrapped.
    heading = [
        frames.rpy_world_from_ned_quaternion(_nearest(track.attitude_t, track.attitude_q, t))[2]
        for t in track.gimbal_t
    ]
    angles = np.array(
        [
            frames.gimbal_angles_from_device_quaternion(q, int(f), frames.yaw_world_to_ned(h))
            for q, f, h in zip(track.gimbal_q, track.gimbal_flags, heading, strict=True)
        ]
    )
    angles[:, 0] = np.unwrap(angles[:, 0])
    start = max(track.position_t[0], track.attitude_t[0], track.gimbal_t[0])
    end = min(track.position_t[-1], track.attitude_t[-1], track.gimbal_t[-1])
    poses = []
    for t, X_body in zip(times, body, strict=True):
        if X_body is None or not start - 1e-9 <= t <= end + 1e-9:
            poses.append(None)
            continue
        p = [np.interp(t, track.position_t, track.position_ned[:, k]) for k in range(3)]
        v = [np.interp(t, track.position_t, track.velocity_ned[:, k]) for k in range(3)]
        q = frames.quaternion_from_rotation(X_body.rotation().matrix())
        w = [np.interp(t, track.attitude_t, track.body_rates[:, k]) for k in range(3)]
        state = frames.vehicle_state_from_ned(p, v, q, w)
        gimbal = [
            frames.wrap_angle(np.interp(t, track.gimbal_t, angles[:, 0])),
            np.interp(t, track.gimbal_t, angles[:, 1]),
        ]
        poses.append(camera_pose(state, np.array(gimbal), mount_offset))
    return poses


def _nearest(t_samples: np.ndarray, values: np.ndarray, t: float) -> np.ndarray:
    return values[int(np.argmin(np.abs(t_samples - t)))]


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
    cam = _read_camera(camera)  # checked before anything is written
    track = read_tlog(log)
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
    folder.mkdir(parents=True, exist_ok=True)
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
    (folder / "camera.json").write_text(camera.read_text())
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
