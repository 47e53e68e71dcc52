"""Recording a run: the camera video with overlays, and per-frame render timing."""

from __future__ import annotations

import math
import time
from pathlib import Path

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageRgba8U

from ttl_drake import skeleton as sk
from ttl_drake.camera import project_points
from ttl_drake.perception.messages import Skeleton2d

# OpenCV's wheels have no H.264 encoder: MPEG-4 part 2 ("mp4v") plays in desktop players, VP9
# ("vp09") in browsers too.
VIDEO_CODECS = ("mp4v", "vp09")

_GROUND_TRUTH_BGR = (60, 220, 60)
_DETECTION_BGR = (0, 140, 255)


def to_image_size(uv: np.ndarray, scale: float) -> np.ndarray:
    """Pixels (pixel-centre convention) of an image ``scale`` times the size of uv's image."""
    return (np.asarray(uv, float) + 0.5) * scale - 0.5


def draw_skeleton(bgr: np.ndarray, uv: np.ndarray, colour, thickness: int = 2) -> None:
    """Draws the 14-joint skeleton's bones and joints (pixels (14, 2), NaN = not drawn)."""
    for i, j in sk.BONE_INDICES + (
        (sk.JOINT_INDEX["right_shoulder"], sk.JOINT_INDEX["right_hip"]),
        (sk.JOINT_INDEX["left_shoulder"], sk.JOINT_INDEX["left_hip"]),
    ):
        if np.all(np.isfinite(uv[[i, j]])):
            cv2.line(
                bgr, tuple(np.round(uv[i]).astype(int)), tuple(np.round(uv[j]).astype(int)), colour, thickness
            )
    for p in uv:
        if np.all(np.isfinite(p)):
            cv2.circle(bgr, tuple(np.round(p).astype(int)), thickness + 1, colour, -1)


class VideoFile:
    """An MP4 file written frame by frame with the first codec this OpenCV build can encode."""

    def __init__(self, filename: Path, fps: float, size: tuple[int, int], codec: str = "mp4v"):
        self.filename = Path(filename)
        self._writer = None
        # The requested codec first, then the others as fallbacks.
        for candidate in (codec, *(c for c in VIDEO_CODECS if c != codec)):
            writer = cv2.VideoWriter(str(self.filename), cv2.VideoWriter_fourcc(*candidate), fps, size)
            if writer.isOpened():
                self._writer, self.codec = writer, candidate
                break
        if self._writer is None:
            raise RuntimeError(f"OpenCV cannot encode MP4 here (tried {VIDEO_CODECS})")
        self.frames = 0

    def write(self, bgr: np.ndarray) -> None:
        self._writer.write(bgr)
        self.frames += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None


class CameraVideoWriter(LeafSystem):
    """Samples the camera at its frame rate, times the render, and writes the video.

    .. pydrake_system::

        name: CameraVideoWriter
        input_ports:
        - color_image
        - X_WC
        - joints_W
        - joints_2d (optional)
        - localization (optional)

    Draws the ground-truth skeleton (projected with the camera intrinsics ``K``, thin green) when
    ``overlay_ground_truth``, the detected skeleton (orange; joints filled from a previous frame
    hollow) when ``joints_2d`` is connected, and the localization status when ``localization``
    is connected.

    ``size`` is the camera's (K's) resolution, ``video_size`` the video's (default: the same):
    the input image may come at either (the simulation renders the video at its own size, a
    real camera delivers full frames, resized here); the overlays are scaled to it. The clean
    recording (``recording_folder``) keeps the input frames as they are: give it camera frames.
    """

    def __init__(
        self,
        filename: Path | None,
        fps: float,
        K: np.ndarray,
        size,
        overlay_ground_truth: bool = True,
        codec="mp4v",
        recording_folder: Path | None = None,
        video_size: tuple[int, int] | None = None,
    ):
        super().__init__()
        self._color = self.DeclareAbstractInputPort("color_image", AbstractValue.Make(ImageRgba8U()))
        self._X_WC = self.DeclareAbstractInputPort("X_WC", AbstractValue.Make(RigidTransform()))
        self._joints = self.DeclareVectorInputPort("joints_W", 3 * sk.NUM_JOINTS)
        self._joints_2d = self.DeclareAbstractInputPort("joints_2d", AbstractValue.Make(Skeleton2d()))
        self._localization = self.DeclareVectorInputPort("localization", 6)
        self._K = np.asarray(K, float)
        self._overlay_gt = overlay_ground_truth
        self.fps = float(fps)
        self._video_size = tuple(int(v) for v in (video_size if video_size is not None else size))
        self._scale = self._video_size[0] / size[0]
        self._file = VideoFile(filename, fps, self._video_size, codec) if filename is not None else None
        self.render_seconds: list[float] = []
        self.frame_times: list[float] = []
        # Pixel position of each ground-truth joint per frame (for the in-frame statistics).
        self.ground_truth_pixels: list[np.ndarray] = []
        # A recording for `ttl-drake localize`: clean frames, camera poses, ground truth.
        self._recording = recording_folder
        self._clean = None
        if recording_folder is not None:
            Path(recording_folder).mkdir(parents=True, exist_ok=True)
            self._clean = VideoFile(Path(recording_folder) / "video.mp4", fps, size, "mp4v")
        self._size = size
        self.camera_poses: list[RigidTransform] = []
        self.ground_truth: list[np.ndarray] = []
        self._frames_written = 0
        self._recorded: list[tuple[int, float]] = []  # (frame number, time) of each recorded pose
        # On hardware the poses are live telemetry, read on the wall clock: the recording's
        # times are then time.monotonic() - wall_clock_origin (a diagram that falls behind real
        # time would otherwise stamp them late). None: the diagram's time (simulation).
        self.wall_clock_origin: float | None = None
        self.DeclarePeriodicPublishEvent(1.0 / fps, 0.0, self._on_frame)

    @property
    def video_size(self) -> tuple[int, int]:
        return self._video_size

    @property
    def codec(self) -> str | None:
        return self._file.codec if self._file else None

    def _on_frame(self, context):
        start = time.perf_counter()
        image = self._color.Eval(context)  # rendering happens here, on demand
        self.render_seconds.append(time.perf_counter() - start)
        self.frame_times.append(context.get_time())
        joints_W = np.reshape(self._joints.Eval(context), (-1, 3))
        X_WC = self._X_WC.Eval(context)
        uv, _ = project_points(self._K, X_WC, joints_W)
        self.ground_truth_pixels.append(uv)
        bgr = cv2.cvtColor(image.data, cv2.COLOR_RGBA2BGR)
        if self._clean is not None:
            self._clean.write(bgr)
            # A frame without a finite camera pose (no telemetry yet, on hardware) stays in the
            # video but gets no row: nothing can be localized from it.
            if np.all(np.isfinite(X_WC.GetAsMatrix4())):
                origin = self.wall_clock_origin
                t = context.get_time() if origin is None else time.monotonic() - origin
                self._recorded.append((self._frames_written, t))
                self.camera_poses.append(RigidTransform(X_WC))
                # The pelvis (what the localizer estimates), then the joint centroid.
                self.ground_truth.append(
                    np.concatenate([[context.get_time()], sk.mid_hip(joints_W), joints_W.mean(axis=0)])
                )
            self._frames_written += 1
        if self._file is None:
            return
        if (bgr.shape[1], bgr.shape[0]) != self._video_size:
            bgr = cv2.resize(bgr, self._video_size, interpolation=cv2.INTER_AREA)
        if self._overlay_gt:
            draw_skeleton(bgr, to_image_size(uv, self._scale), _GROUND_TRUTH_BGR, thickness=1)
        lines = [f"t = {context.get_time():5.2f} s"]
        if self._joints_2d.HasValue(context):
            detection = self._joints_2d.Eval(context)
            if detection.person_found:
                draw_detection(bgr, detection, self._scale)
                lines.append(f"detection from t = {detection.time:.2f} s")
            else:
                lines.append("no person detected")
        if self._localization.HasValue(context):
            loc = self._localization.Eval(context)
            status = ("initializing", "localized", "lost")[int(loc[4])] if np.isfinite(loc[4]) else "?"
            text = f"subject: {status}"
            if status != "initializing" and np.isfinite(loc[3]):
                error = np.linalg.norm(loc[0:3] - sk.mid_hip(joints_W))  # the pelvis, as estimated
                text += f", height {loc[3]:.2f} m, position error {error:.2f} m"
            lines.append(text)
        # Sized for a 1280 px frame, shrunk less than the frame (still legible at 640 px).
        size = math.sqrt(bgr.shape[1] / 1280.0)
        for i, line in enumerate(lines):
            position = (int(10 * size), int((24 + 22 * i) * size))
            cv2.putText(
                bgr, line, position, cv2.FONT_HERSHEY_SIMPLEX, 0.55 * size, (255, 255, 255), 1 + (size > 0.8)
            )
        self._file.write(bgr)

    def close(self, subject_height: float = float("nan")) -> None:
        if self._file is not None:
            self._file.close()
        if self._clean is not None:
            from ttl_drake.localization.offline import SaveRecording

            self._clean.close()
            self._clean = None
            if len(self._recorded) < 2:
                return  # nothing to localize (no telemetry): the video alone stays
            numbers, times = np.array(self._recorded).T
            g = np.array(self.ground_truth)
            gt = np.column_stack([g[:, :4], np.full(len(g), subject_height), g[:, 4:7]])
            SaveRecording(self._recording, self._K, self._size, times, self.camera_poses, None, gt, numbers)


def draw_detection(bgr: np.ndarray, detection: Skeleton2d, scale: float = 1.0) -> None:
    """The detected skeleton in orange; joints filled from an earlier frame drawn hollow.

    ``scale``: the image's size over the size the detection's pixels are in."""
    uv = to_image_size(detection.uv, scale)
    draw_skeleton(bgr, uv, _DETECTION_BGR, thickness=2)
    for p, seen in zip(uv, detection.observed, strict=True):
        if np.all(np.isfinite(p)) and not seen:
            cv2.circle(bgr, tuple(np.round(p).astype(int)), 6, (255, 255, 255), 1)


class AbstractLogger(LeafSystem):
    """Records an abstract input (e.g. Skeleton2d) at a fixed rate: ``samples`` is [(t, value)]."""

    def __init__(self, model_value: AbstractValue, period: float, offset: float = 0.0):
        super().__init__()
        self._input = self.DeclareAbstractInputPort("value", model_value)
        self.samples: list[tuple[float, object]] = []
        self.DeclarePeriodicPublishEvent(period, offset, self._record)

    def _record(self, context):
        self.samples.append((context.get_time(), self._input.Eval(context)))
