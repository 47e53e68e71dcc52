"""Recording a run: the camera video with overlays, and per-frame render timing."""

from __future__ import annotations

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

# OpenCV's wheels have no H.264 encoder: MPEG-4 part 2 ("mp4v") plays in desktop players, VP9
# ("vp09") in browsers too.
VIDEO_CODECS = ("mp4v", "vp09")

_GROUND_TRUTH_BGR = (60, 220, 60)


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

    Draws the ground-truth skeleton (projected with the camera intrinsics ``K``) when
    ``overlay_ground_truth``; later stages add their own overlays through ``overlays``.
    """

    def __init__(
        self,
        filename: Path | None,
        fps: float,
        K: np.ndarray,
        size,
        overlay_ground_truth: bool = True,
        codec="mp4v",
    ):
        super().__init__()
        self._color = self.DeclareAbstractInputPort("color_image", AbstractValue.Make(ImageRgba8U()))
        self._X_WC = self.DeclareAbstractInputPort("X_WC", AbstractValue.Make(RigidTransform()))
        self._joints = self.DeclareVectorInputPort("joints_W", 3 * sk.NUM_JOINTS)
        self._K = np.asarray(K, float)
        self._overlay_gt = overlay_ground_truth
        self._file = VideoFile(filename, fps, size, codec) if filename is not None else None
        self.render_seconds: list[float] = []
        self.frame_times: list[float] = []
        # Pixel position of each ground-truth joint per frame (for the in-frame statistics).
        self.ground_truth_pixels: list[np.ndarray] = []
        self.DeclarePeriodicPublishEvent(1.0 / fps, 0.0, self._on_frame)

    @property
    def codec(self) -> str | None:
        return self._file.codec if self._file else None

    def _on_frame(self, context):
        start = time.perf_counter()
        image = self._color.Eval(context)  # rendering happens here, on demand
        self.render_seconds.append(time.perf_counter() - start)
        self.frame_times.append(context.get_time())
        uv, _ = project_points(
            self._K, self._X_WC.Eval(context), np.reshape(self._joints.Eval(context), (-1, 3))
        )
        self.ground_truth_pixels.append(uv)
        if self._file is None:
            return
        bgr = cv2.cvtColor(image.data, cv2.COLOR_RGBA2BGR)
        if self._overlay_gt:
            draw_skeleton(bgr, uv, _GROUND_TRUTH_BGR)
        cv2.putText(
            bgr,
            f"t = {context.get_time():5.2f} s",
            (10, 24),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.6,
            (255, 255, 255),
            2,
        )
        self._file.write(bgr)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
