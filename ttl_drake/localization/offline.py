"""Offline localization of a recording: ``ttl-drake localize RECORDING``.

A recording is a folder:

* ``camera.json``: ``{"width": W, "height": H, "fx": .., "fy": .., "cx": .., "cy": ..}`` (pixels;
  (cx, cy) the principal point with (0, 0) the centre of the top-left pixel). Format v2 adds,
  each optional:

  - ``"distortion": {"model": "opencv", "coefficients": [k1, k2, p1, p2(, k3)]}`` (OpenCV's
    radial-tangential model) or ``{"model": "fisheye", "coefficients": [k1, k2, k3, k4]}``;
  - ``"time_offset_s": d``: the pose on a row of poses.csv is the camera's at ``t + d`` (a
    navigation pose that lags the video by -d); each frame then gets the pose interpolated at its
    own capture time ``t``.
* ``poses.csv``: header ``frame,t,x,y,z,qw,qx,qy,qz``: per frame its capture time [s] and the
  camera pose in world (z up), with the camera frame of Drake: +z along the optical axis, +x
  right, +y down in the image. From a drone: navigation pose composed with the gimbal angles.
  Format v2: ``frame,t,x,y,z,qw,qx,qy,qz,fx,fy,cx,cy``, the intrinsics of each frame (a zoom).
* the frames: ``frames/%06d.png`` (or .jpg) numbered by ``frame``, or one ``video.mp4`` whose
  n-th frame is frame n.
* optionally ``ground_truth.csv``: ``t,x,y,z,height,cx,cy,cz``: the subject's pelvis (mid-hip,
  what the localizer estimates), stature, and joint centroid, used only to report errors. The
  older ``t,x,y,z,height`` (x, y, z the joint centroid, 12-16 cm from the pelvis) is still read and
  compared as the centroid it is.

The same LeafSystems as the live diagram run over it (detector, lifter, scale estimator,
localizer). They run on a frame clock: the n-th frame used is shown at ``t0 + n * period``
whatever its capture time (jittered timestamps neither drop nor repeat frames), its pose is its
own capture-time pose, and the outputs are reported at the frames' capture times. Above 45 fps
every k-th frame is used (k = round(fps / 30)): the lifter was trained on 1/30-1/5 s spacing.
Detected joints are undistorted and mapped to camera.json's intrinsics (``FrameIntrinsics``)
before the lifter, so every later stage sees one ideal pinhole camera.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, replace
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

from ttl_drake.errors import UserError
from ttl_drake.localization.camera_pose_history import PoseHistory, interpolate_poses
from ttl_drake.localization.localizer import LOC_FIX_TIME, LOC_SIZE, ScaleEstimator, SubjectLocalizer
from ttl_drake.localization.scale_math import MIN_TRAVEL, camera_travel
from ttl_drake.perception.detector import SkeletonDetector2D
from ttl_drake.perception.lifter import PoseLifter
from ttl_drake.perception.messages import Skeleton2d
from ttl_drake.recording import AbstractLogger

# Offline, a frame joins the scale window once the camera has moved this far since the window's
# last frame, even if it is sooner than the window's time spacing: any frame rate and a short,
# fast clip fill a window by baseline (15 frames: at least 0.84 m of travel per window).
OFFLINE_WINDOW_STEP = 0.06  # [m]


class RecordingError(UserError):
    """A recording folder that cannot be read; the message names the file and the problem."""


DISTORTION_SIZES = {"opencv": (4, 5), "fisheye": (4,)}


@dataclass
class Recording:
    folder: Path
    K: np.ndarray  # camera.json's intrinsics: the reference pinhole camera of every stage
    size: tuple[int, int]
    frames: np.ndarray  # frame numbers
    times: np.ndarray  # capture times
    poses: list[RigidTransform | None]  # camera pose at each frame's capture (None: outside the track)
    ground_truth: np.ndarray | None  # (N, 8): t, pelvis x y z, height, centroid x y z (NaN if unknown)
    frame_K: np.ndarray | None = None  # (N, 3, 3) per-frame intrinsics (v2), None: K for all
    distortion_model: str | None = None  # "opencv" or "fisheye" (v2), None: no distortion
    distortion: np.ndarray | None = None
    time_offset_s: float = 0.0

    def image(self, i: int) -> np.ndarray:
        """RGB uint8 of the i-th frame, decoded when asked for (one frame in memory at a time:
        a long video needs no more RAM than a short one)."""
        if not hasattr(self, "_source"):
            self._source = FrameSource(self.folder, self.frames, self.size)
        return self._source.image(i)


def LoadRecording(folder: str | Path) -> Recording:
    """Reads and checks a recording folder (v1 or v2, see the module docstring); a
    ``RecordingError`` names the file, the row and the problem (nothing is half-read)."""
    folder = Path(folder)
    if folder.is_file():
        raise RecordingError(
            f"{folder} is a file; a recording is a folder of camera.json, poses.csv and the frames "
            "(format: ttl_drake/localization/offline.py; a video with a flight log: localize --log)"
        )
    if not folder.is_dir():
        raise RecordingError(f"recording folder not found: {folder}")
    camera = read_camera(folder / "camera.json")
    K, size = camera["K"], camera["size"]
    path = folder / "poses.csv"
    columns = ["frame", "t", "x", "y", "z", "qw", "qx", "qy", "qz"]
    if _header(path)[len(columns) :] == ["fx", "fy", "cx", "cy"]:
        columns += ["fx", "fy", "cx", "cy"]
    rows = _read_csv(path, columns)
    if len(rows) < 2:
        raise RecordingError(f"{path}: needs at least 2 frames")
    frames, times = _check_frames(path, rows[:, 0]), rows[:, 1]
    _check_times(path, times)
    for i, r in enumerate(rows):
        if not np.all(np.isfinite(r[2:9])):
            raise RecordingError(f"{path} row {i + 1}: the pose must be finite, got {list(r[2:9])}")
        norm = np.linalg.norm(r[5:9])
        if abs(norm - 1) > 1e-3:
            raise RecordingError(
                f"{path} row {i + 1}: quaternion (qw, qx, qy, qz) = {list(r[5:9])} has norm {norm:.4f}, not 1"
            )
    frame_K = None
    if len(columns) == 13:
        fx, fy, cx, cy = rows[:, 9:13].T
        bad = ~(np.isfinite(rows[:, 9:13]).all(axis=1) & (fx > 0) & (fy > 0))
        if bad.any():
            i = int(np.nonzero(bad)[0][0])
            raise RecordingError(
                f"{path} row {i + 1}: fx, fy must be positive and cx, cy finite, got {list(rows[i, 9:13])}"
            )
        frame_K = np.zeros((len(rows), 3, 3))
        frame_K[:, 0, 0], frame_K[:, 1, 1], frame_K[:, 0, 2], frame_K[:, 1, 2] = fx, fy, cx, cy
        frame_K[:, 2, 2] = 1.0
    poses = _poses_at_capture(times, rows[:, 2:9], camera["time_offset_s"])
    gt_file = folder / "ground_truth.csv"
    gt = None
    if gt_file.exists():
        gt = _read_ground_truth(gt_file)
        _check_times(gt_file, gt[:, 0])
    return Recording(
        folder,
        K,
        size,
        frames,
        times,
        poses,
        gt,
        frame_K,
        camera["distortion_model"],
        camera["distortion"],
        camera["time_offset_s"],
    )


def _poses_at_capture(times: np.ndarray, pose_rows: np.ndarray, offset: float) -> list[RigidTransform | None]:
    """Each frame's camera pose at its capture time. The rows' poses are the camera's at
    ``times + offset``: with an offset they are a track, interpolated at the capture times; a
    frame outside the track has no pose (None)."""
    rotations = [RotationMatrix(_quat_to_matrix(q)) for q in pose_rows[:, 3:7]]
    if offset == 0.0:
        return [RigidTransform(R, p) for R, p in zip(rotations, pose_rows[:, 0:3], strict=True)]
    return interpolate_poses(times + offset, pose_rows[:, 0:3], rotations, times)


def _header(path: Path) -> list[str]:
    if not path.exists():
        raise RecordingError(f"{path} is missing")
    with open(path, newline="") as f:
        return [h.strip() for h in next(csv.reader(f), [])]


def read_camera(path: Path) -> dict:
    """camera.json, checked: ``K``, ``size`` (w, h), ``distortion_model`` and ``distortion``
    (None without a lens model), ``time_offset_s``; a ``RecordingError`` names what is wrong."""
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
    model, coefficients = None, None
    if cam.get("distortion") is not None:
        d = cam["distortion"]
        sizes = DISTORTION_SIZES.get(d.get("model") if isinstance(d, dict) else None)
        if sizes is None:
            raise RecordingError(
                f'{path}: distortion must be {{"model": "opencv" or "fisheye", "coefficients": [...]}}, '
                f"got {d}"
            )
        model = d["model"]
        try:
            coefficients = np.array(d.get("coefficients"), float)
        except (TypeError, ValueError) as e:
            raise RecordingError(f"{path}: distortion coefficients must be numbers ({e})") from e
        if coefficients.ndim != 1 or len(coefficients) not in sizes or not np.isfinite(coefficients).all():
            names = {"opencv": "k1, k2, p1, p2[, k3]", "fisheye": "k1, k2, k3, k4"}[model]
            raise RecordingError(
                f"{path}: {model} distortion needs {names} as finite numbers, got {d.get('coefficients')}"
            )
    offset = cam.get("time_offset_s", 0.0)
    if isinstance(offset, bool) or not isinstance(offset, (int, float)) or not np.isfinite(offset):
        raise RecordingError(f"{path}: time_offset_s must be a finite number of seconds, got {offset!r}")
    return {
        "K": np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]),
        "size": (width, height),
        "distortion_model": model,
        "distortion": coefficients,
        "time_offset_s": float(offset),
    }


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


def SaveRecording(
    folder: Path, K, size, times, poses, images=None, ground_truth=None, frame_numbers=None
) -> None:
    """Writes a recording folder in the format above: frames as PNG from ``images``, or none
    when the caller writes ``video.mp4`` itself; ``frame_numbers`` (default 0, 1, ...) name
    each row's frame; ground truth only when it is known (finite)."""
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
        numbers = range(len(times)) if frame_numbers is None else frame_numbers
        for i, t, X in zip(numbers, times, poses, strict=True):
            w.writerow([int(i), f"{t:.6f}", *np.round(X.translation(), 6), *np.round(_wxyz(X.rotation()), 9)])
    for i, rgb in enumerate(images or []):
        (folder / "frames").mkdir(exist_ok=True)
        cv2.imwrite(str(folder / "frames" / f"{i:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if ground_truth is not None and len(ground_truth) and np.all(np.isfinite(ground_truth)):
        with open(folder / "ground_truth.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["t", "x", "y", "z", "height", "cx", "cy", "cz"])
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


def _read_ground_truth(path: Path) -> np.ndarray:
    """(N, 8) from either header (see the module docstring); a v1 file's x, y, z are the centroid:
    its pelvis columns are NaN."""
    header = _header(path)
    v1 = header == ["t", "x", "y", "z", "height"]
    values = _read_csv(path, header if v1 else ["t", "x", "y", "z", "height", "cx", "cy", "cz"])
    if not np.all(np.isfinite(values)):
        row = int(np.nonzero(~np.all(np.isfinite(values), axis=1))[0][0]) + 1
        raise RecordingError(f"{path} row {row}: values must be finite")
    if v1:
        return np.column_stack(
            [values[:, 0], np.full((len(values), 3), np.nan), values[:, 4], values[:, 1:4]]
        )
    return values


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


class FrameSource:
    """The recording's frames, decoded lazily: ``video.mp4`` read forward (a seek only when asked
    for an earlier frame), or one image file per frame; only the last frame is kept, in buffers
    reused from frame to frame (a new 6 MB array per 1080p frame fragments the heap: RSS grows).
    The array ``image`` returns is overwritten by the next call."""

    def __init__(self, folder: Path, frames: np.ndarray, size: tuple[int, int] | None = None):
        self.folder, self.frames, self.size = Path(folder), np.asarray(frames), size
        self.video = self.folder / "video.mp4"
        self._cap = None
        self._next = 0  # the video frame the next read() returns
        self._last: tuple[int, np.ndarray] | None = None
        self._bgr: np.ndarray | None = None
        self._rgb: np.ndarray | None = None

    def __len__(self) -> int:
        if self.video.exists():
            cap = cv2.VideoCapture(str(self.video))
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            cap.release()
            return n
        return len(self.frames)

    def image(self, i: int) -> np.ndarray:
        n = int(self.frames[i])
        if self._last is not None and self._last[0] == n:
            return self._last[1]
        rgb = self._video_frame(n) if self.video.exists() else self._file_frame(n)
        if self.size is not None and (rgb.shape[1], rgb.shape[0]) != tuple(self.size):
            where = self.video if self.video.exists() else self.folder / "frames"
            raise RecordingError(
                f"{where}: frame {n} is {rgb.shape[1]} x {rgb.shape[0]} px but camera.json says "
                f"{self.size[0]} x {self.size[1]}"
            )
        self._last = (n, rgb)
        return rgb

    def _video_frame(self, n: int) -> np.ndarray:
        if self._cap is None or n < self._next:
            if self._cap is not None:
                self._cap.release()
            self._cap = cv2.VideoCapture(str(self.video))
            self._next = 0
            if n > 0:
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, n)
                self._next = int(self._cap.get(cv2.CAP_PROP_POS_FRAMES))
        while self._next <= n:
            ok, bgr = self._cap.read(self._bgr)
            if not ok:
                raise RecordingError(
                    f"{self.video}: ends after {self._next} frames; poses.csv asks for frame {n}"
                )
            self._bgr = bgr
            self._next += 1
        self._rgb = cv2.cvtColor(self._bgr, cv2.COLOR_BGR2RGB, dst=self._rgb)
        return self._rgb

    def _file_frame(self, n: int) -> np.ndarray:
        for ext in ("png", "jpg"):
            path = self.folder / "frames" / f"{n:06d}.{ext}"
            if path.exists():
                bgr = cv2.imread(str(path))
                if bgr is None:
                    raise RecordingError(f"{path}: not a readable image")
                return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        raise RecordingError(f"{self.folder}/frames/{n:06d}.png (or .jpg) is missing")


def _wxyz(R: RotationMatrix) -> list[float]:
    q = R.ToQuaternion()
    return [q.w(), q.x(), q.y(), q.z()]


def _quat_to_matrix(q) -> np.ndarray:
    from pydrake.common.eigen_geometry import Quaternion

    return RotationMatrix(Quaternion(np.asarray(q) / np.linalg.norm(q))).matrix()


def frame_stride(times: np.ndarray) -> int:
    """Every k-th frame is used: k = round(fps / 30) above 45 fps (the lifter was trained on
    frames 1/30 to 1/5 s apart; a 60 fps sequence is motion at half speed to it)."""
    fps = 1.0 / float(np.median(np.diff(times)))
    return max(1, int(round(fps / 30.0))) if fps > 45.0 else 1


class FrameClock:
    """The frame clock of an offline run: used frame n (recording index ``used[n]``) is shown at
    ``t0 + n * period``, so every frame is seen once whatever the jitter of its timestamp."""

    def __init__(self, times: np.ndarray, stride: int):
        self.used = np.arange(0, len(times), stride)
        capture = np.asarray(times, float)[self.used]
        self.capture_times = capture
        self.period = float(np.median(np.diff(capture))) if len(capture) > 1 else 1.0 / 30.0
        self.t0 = float(capture[0])
        self.times = self.t0 + self.period * np.arange(len(capture))

    def index(self, t: float) -> int:
        """The used frame shown at frame-clock time t (the last one at or before t)."""
        n = int(np.floor((t - self.t0) / self.period + 1e-6))
        return int(np.clip(n, 0, len(self.used) - 1))

    def capture_time(self, t: float) -> float:
        return float(self.capture_times[self.index(t)])


class RecordingPlayer(LeafSystem):
    """Plays a recording on its frame clock: the image of the frame shown at t, and the camera
    pose of every used frame at its frame-clock time (its own capture-time pose)."""

    def __init__(self, recording: Recording, clock: FrameClock):
        super().__init__()
        self._rec, self._clock = recording, clock
        nan_pose = np.full(12, np.nan)
        rows = []
        for t, i in zip(clock.times, clock.used, strict=True):
            X = recording.poses[i]
            pose = nan_pose if X is None else [*X.rotation().matrix().ravel(), *X.translation()]
            rows.append([t, *pose])
        self._history = PoseHistory(np.array(rows))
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
        rgb = self._rec.image(int(self._clock.used[self._clock.index(context.get_time())]))
        # Into the output's own image (no new 8 MB buffer a frame).
        image = output.get_mutable_value()
        if (image.width(), image.height()) != (rgb.shape[1], rgb.shape[0]):
            image.resize(rgb.shape[1], rgb.shape[0])
        image.mutable_data[:, :, :3] = rgb
        image.mutable_data[:, :, 3] = 255

    def _calc_history(self, context, output):
        output.set_value(self._history)


class FrameIntrinsics(LeafSystem):
    """Detected joints in the recording's reference camera: undistorted (OpenCV or fisheye
    model) and moved from the frame's own intrinsics (a zoom) to camera.json's K, so the lifter,
    the scale estimator and the localizer all see one ideal pinhole camera.

    .. pydrake_system::

        name: FrameIntrinsics
        input_ports:
        - joints_2d
        output_ports:
        - joints_2d
    """

    def __init__(self, recording: Recording, clock: FrameClock):
        super().__init__()
        self._rec, self._clock = recording, clock
        self._in = self.DeclareAbstractInputPort("joints_2d", AbstractValue.Make(Skeleton2d()))
        self.DeclareAbstractOutputPort("joints_2d", lambda: AbstractValue.Make(Skeleton2d()), self._calc)

    def _calc(self, context, output):
        skeleton = self._in.Eval(context)
        if not np.isfinite(skeleton.time):
            output.set_value(skeleton)
            return
        i = int(self._clock.used[self._clock.index(skeleton.time)])
        K_frame = self._rec.K if self._rec.frame_K is None else self._rec.frame_K[i]
        output.set_value(replace(skeleton, uv=to_reference_camera(skeleton.uv, K_frame, self._rec)))


def to_reference_camera(uv: np.ndarray, K_frame: np.ndarray, rec: Recording) -> np.ndarray:
    """Pixels of a frame with intrinsics ``K_frame`` and the recording's distortion, as pixels of
    an undistorted camera with the recording's K (NaN rows stay NaN)."""
    uv = np.asarray(uv, float)
    out = uv.copy()
    ok = np.all(np.isfinite(uv), axis=1)
    if not ok.any():
        return out
    points = uv[ok].reshape(-1, 1, 2)
    if rec.distortion_model == "opencv":
        out[ok] = cv2.undistortPoints(points, K_frame, rec.distortion, P=rec.K).reshape(-1, 2)
    elif rec.distortion_model == "fisheye":
        out[ok] = cv2.fisheye.undistortPoints(points, K_frame, rec.distortion, P=rec.K).reshape(-1, 2)
    else:
        H = rec.K @ np.linalg.inv(K_frame)  # affine: the two cameras differ in focal length and centre
        out[ok] = uv[ok] @ H[:2, :2].T + H[:2, 2]
    return out


def LocalizeRecording(folder, out: Path, mode: str = "crop", lifter_weights=None, progress=True) -> dict:
    """Runs detection, lifting, scale estimation and localization over a recording; writes
    ``localization.csv`` (t, x, y, z, height, status; t the frames' capture times) and
    ``localization.png`` into ``out``."""
    rec = LoadRecording(folder)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stride = frame_stride(rec.times)
    clock = FrameClock(rec.times, stride)
    period, t0 = clock.period, clock.t0
    builder = DiagramBuilder()
    player = builder.AddNamedSystem("recording", RecordingPlayer(rec, clock))
    # Scale the processing size with the recording's aspect (the paper's 304 px wide frames).
    processing = (304, max(16, int(round(304 * rec.size[1] / rec.size[0]))))
    detector = builder.AddNamedSystem("detector", SkeletonDetector2D(period, mode, processing, offset=t0))
    intrinsics = builder.AddNamedSystem("frame_intrinsics", FrameIntrinsics(rec, clock))
    lifter = builder.AddNamedSystem(
        "lifter", PoseLifter(lifter_weights, period=period, offset=t0 + 0.3 * period)
    )
    scale = builder.AddNamedSystem(
        "scale_estimator",
        ScaleEstimator(rec.K, period, offset=t0 + 0.5 * period, min_step=OFFLINE_WINDOW_STEP),
    )
    localizer = builder.AddNamedSystem(
        "subject_localizer", SubjectLocalizer(rec.K, period, offset=t0 + 0.7 * period)
    )
    builder.Connect(player.GetOutputPort("color_image"), detector.GetInputPort("color_image"))
    builder.Connect(detector.GetOutputPort("joints_2d"), intrinsics.GetInputPort("joints_2d"))
    builder.Connect(intrinsics.GetOutputPort("joints_2d"), lifter.GetInputPort("joints_2d"))
    for system in (scale, localizer):
        builder.Connect(lifter.GetOutputPort("pose_3d_normalized"), system.GetInputPort("pose_3d_normalized"))
        builder.Connect(
            player.GetOutputPort("camera_pose_history"), system.GetInputPort("camera_pose_history")
        )
    builder.Connect(player.GetOutputPort("camera_pose_history"), lifter.GetInputPort("camera_pose_history"))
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
    end = float(clock.times[-1]) + 0.9 * period
    steps = np.arange(t0 + period, end + period, period)
    for t in tqdm(steps, disable=not progress, unit="frame", mininterval=1.0, desc="localize"):
        simulator.AdvanceTo(min(t, end))
    data = log.FindLog(simulator.get_context())
    loc = data.data().T
    assert loc.shape[1] == LOC_SIZE
    # A row is reported at the capture time of the frame its fix came from (a fix is the
    # subject where it was then), or, before the first fix, of the frame shown at the sample.
    fix_time = loc[:, LOC_FIX_TIME]
    t = np.array(
        [
            clock.capture_time(f if np.isfinite(f) else ti)
            for f, ti in zip(fix_time, data.sample_times(), strict=True)
        ]
    )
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
        "frames_used": len(clock.used),
        "frame_stride": stride,
        "person_found_fraction": float(np.mean([s.person_found for _, s in detections.samples])),
    }
    localized = loc[:, 4] == 1
    summary["localized_fraction"] = float(localized.mean())
    if localized.any():
        summary["first_localized_s"] = float(t[localized][0])
        summary["height_estimate_m"] = float(loc[localized][-1, 3])
    else:
        scale_state = scale.state_of(scale.GetMyContextFromRoot(simulator.get_context()))
        summary["no_fix"] = no_fix_reasons(
            rec, clock, lifter.model.window, scale, scale_state, summary["person_found_fraction"]
        )
    if rec.ground_truth is not None and localized.any():
        gt = np.column_stack(
            [np.interp(t, rec.ground_truth[:, 0], rec.ground_truth[:, k]) for k in range(1, 8)]
        )
        # The localizer estimates the pelvis: compared with the pelvis; with the joint centroid too
        # (the only truth of a v1 file), as a second figure.
        for key, columns in (("position_error_m", slice(0, 3)), ("error_vs_centroid_m", slice(4, 7))):
            if np.all(np.isfinite(gt[localized, columns])):
                error = np.linalg.norm(loc[localized, 0:3] - gt[localized, columns], axis=1)
                summary[key] = {"median": float(np.median(error)), "max": float(error.max())}
        summary["height_true_m"] = float(gt[-1, 3])
    _plot(t, loc, rec, out / "localization.png")
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def no_fix_reasons(rec: Recording, clock: FrameClock, lifter_window: int, scale, state, found: float) -> dict:
    """Why a recording gave no fix, in the order a user would check: detections, enough frames
    for the lifter's window and a scale window, the window's spacing (time or camera baseline),
    the camera's travel, the windows' rejections (newest last, with their values), and whether
    the camera poses look like a gimbal camera's (level, upright)."""
    poses = [X for X in rec.poses if X is not None]
    cams = np.array([X.translation() for X in poses]).reshape(-1, 3)
    spacing, step, n = scale.min_spacing, scale.min_step, scale.window_size
    duration = float(clock.capture_times[-1] - clock.capture_times[0])
    travel = camera_travel(cams)
    reasons = []
    if found < 0.5:
        reasons.append(f"a person was found in only {100 * found:.0f} % of the frames")
    if len(poses) < len(rec.poses):
        reasons.append(
            f"{len(rec.poses) - len(poses)} frame(s) have no camera pose: their capture time is outside "
            f"the pose track shifted by time_offset_s = {rec.time_offset_s} s"
        )
    k = int(clock.used[1] - clock.used[0]) if len(clock.used) > 1 else 1
    stride = f" (every {k}{ {2: 'nd', 3: 'rd'}.get(k, 'th') } of {len(rec.times)})" if k > 1 else ""
    if len(clock.used) < lifter_window + n:
        reasons.append(
            f"the recording has {len(clock.used)} frames to use{stride}; a first fix needs at least "
            f"{lifter_window + n}: {lifter_window} for the lifter's window, then {n} poses for a scale window"
        )
    elif duration < (n - 1) * spacing and travel < (n - 1) * (step or np.inf):
        reasons.append(
            f"the recording spans {duration:.2f} s with {travel:.2f} m of camera travel; a scale window "
            f"needs {n} poses, each {spacing:.3f} s or {step} m of camera travel after the previous one, "
            "after the lifter's warm-up"
        )
    if travel < MIN_TRAVEL:
        reasons.append(
            f"the camera moved only {travel:.2f} m in the whole recording (needs >= {MIN_TRAVEL} m)"
        )
    rejected = [(round(t, 3), reason) for t, _, _, valid, reason in state.history if not valid]
    if rejected:
        reasons.append(f"{len(rejected)} scale window(s) rejected, the last: {rejected[-1][1]}")
    R = np.array([X.rotation().matrix() for X in poses]).reshape(-1, 3, 3)
    odd = float(np.mean((np.abs(R[:, 2, 0]) > 0.5) | (R[:, 2, 1] > 0))) if len(R) else 0.0
    if odd > 0.5:
        reasons.append(
            f"in {100 * odd:.0f} % of the frames the camera is rolled > 30 deg or upside down: check the "
            "quaternion order (qw, qx, qy, qz) and the camera frame (+z optical axis, +y image down)"
        )
    if not reasons and len(state.window) < n:
        # Enough frames and travel in all, but not spread as the window takes them (a camera
        # that moves in jumps, as a cut between views does, gives little travel between frames).
        reasons.append(
            f"the recording ended with {len(state.window)} of the {n} poses a scale window needs: a "
            f"pose is taken {spacing:.3f} s or {step} m of camera travel after the previous one, "
            f"after the lifter's warm-up; {duration:.2f} s of footage held no more"
        )
    if not reasons:
        reasons.append(f"no scale window accepted yet: {state.last_reason}")
    return {
        "reasons": reasons,
        "window_fill": f"{len(state.window)} of {n} poses",
        "min_spacing_s": spacing,
        "min_step_m": step,
        "camera_travel_m": travel,
        "last_rejections": rejected[-5:],
        "poses_rejected": state.rejected_inputs,
    }


def _plot(t, loc, rec: Recording, filename: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(12, 5))
    cams = np.array([X.translation() for X in rec.poses if X is not None]).reshape(-1, 3)
    localized = loc[:, 4] == 1
    ax[0].plot(cams[:, 0], cams[:, 1], "b", label="camera")
    ax[0].plot(loc[localized, 0], loc[localized, 1], "m.", label="subject (estimated)")
    if rec.ground_truth is not None:
        pelvis = np.isfinite(rec.ground_truth[0, 1])
        x, y = (1, 2) if pelvis else (5, 6)
        label = "subject's pelvis (truth)" if pelvis else "subject's joint centroid (truth)"
        ax[0].plot(rec.ground_truth[:, x], rec.ground_truth[:, y], "g", label=label)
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
