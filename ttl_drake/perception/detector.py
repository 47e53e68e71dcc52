"""2D skeleton detection (paper Sec. III-A and V): camera image -> 14 joints in pixels.

Two backends behind the same ``joints_2d`` output (a ``Skeleton2d``):

* ``SkeletonDetector2D``: a real detector on the rendered (or real) image. The paper runs OpenPose
  on frames downsized to 304x176; we run MediaPipe's BlazePose (the full landmark model), ported
  to torch in ``ttl_drake.perception.blazepose`` with MediaPipe's weights, and map its 33
  landmarks onto the paper's 14 joints.
* ``ProjectedKeypointDetector``: the ground-truth joints projected with the camera intrinsics,
  plus configurable noise, dropout and outliers: a fast, controllable stand-in for experiments.

Both apply the paper's rule for incomplete detections: a joint that is not seen in this frame
takes its value from the previous frame (``observed`` False), and a frame with no person keeps
the previous values (``person_found`` False).

Pixel convention (ttl_drake.camera): (0, 0) is the centre of the top-left pixel. BlazePose's
normalized coordinates are continuous (0 at the image's left edge, 1 at its right edge), so a
normalized x maps to ``x * width - 0.5`` pixels.
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass, field

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageRgba8U

from ttl_drake import skeleton as sk
from ttl_drake.camera import project_points
from ttl_drake.perception.blazepose import BlazePose, PoseLandmarks, roi_from_keypoints
from ttl_drake.perception.messages import Skeleton2d

# --- BlazePose-33 -> the paper's 14 joints ---------------------------------------------------

NUM_BLAZEPOSE_LANDMARKS = 33
# BlazePose landmark indices (its "left" is the subject's own left, like ours: checked on rendered
# frames with known ground truth, see tests/test_detector.py).
BLAZEPOSE = {
    "nose": 0,
    "left_eye": 2,
    "right_eye": 5,
    "left_ear": 7,
    "right_ear": 8,
    "mouth_left": 9,
    "mouth_right": 10,
    "left_shoulder": 11,
    "right_shoulder": 12,
    "left_elbow": 13,
    "right_elbow": 14,
    "left_wrist": 15,
    "right_wrist": 16,
    "left_hip": 23,
    "right_hip": 24,
    "left_knee": 25,
    "right_knee": 26,
    "left_ankle": 27,
    "right_ankle": 28,
}
# Our joint -> BlazePose landmark, for every joint but the crown (which BlazePose lacks).
_DIRECT = {
    "nose": "nose",
    "right_shoulder": "right_shoulder",
    "right_elbow": "right_elbow",
    "right_hand": "right_wrist",
    "left_shoulder": "left_shoulder",
    "left_elbow": "left_elbow",
    "left_hand": "left_wrist",
    "right_hip": "right_hip",
    "right_knee": "right_knee",
    "right_foot": "right_ankle",
    "left_hip": "left_hip",
    "left_knee": "left_knee",
    "left_foot": "left_ankle",
}
_DIRECT_INDICES = np.array([[sk.JOINT_INDEX[ours], BLAZEPOSE[theirs]] for ours, theirs in _DIRECT.items()])

# The crown (not a BlazePose landmark) sits above the head's middle -- the midpoint of the eyes'
# and the ears' midpoints -- by CROWN_FACTOR eye-to-mouth distances along the face's up
# direction (mouth -> eyes). Calibrated with `scripts/eval_perception.py --calibrate-crown`:
# least squares against the ground-truth crown on 315 rendered mannequin frames (5 clips, 3-7 m,
# azimuths within 80 deg of the front, BlazePose on crops), giving 1.586; median crown error
# 2.6 px at 1280x720 (1.1 % of the subject's height; 4.0 px seen from behind). Basing it on the eyes
# alone (the usual recipe) fits 1.535 but errs 4.0 px: in a side view the eyes lie ahead of the
# crown, the ears behind it.
CROWN_FACTOR = 1.59


def estimate_crown(landmarks: np.ndarray, factor: float = CROWN_FACTOR) -> np.ndarray:
    """The top of the head (pixels) from BlazePose's face landmarks (eyes, ears, mouth corners).

    Args:
        landmarks: (33, >=2) BlazePose landmarks in pixels.
        factor: crown height above the head's middle in eye-to-mouth distances.
    """
    p = np.asarray(landmarks, float)[:, :2]
    eyes = 0.5 * (p[BLAZEPOSE["left_eye"]] + p[BLAZEPOSE["right_eye"]])
    ears = 0.5 * (p[BLAZEPOSE["left_ear"]] + p[BLAZEPOSE["right_ear"]])
    mouth = 0.5 * (p[BLAZEPOSE["mouth_left"]] + p[BLAZEPOSE["mouth_right"]])
    return 0.5 * (eyes + ears) + factor * (eyes - mouth)


def blazepose_to_joints(
    landmarks: np.ndarray, visibility: np.ndarray, crown_factor: float = CROWN_FACTOR
) -> tuple[np.ndarray, np.ndarray]:
    """Maps BlazePose's 33 landmarks onto the paper's 14 joints (skeleton.JOINT_NAMES order).

    Args:
        landmarks: (33, >=2) landmark positions in pixels (extra columns, e.g. z, are ignored).
        visibility: (33,) BlazePose visibility in [0, 1].
        crown_factor: see ``estimate_crown``.
    Returns:
        uv (14, 2) pixels and confidence (14,): the landmark's visibility; for the crown, the
        least visible of the eyes, ears and mouth corners it is built from.
    """
    landmarks = np.asarray(landmarks, float)
    visibility = np.asarray(visibility, float)
    if landmarks.shape[0] != NUM_BLAZEPOSE_LANDMARKS or landmarks.shape[1] < 2:
        raise ValueError(f"expected ({NUM_BLAZEPOSE_LANDMARKS}, >=2) landmarks, got {landmarks.shape}")
    uv = np.empty((sk.NUM_JOINTS, 2))
    confidence = np.empty(sk.NUM_JOINTS)
    ours, theirs = _DIRECT_INDICES.T
    uv[ours] = landmarks[theirs, :2]
    confidence[ours] = visibility[theirs]
    head = sk.JOINT_INDEX["head"]
    uv[head] = estimate_crown(landmarks, crown_factor)
    face = [
        BLAZEPOSE[n] for n in ("left_eye", "right_eye", "left_ear", "right_ear", "mouth_left", "mouth_right")
    ]
    confidence[head] = visibility[face].min()
    return uv, confidence


# --- The paper's fill rule --------------------------------------------------------------------


def fill_missing(
    previous_uv: np.ndarray, uv: np.ndarray, confidence: np.ndarray, observed: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Paper Sec. III-A: a joint not observed now takes the previous frame's value.

    Args:
        previous_uv: (14, 2) the last published pixels (NaN where never known).
        uv: (14, 2) this frame's pixels; for an unobserved joint, the detector's own guess or NaN.
        confidence: (14,) this frame's confidences.
        observed: (14,) bool, True where the joint was seen in this frame.
    Returns:
        uv and confidence: observed joints as detected; unobserved ones from ``previous_uv`` with
        confidence 0, or, with no previous value, this frame's guess (possibly NaN) as it is.
    """
    observed = np.asarray(observed, bool)
    have_previous = np.all(np.isfinite(previous_uv), axis=1)
    fill = ~observed & have_previous
    out_uv = np.where(fill[:, None], previous_uv, uv)
    out_confidence = np.where(fill, 0.0, confidence)
    return out_uv, out_confidence


def not_found(previous: Skeleton2d, time: float) -> Skeleton2d:
    """The message for a frame with no person: the last values kept, nothing observed."""
    return Skeleton2d(
        uv=previous.uv.copy(),
        confidence=np.zeros(sk.NUM_JOINTS),
        observed=np.zeros(sk.NUM_JOINTS, dtype=bool),
        person_found=False,
        time=time,
    )


# --- Image windows ------------------------------------------------------------------------------


# Two regions hold the same person when their centres are within half the larger side and their
# sides within a factor of 1.6 (the pose detector's and the landmark model's regions of one person
# agree to ~10-20 % in centre and size; a neighbour or a cut is far outside both).
SAME_PERSON_CENTRE = 0.5
SAME_PERSON_SCALE = 1.6


def same_person(a, b, width: int, height: int) -> bool:
    """Whether two landmark regions (``blazepose.Roi``, normalized to a width x height image)
    hold the same person: see SAME_PERSON_CENTRE and SAME_PERSON_SCALE."""
    side_a, side_b = a.width * width, b.width * width
    if not (side_a > 0 and side_b > 0):
        return False
    centre_distance = math.hypot((a.x_center - b.x_center) * width, (a.y_center - b.y_center) * height)
    ratio = max(side_a, side_b) / min(side_a, side_b)
    return centre_distance <= SAME_PERSON_CENTRE * max(side_a, side_b) and ratio <= SAME_PERSON_SCALE


def landmark_box(landmarks_px: np.ndarray) -> np.ndarray:
    """[u_min, v_min, u_max, v_max] of all landmarks (continuous pixel coordinates)."""
    p = np.asarray(landmarks_px, float)[:, :2]
    return np.concatenate([p.min(axis=0), p.max(axis=0)])


def square_window(centre: np.ndarray, side: float) -> tuple[int, int, int]:
    """An integer square window (u0, v0, side) centred on ``centre`` (it may leave the image)."""
    side_px = max(int(round(side)), 2)
    u0 = int(round(centre[0] - 0.5 * side_px))
    v0 = int(round(centre[1] - 0.5 * side_px))
    return u0, v0, side_px


def crop_window_around(box: np.ndarray, margin: float) -> tuple[int, int, int]:
    """The square window around a person's box: its larger side plus ``margin`` of it each way."""
    box = np.asarray(box, float)
    extent = max(box[2] - box[0], box[3] - box[1])
    return square_window(0.5 * (box[:2] + box[2:]), (1.0 + 2.0 * margin) * extent)


def extract_window(rgb: np.ndarray, window: tuple[int, int, int], out_size: int) -> np.ndarray:
    """The square ``window`` of ``rgb`` (zero padded outside the image) resized to out_size^2.

    Pixel u0 + i of the image lands on continuous coordinate (i + 0.5) * out_size / side.
    """
    u0, v0, side = window
    h, w = rgb.shape[:2]
    a_u, a_v = max(u0, 0), max(v0, 0)
    b_u, b_v = min(u0 + side, w), min(v0 + side, h)
    patch = np.zeros((side, side, rgb.shape[2]), np.uint8)
    if a_u < b_u and a_v < b_v:
        patch[a_v - v0 : b_v - v0, a_u - u0 : b_u - u0] = rgb[a_v:b_v, a_u:b_u]
    interpolation = cv2.INTER_AREA if out_size < side else cv2.INTER_LINEAR
    return cv2.resize(patch, (out_size, out_size), interpolation=interpolation)


# --- BlazePose on one frame -------------------------------------------------------------------


@dataclass(frozen=True)
class PoseDetection:
    """BlazePose's 33 landmarks in full-resolution pixels, and where it looked."""

    landmarks: np.ndarray  # (33, 3): u, v [px, pixel-centre convention], z (BlazePose's, scaled)
    visibility: np.ndarray  # (33,)
    window: tuple[int, int, int] | None  # (u0, v0, side) of the crop, None for the whole frame
    # The next frame's region: BlazePose's two alignment landmarks (hip centre, full-body scale
    # point) as [u, v, u, v] in continuous full-resolution pixels (0 = the image's left edge).
    region: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))


class BlazePoseFrameDetector:
    """BlazePose (full model, ``ttl_drake.perception.blazepose``) on one frame.

    Input modes: ``"downscale"`` (the paper): the whole frame resized to ``processing_size``.
    ``"crop"``: a square window around the previous detection's box (``margin`` of its size added
    each way), resized to ``crop_size``^2 so the person is about crop_size / (1 + 2 margin)
    pixels tall; with no previous box, or when the person is not found there, the whole
    full-resolution frame and then a centred square of ``search_fraction`` of the frame height
    (the gimbal keeps the subject near the centre: a distant subject is too small for BlazePose's
    detector in the whole frame).

    With ``track`` (MediaPipe's video mode), a previous detection's ``region`` gives this frame's
    region of interest directly: the landmark model runs on it (in the full-resolution frame, or
    the downscaled one); the full detection runs when the person is not found there, and, with
    ``verify``, when the pose detector (run every frame, a few ms) sees people but none where the
    tracked skeleton is. Every result is a function of the image and the ``previous_*`` arguments.
    ``threads``: torch's threads while the networks run (None: every core; see ``BlazePose``).
    """

    MODES = ("downscale", "crop")

    def __init__(
        self,
        mode: str = "downscale",
        processing_size: tuple[int, int] = (304, 176),
        crop_size: int = 480,
        margin: float = 0.25,
        search_fraction: float = 0.7,
        min_detection_confidence: float = 0.5,
        track: bool = True,
        threads: int | None = None,
        verify: bool = True,
    ):
        if mode not in self.MODES:
            raise ValueError(f"mode {mode!r} must be one of {self.MODES}")
        self.mode = mode
        self.processing_size = (int(processing_size[0]), int(processing_size[1]))
        self.crop_size = int(crop_size)
        self.margin = float(margin)
        self.search_fraction = float(search_fraction)
        self.track = bool(track)
        self.verify = bool(verify)
        self._pose = BlazePose(min_detection_confidence=min_detection_confidence, threads=threads)

    @staticmethod
    def _in_frame(found: PoseLandmarks, u0: float, v0: float, su: float, sv: float, window) -> PoseDetection:
        """Landmarks normalized to an image placed at (u0, v0) with size (su, sv) in the frame."""
        raw = found.landmarks
        landmarks = np.column_stack([u0 + raw[:, 0] * su - 0.5, v0 + raw[:, 1] * sv - 0.5, raw[:, 2] * su])
        region = (np.array([u0, v0]) + found.auxiliary * [su, sv]).reshape(-1)
        return PoseDetection(landmarks, found.visibility, window, region)

    def _run(self, rgb: np.ndarray, u0: float, v0: float, su: float, sv: float, window=None):
        found = self._pose.process(rgb)
        return None if found is None else self._in_frame(found, u0, v0, su, sv, window)

    def detect_in_window(self, rgb: np.ndarray, window: tuple[int, int, int]) -> PoseDetection | None:
        crop = extract_window(rgb, window, self.crop_size)
        return self._run(crop, window[0], window[1], window[2], window[2], window)

    def _track(self, rgb: np.ndarray, region: np.ndarray) -> PoseDetection | None:
        """The landmark model on the last detection's region, checked against a fresh run of the
        pose detector: None (detect afresh) when the detector sees people and none of them where
        the tracked skeleton is. A cut, a fast pan or a fast move otherwise hands on a skeleton
        found where the person no longer is (the landmark model reports a pose, presence above
        0.5, in a region holding a wrong or partial person): on a real recording whose camera
        switches views that gave 0.57 m median and 56 m worst localization against 0.28 / 7.7 m
        with a fresh detection every frame. The pose detector costs a few ms; the landmark
        model runs again only when they disagree."""
        h, w = rgb.shape[:2]
        image = (
            rgb
            if self.mode == "crop"
            else cv2.resize(rgb, self.processing_size, interpolation=cv2.INTER_AREA)
        )
        # The region's points normalized to the frame are the same in the downscaled image.
        points = np.reshape(region, (2, 2)) / [w, h]
        roi = roi_from_keypoints(points[0], points[1], image.shape[1], image.shape[0])
        found = self._pose.landmarks_in_roi(image, roi)
        if found is None:
            return None
        if self.verify:
            people = self._pose.detect_people(image)
            tracked = roi_from_keypoints(
                found.auxiliary[0], found.auxiliary[1], image.shape[1], image.shape[0]
            )
            if people and not any(same_person(tracked, p, image.shape[1], image.shape[0]) for p in people):
                return None
        return self._in_frame(found, 0.0, 0.0, w, h, None)

    def detect(
        self,
        rgb: np.ndarray,
        previous_box: np.ndarray | None = None,
        previous_region: np.ndarray | None = None,
    ) -> PoseDetection | None:
        """Detects the person in an (H, W, 3) uint8 RGB (or RGBA) frame; None when nobody is found.

        Args:
            previous_box: the last detection's [u_min, v_min, u_max, v_max] (crop mode only).
            previous_region: the last detection's ``region`` (used with ``track``).
        """
        h, w = rgb.shape[:2]
        if h < 2 or w < 2:
            return None
        if self.track and previous_region is not None and np.all(np.isfinite(previous_region)):
            detection = self._track(rgb, previous_region)
            if detection is not None:
                return detection
        if self.mode == "downscale":
            small = cv2.resize(rgb, self.processing_size, interpolation=cv2.INTER_AREA)
            return self._run(small, 0.0, 0.0, w, h)
        if previous_box is not None and np.all(np.isfinite(previous_box)):
            u0, v0, side = crop_window_around(previous_box, self.margin)
            # A wild box (landmarks far outside the frame) is capped at the frame's larger size.
            side_cap = max(h, w)
            if side > side_cap:
                u0, v0, side = u0 + (side - side_cap) // 2, v0 + (side - side_cap) // 2, side_cap
            detection = self.detect_in_window(rgb, (u0, v0, side))
            if detection is not None:
                return detection
        found = self._run(rgb, 0.0, 0.0, w, h)
        if found is not None:
            return found
        return self.detect_in_window(
            rgb, square_window(np.array([0.5 * w, 0.5 * h]), self.search_fraction * h)
        )


# --- The systems ----------------------------------------------------------------------------


class SkeletonDetector2D(LeafSystem):
    """BlazePose 2D skeleton detection on the camera image (paper Sec. III-A, V).

    .. pydrake_system::

        name: SkeletonDetector2D
        input_ports:
        - color_image
        output_ports:
        - joints_2d

    ``color_image`` is the full-resolution ImageRgba8U; ``joints_2d`` a ``Skeleton2d`` in
    full-resolution pixels, held in abstract state and updated every ``period`` (an unrestricted
    update). A joint whose BlazePose visibility is below ``min_visibility`` is taken from the
    previous frame with ``observed`` False (with no previous value, BlazePose's own guess stands);
    a frame with no person gives ``person_found`` False and keeps the last uv.

    Modes (see ``BlazePoseFrameDetector``): ``"downscale"`` is the paper's (frame resized to
    ``processing_size``); ``"crop"`` detects in a window around the last detection, which keeps a
    distant subject large enough for BlazePose. With ``track`` the last detection's region is
    this frame's (the pose detector runs only when the person is not found there). The last
    detection's box ([u_min, v_min, u_max, v_max]) and region ([u, v, u, v] of the hip centre
    and the scale point) are discrete states, NaN when there is none.

    The torch networks live in the system, not in the Context (they hold no state between
    frames): results depend only on the image and the Context's state. ``runtime_seconds``
    collects the wall-clock time of each detection, from the image to the message (side
    information for the compute-budget table).
    """

    def __init__(
        self,
        period: float,
        mode: str = "downscale",
        processing_size: tuple[int, int] = (304, 176),
        min_visibility: float = 0.5,
        crop_size: int = 480,
        crop_margin: float = 0.25,
        search_fraction: float = 0.7,
        min_detection_confidence: float = 0.5,
        offset: float = 0.0,
        track: bool = True,
        threads: int | None = None,
    ):
        super().__init__()
        self._detector = BlazePoseFrameDetector(
            mode,
            processing_size,
            crop_size,
            crop_margin,
            search_fraction,
            min_detection_confidence,
            track,
            threads,
        )
        self._min_visibility = float(min_visibility)
        self._image = self.DeclareAbstractInputPort("color_image", AbstractValue.Make(ImageRgba8U()))
        self._skeleton = self.DeclareAbstractState(AbstractValue.Make(Skeleton2d()))
        self._box = self.DeclareDiscreteState(np.full(4, np.nan))
        self._region = self.DeclareDiscreteState(np.full(4, np.nan))
        self.DeclareStateOutputPort("joints_2d", self._skeleton)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, offset, self._update)
        self.runtime_seconds: list[float] = []

    @property
    def mode(self) -> str:
        return self._detector.mode

    def _update(self, context, state) -> None:
        previous: Skeleton2d = context.get_abstract_state(self._skeleton).get_value()
        box = context.get_discrete_state(self._box).get_value()
        region = context.get_discrete_state(self._region).get_value()
        image = self._image.Eval(context)  # a simulation renders it here: not the detector's time
        start = _time.perf_counter()
        detection = None
        if image.width() >= 2 and image.height() >= 2:
            # The RGBA buffer itself: BlazePose drops alpha after resampling (no frame copy).
            detection = self._detector.detect(image.data, box, region)
        t = context.get_time()
        if detection is None:
            skeleton, new_box, new_region = not_found(previous, t), np.full(4, np.nan), np.full(4, np.nan)
        else:
            uv, confidence = blazepose_to_joints(detection.landmarks, detection.visibility)
            observed = confidence >= self._min_visibility
            uv, confidence = fill_missing(previous.uv, uv, confidence, observed)
            skeleton = Skeleton2d(uv=uv, confidence=confidence, observed=observed, person_found=True, time=t)
            new_box, new_region = landmark_box(detection.landmarks), detection.region
        state.get_mutable_abstract_state(self._skeleton).set_value(skeleton)
        state.get_mutable_discrete_state(self._box).SetFromVector(new_box)
        state.get_mutable_discrete_state(self._region).SetFromVector(new_region)
        self.runtime_seconds.append(_time.perf_counter() - start)


def projected_keypoints(
    K: np.ndarray,
    image_size: tuple[int, int],
    X_WC: RigidTransform,
    joints_W: np.ndarray,
    rng: np.random.Generator,
    pixel_noise_std: float = 0.0,
    dropout_probability: float = 0.0,
    outlier_probability: float = 0.0,
    outlier_magnitude: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """A synthetic detection: joints projected with K, Gaussian pixel noise, dropouts, outliers.

    A joint behind the camera or outside the image (which spans [-0.5, size - 0.5] in pixel-centre
    coordinates) is not observed, nor is a dropped one; an outlier is observed but displaced by
    ``outlier_magnitude`` pixels in a uniformly random direction.

    Returns:
        uv (14, 2) (NaN where not observed) and observed (14,) bool.
    """
    width, height = image_size
    uv, z = project_points(K, X_WC, np.reshape(joints_W, (-1, 3)))
    n = uv.shape[0]
    # Draw every random number every frame, so one setting does not shift another's stream.
    noise = rng.normal(0.0, 1.0, (n, 2)) * pixel_noise_std
    dropped = rng.random(n) < dropout_probability
    outlier = rng.random(n) < outlier_probability
    angle = rng.uniform(0.0, 2.0 * np.pi, n)
    uv = uv + noise
    uv[outlier] += outlier_magnitude * np.column_stack([np.cos(angle), np.sin(angle)])[outlier]
    with np.errstate(invalid="ignore"):
        inside = (
            (z > 0)
            & np.all(np.isfinite(uv), axis=1)
            & (uv[:, 0] >= -0.5)
            & (uv[:, 0] <= width - 0.5)
            & (uv[:, 1] >= -0.5)
            & (uv[:, 1] <= height - 0.5)
        )
    observed = inside & ~dropped
    uv[~observed] = np.nan
    return uv, observed


class ProjectedKeypointDetector(LeafSystem):
    """A synthetic 2D detector: ground-truth joints projected into the camera, with noise.

    .. pydrake_system::

        name: ProjectedKeypointDetector
        input_ports:
        - joints_W
        - X_WC
        output_ports:
        - joints_2d

    ``joints_W``: (14, 3) world joints flattened row-major; ``X_WC``: the camera pose;
    ``joints_2d``: a ``Skeleton2d`` in pixels of the camera with intrinsics ``K`` (full
    resolution), updated every ``period``. Per joint and frame: Gaussian noise of
    ``pixel_noise_std`` pixels on each axis, dropout with ``dropout_probability`` and an outlier
    (displaced by ``outlier_magnitude`` px) with ``outlier_probability``. Dropped joints and
    joints behind the camera or outside the image are not observed and take the previous value
    (paper Sec. III-A). The random numbers of frame k come from a generator seeded with
    (``seed``, k), so a run is reproducible and independent of the Context's history.
    """

    def __init__(
        self,
        K: np.ndarray,
        image_size: tuple[int, int],
        period: float,
        pixel_noise_std: float = 0.0,
        dropout_probability: float = 0.0,
        outlier_probability: float = 0.0,
        outlier_magnitude: float = 50.0,
        seed: int = 0,
        offset: float = 0.0,
    ):
        super().__init__()
        self._K = np.asarray(K, float)
        self._size = (int(image_size[0]), int(image_size[1]))
        self._period, self._offset = float(period), float(offset)
        self._noise = dict(
            pixel_noise_std=float(pixel_noise_std),
            dropout_probability=float(dropout_probability),
            outlier_probability=float(outlier_probability),
            outlier_magnitude=float(outlier_magnitude),
        )
        self._seed = int(seed)
        self._joints = self.DeclareVectorInputPort("joints_W", 3 * sk.NUM_JOINTS)
        self._X_WC = self.DeclareAbstractInputPort("X_WC", AbstractValue.Make(RigidTransform()))
        self._skeleton = self.DeclareAbstractState(AbstractValue.Make(Skeleton2d()))
        self.DeclareStateOutputPort("joints_2d", self._skeleton)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, offset, self._update)

    def _update(self, context, state) -> None:
        t = context.get_time()
        frame = int(round((t - self._offset) / self._period))
        rng = np.random.default_rng([self._seed, max(frame, 0)])
        uv, observed = projected_keypoints(
            self._K, self._size, self._X_WC.Eval(context), self._joints.Eval(context), rng, **self._noise
        )
        previous: Skeleton2d = context.get_abstract_state(self._skeleton).get_value()
        if not observed.any():
            skeleton = not_found(previous, t)
        else:
            uv, confidence = fill_missing(previous.uv, uv, observed.astype(float), observed)
            skeleton = Skeleton2d(uv=uv, confidence=confidence, observed=observed, person_found=True, time=t)
        state.get_mutable_abstract_state(self._skeleton).set_value(skeleton)
