"""Offline localization of a recording: ``ttl-drake localize RECORDING``.

A recording is a folder:

* ``camera.json``: ``{"width": W, "height": H, "fx": .., "fy": .., "cx": .., "cy": ..}`` (pixels;
  (cx, cy) the principal point with (0, 0) the centre of the top-left pixel).
* ``poses.csv``: header ``frame,t,x,y,z,qw,qx,qy,qz``: per frame its capture time [s] and the
  camera pose in world (z up), with the camera frame of Drake: +z along the optical axis, +x
  right, +y down in the image. From a drone: navigation pose composed with the gimbal angles.
* the frames: ``frames/%06d.png`` (or .jpg) numbered by ``frame``, or one ``video.mp4`` whose
  n-th frame is frame n.
* optionally ``ground_truth.csv``: ``t,x,y,z,height`` (the subject's joint centroid and stature),
  used only to report errors.

The same LeafSystems as the live diagram run over it (detector, lifter, scale estimator,
localizer), on the recording's own clock.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import LogVectorOutput
from pydrake.systems.sensors import ImageRgba8U
from tqdm import tqdm

from ttl_drake.localization.camera_pose_history import PoseHistory
from ttl_drake.localization.localizer import LOC_SIZE, ScaleEstimator, SubjectLocalizer
from ttl_drake.perception.detector import SkeletonDetector2D
from ttl_drake.perception.lifter import PoseLifter
from ttl_drake.perception.messages import Skeleton2d
from ttl_drake.recording import AbstractLogger


class RecordingError(ValueError):
    """A recording folder that cannot be read; the message names the file and the problem."""


@dataclass
class Recording:
    folder: Path
    K: np.ndarray
    size: tuple[int, int]
    frames: np.ndarray  # frame numbers
    times: np.ndarray
    poses: list[RigidTransform]
    ground_truth: np.ndarray | None  # (N, 5): t, x, y, z, height

    def image(self, i: int) -> np.ndarray:
        """RGB uint8 of the i-th frame."""
        return self._images()[i]

    def _images(self):
        if not hasattr(self, "_cache"):
            self._cache = _read_frames(self.folder, self.frames)
        return self._cache


def LoadRecording(folder: str | Path) -> Recording:
    """Reads and checks a recording folder; a ``RecordingError`` names the file, the row and the
    problem (nothing is half-read)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise RecordingError(f"recording folder not found: {folder}")
    K, size = _read_camera(folder / "camera.json")
    rows = _read_csv(folder / "poses.csv", ["frame", "t", "x", "y", "z", "qw", "qx", "qy", "qz"])
    if len(rows) < 2:
        raise RecordingError(f"{folder}/poses.csv: needs at least 2 frames")
    frames, times = _check_frames(folder / "poses.csv", rows[:, 0]), rows[:, 1]
    _check_times(folder / "poses.csv", times)
    poses = []
    for i, r in enumerate(rows):
        q = r[5:9]
        if not np.all(np.isfinite(r[2:9])) or abs(np.linalg.norm(q) - 1) > 1e-3:
            raise RecordingError(f"{folder}/poses.csv row {i + 1}: not a finite pose with a unit quaternion")
        poses.append(RigidTransform(RotationMatrix(_quat_to_matrix(q)), r[2:5]))
    gt_file = folder / "ground_truth.csv"
    gt = None
    if gt_file.exists():
        gt = _read_csv(gt_file, ["t", "x", "y", "z", "height"])
        if not np.all(np.isfinite(gt)):
            row = int(np.nonzero(~np.all(np.isfinite(gt), axis=1))[0][0]) + 1
            raise RecordingError(f"{gt_file} row {row}: values must be finite")
        _check_times(gt_file, gt[:, 0])
    return Recording(folder, K, size, frames, times, poses, gt)


def _read_camera(path: Path) -> tuple[np.ndarray, tuple[int, int]]:
    try:
        cam = json.loads(path.read_text())
        fx, fy, cx, cy = (float(cam[k]) for k in ("fx", "fy", "cx", "cy"))
        width, height = cam["width"], cam["height"]
    except FileNotFoundError as e:
        raise RecordingError(f"{path} is missing") from e
    except (KeyError, ValueError, TypeError, AttributeError) as e:
        raise RecordingError(f"{path}: needs width, height, fx, fy, cx, cy as numbers ({e})") from e
    if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (width, height)):
        raise RecordingError(f"{path}: width and height must be positive integers, got {width} x {height}")
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
        raise RecordingError(f"{path}: fx, fy must be positive and cx, cy finite, got {fx}, {fy}, {cx}, {cy}")
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), (width, height)


def _check_frames(path: Path, ids: np.ndarray) -> np.ndarray:
    """Frame numbers: whole, not negative (a negative one would read a frame from the video's end),
    each once, in order."""
    for i, f in enumerate(ids):
        if not (np.isfinite(f) and f >= 0 and f == int(f)):
            raise RecordingError(f"{path} row {i + 1}: frame {f} must be a whole number >= 0")
    frames = ids.astype(int)
    step = np.diff(frames)
    if np.any(step <= 0):
        row = int(np.nonzero(step <= 0)[0][0]) + 2
        raise RecordingError(f"{path} row {row}: frame numbers must increase (duplicate or out of order)")
    return frames


def _check_times(path: Path, times: np.ndarray) -> None:
    bad = ~np.isfinite(times)
    if bad.any():
        raise RecordingError(
            f"{path} row {int(np.nonzero(bad)[0][0]) + 1}: time {times[bad][0]} is not finite"
        )
    step = np.diff(times)
    if np.any(step <= 0):
        row = int(np.nonzero(step <= 0)[0][0]) + 2
        raise RecordingError(
            f"{path} row {row}: times must increase ({times[row - 2]} then {times[row - 1]})"
        )


def SaveRecording(folder: Path, K, size, times, poses, images=None, ground_truth=None) -> None:
    """Writes a recording folder in the format above: frames as PNG from ``images``, or none
    when the caller writes ``video.mp4`` itself."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "camera.json").write_text(
        json.dumps(
            {"width": size[0], "height": size[1], "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
        )
    )
    with open(folder / "poses.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["frame", "t", "x", "y", "z", "qw", "qx", "qy", "qz"])
        for i, (t, X) in enumerate(zip(times, poses, strict=True)):
            w.writerow([i, f"{t:.6f}", *np.round(X.translation(), 6), *np.round(_wxyz(X.rotation()), 9)])
    for i, rgb in enumerate(images or []):
        (folder / "frames").mkdir(exist_ok=True)
        cv2.imwrite(str(folder / "frames" / f"{i:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if ground_truth is not None:
        with open(folder / "ground_truth.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["t", "x", "y", "z", "height"])
            w.writerows(np.round(ground_truth, 6))


def _read_csv(path: Path, columns: list[str]) -> np.ndarray:
    if not path.exists():
        raise RecordingError(f"{path} is missing")
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or [h.strip() for h in header] != columns:
            raise RecordingError(f"{path}: header must be {','.join(columns)}, got {header}")
        values = []
        for number, row in enumerate(reader, start=1):
            if not row:
                continue
            if len(row) != len(columns):
                raise RecordingError(
                    f"{path} row {number}: {len(row)} values, expected {len(columns)} ({','.join(columns)})"
                )
            try:
                values.append([float(x) for x in row])
            except ValueError:
                column = next(c for c, x in zip(columns, row, strict=True) if not _is_number(x))
                raise RecordingError(
                    f"{path} row {number}: {column} = {row[columns.index(column)]!r} is not a number"
                ) from None
        return np.array(values, float).reshape(-1, len(columns))


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def _read_frames(folder: Path, frames: np.ndarray) -> list[np.ndarray]:
    video = folder / "video.mp4"
    if video.exists():
        cap = cv2.VideoCapture(str(video))
        images = []
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            images.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        if len(images) <= frames.max():
            raise RecordingError(f"{video}: has {len(images)} frames, poses.csv needs {frames.max() + 1}")
        return [images[i] for i in frames]
    images = []
    for n in frames:
        for ext in ("png", "jpg"):
            path = folder / "frames" / f"{n:06d}.{ext}"
            if path.exists():
                images.append(cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB))
                break
        else:
            raise RecordingError(f"{folder}/frames/{n:06d}.png (or .jpg) is missing")
    return images


def _wxyz(R: RotationMatrix) -> list[float]:
    q = R.ToQuaternion()
    return [q.w(), q.x(), q.y(), q.z()]


def _quat_to_matrix(q) -> np.ndarray:
    from pydrake.common.eigen_geometry import Quaternion

    return RotationMatrix(Quaternion(np.asarray(q) / np.linalg.norm(q))).matrix()


class RecordingPlayer(LeafSystem):
    """Plays a recording: the frame captured at or before t, and the whole pose history."""

    def __init__(self, recording: Recording):
        super().__init__()
        self._rec = recording
        rows = np.array(
            [
                [t, *X.rotation().matrix().ravel(), *X.translation()]
                for t, X in zip(recording.times, recording.poses, strict=True)
            ]
        )
        self._history = PoseHistory(rows)
        self.DeclareAbstractOutputPort(
            "color_image", lambda: AbstractValue.Make(ImageRgba8U()), self._calc_image, {self.time_ticket()}
        )
        self.DeclareAbstractOutputPort(
            "camera_pose_history",
            lambda: AbstractValue.Make(PoseHistory()),
            self._calc_history,
            {self.nothing_ticket()},
        )

    def _calc_image(self, context, output):
        i = int(
            np.clip(
                np.searchsorted(self._rec.times, context.get_time() + 1e-9) - 1, 0, len(self._rec.times) - 1
            )
        )
        rgb = self._rec.image(i)
        image = ImageRgba8U(rgb.shape[1], rgb.shape[0])
        image.mutable_data[:, :, :3] = rgb
        image.mutable_data[:, :, 3] = 255
        output.set_value(image)

    def _calc_history(self, context, output):
        output.set_value(self._history)


def LocalizeRecording(folder, out: Path, mode: str = "crop", lifter_weights=None, progress=True) -> dict:
    """Runs detection, lifting, scale estimation and localization over a recording; writes
    ``localization.csv`` (t, x, y, z, height, status) and ``localization.png`` into ``out``."""
    rec = LoadRecording(folder)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    period = float(np.median(np.diff(rec.times)))
    t0 = float(rec.times[0])
    builder = DiagramBuilder()
    player = builder.AddNamedSystem("recording", RecordingPlayer(rec))
    # Scale the processing size with the recording's aspect (the paper's 304 px wide frames).
    processing = (304, max(16, int(round(304 * rec.size[1] / rec.size[0]))))
    detector = builder.AddNamedSystem("detector", SkeletonDetector2D(period, mode, processing, offset=t0))
    lifter = builder.AddNamedSystem(
        "lifter", PoseLifter(lifter_weights, period=period, offset=t0 + 0.3 * period)
    )
    scale = builder.AddNamedSystem("scale_estimator", ScaleEstimator(rec.K, period, offset=t0 + 0.5 * period))
    localizer = builder.AddNamedSystem(
        "subject_localizer", SubjectLocalizer(rec.K, period, offset=t0 + 0.7 * period)
    )
    builder.Connect(player.GetOutputPort("color_image"), detector.GetInputPort("color_image"))
    builder.Connect(detector.GetOutputPort("joints_2d"), lifter.GetInputPort("joints_2d"))
    for system in (scale, localizer):
        builder.Connect(lifter.GetOutputPort("pose_3d_normalized"), system.GetInputPort("pose_3d_normalized"))
        builder.Connect(
            player.GetOutputPort("camera_pose_history"), system.GetInputPort("camera_pose_history")
        )
    builder.Connect(scale.GetOutputPort("scale"), localizer.GetInputPort("scale"))
    log = LogVectorOutput(localizer.GetOutputPort("localization"), builder, period)
    detections = builder.AddNamedSystem(
        "log_joints_2d", AbstractLogger(AbstractValue.Make(Skeleton2d()), period, t0 + 0.2 * period)
    )
    builder.Connect(detector.GetOutputPort("joints_2d"), detections.get_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.get_mutable_context().SetTime(t0)
    simulator.Initialize()
    end = float(rec.times[-1]) + 0.9 * period
    for t in tqdm(
        np.arange(t0 + period, end + period, period), disable=not progress, unit="frame", mininterval=1.0
    ):
        simulator.AdvanceTo(min(t, end))
    data = log.FindLog(simulator.get_context())
    t, loc = data.sample_times(), data.data().T
    assert loc.shape[1] == LOC_SIZE
    with open(out / "localization.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", "x", "y", "z", "height", "status"])
        for ti, row in zip(t, loc, strict=True):
            w.writerow(
                [
                    f"{ti:.4f}",
                    *[f"{v:.4f}" for v in row[:4]],
                    ["initializing", "localized", "lost"][int(row[4])],
                ]
            )
    summary = {
        "frames": len(rec.times),
        "person_found_fraction": float(np.mean([s.person_found for _, s in detections.samples])),
    }
    localized = loc[:, 4] == 1
    summary["localized_fraction"] = float(localized.mean())
    if localized.any():
        summary["first_localized_s"] = float(t[localized][0])
        summary["height_estimate_m"] = float(loc[localized][-1, 3])
    if rec.ground_truth is not None and localized.any():
        gt = np.column_stack(
            [np.interp(t, rec.ground_truth[:, 0], rec.ground_truth[:, k]) for k in range(1, 5)]
        )
        error = np.linalg.norm(loc[localized, 0:3] - gt[localized, 0:3], axis=1)
        summary["position_error_m"] = {"median": float(np.median(error)), "max": float(error.max())}
        summary["height_true_m"] = float(gt[-1, 3])
    _plot(t, loc, rec, out / "localization.png")
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _plot(t, loc, rec: Recording, filename: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(12, 5))
    cams = np.array([X.translation() for X in rec.poses])
    localized = loc[:, 4] == 1
    ax[0].plot(cams[:, 0], cams[:, 1], "b", label="camera")
    ax[0].plot(loc[localized, 0], loc[localized, 1], "m.", label="subject (estimated)")
    if rec.ground_truth is not None:
        ax[0].plot(rec.ground_truth[:, 1], rec.ground_truth[:, 2], "g", label="subject (truth)")
    ax[0].set_aspect("equal")
    ax[0].set(xlabel="x [m]", ylabel="y [m]", title="Top view")
    ax[0].legend()
    ax[1].plot(t, loc[:, 3], "b", label="height estimate [m]")
    ax[1].plot(t, loc[:, 4], "k", drawstyle="steps-post", label="status (0 init, 1 localized, 2 lost)")
    ax[1].set(xlabel="t [s]")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(filename, dpi=90)
    plt.close(fig)
