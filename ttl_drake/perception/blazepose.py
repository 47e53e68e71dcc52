"""BlazePose (MediaPipe's pose solution, full model) in torch, numpy and OpenCV.

The same pipeline as MediaPipe's ``PoseLandmarkCpu`` graph with ``static_image_mode=True``,
calculator by calculator (the MediaPipe source each step follows is named in its docstring):

1. the pose detector on the whole image, letterboxed to 224x224 (``detect_person``): SSD
   anchors, box and keypoint decoding, weighted non-maximum suppression, letterbox removal;
2. the region of interest from the detection's hip centre and full-body scale point, rotated so
   the body is upright, squared and enlarged 1.25x (``roi_from_keypoints``);
3. the full landmark model on that region warped to 256x256 (``landmarks_in_roi``): 39 landmarks
   (33 of the body, 2 for the next region), refined on the 64x64 heatmaps, projected back.

The networks are ``blazepose_net.TfliteGraph``s converted from MediaPipe's ``.tflite`` files.
Coordinates are MediaPipe's normalized ones: x = 0 at the image's left edge, 1 at its right.
``BlazePose`` holds no state between calls: a result is a function of the image (and, for
``landmarks_in_roi``, the region passed in). Images are uint8 RGB, or RGBA (the alpha channel is
dropped after resampling, which saves copying a whole frame).
"""

from __future__ import annotations

import math
import os
from contextlib import contextmanager
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ttl_drake.perception.blazepose_net import DETECTOR_FILE, LANDMARK_FILE, load_graph

DETECTOR_SIZE = 224
LANDMARK_SIZE = 256
NUM_LANDMARKS = 33  # of the body; the model's 34th and 35th are the next region's alignment points
NUM_MODEL_LANDMARKS = 39
HEATMAP_KERNEL = 7  # tensors_to_pose_landmarks_and_segmentation.pbtxt
HEATMAP_MIN_CONFIDENCE = 0.5  # RefineLandmarksFromHeatmapCalculatorOptions' default
NMS_MIN_IOU = 0.3  # pose_detection_cpu.pbtxt
ROI_SCALE = 1.25  # pose_detection_to_roi.pbtxt / pose_landmarks_to_roi.pbtxt


def ssd_anchors() -> np.ndarray:
    """(2254, 2) anchor centres of the pose detector (SsdAnchorsCalculator, fixed anchor size).

    Options of pose_detection_cpu.pbtxt: strides 8, 16, 32, 32, 32 on 224x224; each layer gives
    two anchors per cell (aspect ratio 1 and the interpolated scale), layers of equal stride share
    their cells.
    """
    strides = [8, 16, 32, 32, 32]
    centres = []
    layer = 0
    while layer < len(strides):
        last = layer
        while last < len(strides) and strides[last] == strides[layer]:
            last += 1
        per_cell = 2 * (last - layer)
        cells = math.ceil(DETECTOR_SIZE / strides[layer])
        for y in range(cells):
            for x in range(cells):
                centres.extend([((x + 0.5) / cells, (y + 0.5) / cells)] * per_cell)
        layer = last
    return np.array(centres, np.float32)


def normalize_radians(angle: float) -> float:
    """The angle in [-pi, pi) (MediaPipe's NormalizeRadians)."""
    return angle - 2.0 * math.pi * math.floor((angle + math.pi) / (2.0 * math.pi))


@dataclass(frozen=True)
class Roi:
    """A rotated rectangle in normalized image coordinates (MediaPipe's NormalizedRect)."""

    x_center: float
    y_center: float
    width: float
    height: float
    rotation: float  # radians


@dataclass(frozen=True)
class PoseLandmarks:
    """One person's landmarks in normalized image coordinates."""

    landmarks: np.ndarray  # (33, 3): x, y (normalized), z (MediaPipe's, scaled like x)
    visibility: np.ndarray  # (33,)
    presence: np.ndarray  # (33,)
    auxiliary: np.ndarray  # (2, 2): the next region's hip centre and scale point (x, y)
    roi: Roi  # where the landmark model looked
    score: float  # the landmark model's pose presence


def warp_roi(
    rgb: np.ndarray,
    centre: tuple[float, float],
    size: tuple[float, float],
    rotation: float,
    out: int,
    border: int,
) -> np.ndarray:
    """The rotated rectangle (pixels) resampled to out x out (ImageToTensorConverterOpenCv).

    The rectangle's corners go to the output's corners (OpenCV's boxPoints order), bilinear.
    """
    box = cv2.boxPoints(
        ((float(centre[0]), float(centre[1])), (float(size[0]), float(size[1])), math.degrees(rotation))
    )
    corners = np.array([[0, out], [0, 0], [out, 0], [out, out]], np.float32)
    matrix = cv2.getPerspectiveTransform(box.astype(np.float32), corners)
    return cv2.warpPerspective(
        rgb, matrix, (out, out), flags=cv2.INTER_LINEAR, borderMode=border, borderValue=0
    )


def letterbox(width: int, height: int) -> tuple[tuple[float, float], float, tuple[float, float]]:
    """The whole image padded to a square: (centre px, side px, (x, y) padding fractions) (PadRoi)."""
    if height < width:
        return (0.5 * width, 0.5 * height), float(width), (0.0, (1.0 - height / width) / 2.0)
    return (0.5 * width, 0.5 * height), float(height), ((1.0 - width / height) / 2.0, 0.0)


def decode_detections(raw: np.ndarray, scores: np.ndarray, anchors: np.ndarray, min_score: float):
    """Boxes [x_min, y_min, x_max, y_max], 4 keypoints (x, y) and scores of the detections at or
    above ``min_score``, in the 224x224 tensor's normalized coordinates (TensorsToDetections,
    XYWH order, fixed-size anchors, sigmoid of the score clipped to +-100)."""
    score = 1.0 / (1.0 + np.exp(-np.clip(scores.reshape(-1).astype(np.float64), -100.0, 100.0)))
    keep = score >= min_score
    raw, anchors, score = raw.reshape(-1, 12)[keep] / DETECTOR_SIZE, anchors[keep], score[keep]
    centre = raw[:, :2] + anchors
    half = 0.5 * raw[:, 2:4]
    boxes = np.concatenate([centre - half, centre + half], axis=1)
    keypoints = raw[:, 4:12].reshape(-1, 4, 2) + anchors[:, None, :]
    return boxes, keypoints, score


def _iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    low = np.maximum(box[:2], boxes[:, :2])
    high = np.minimum(box[2:], boxes[:, 2:])
    intersection = np.prod(np.clip(high - low, 0.0, None), axis=1)
    area = np.prod(box[2:] - box[:2])
    areas = np.prod(boxes[:, 2:] - boxes[:, :2], axis=1)
    union = area + areas - intersection
    return np.where(union > 0, intersection / np.where(union > 0, union, 1.0), 0.0)


def first_weighted_detection(boxes: np.ndarray, keypoints: np.ndarray, scores: np.ndarray):
    """The best detection after weighted non-maximum suppression (its box and keypoints, the
    score-weighted means over every detection overlapping it by IoU > 0.3), and its score.

    MediaPipe's graph keeps only the first output of WeightedNonMaxSuppression, which is this.
    """
    best = int(np.argmax(scores))
    cluster = _iou(boxes[best], boxes) > NMS_MIN_IOU
    weights = scores[cluster] / scores[cluster].sum()
    box = weights @ boxes[cluster]
    points = np.einsum("n,nkd->kd", weights, keypoints[cluster])
    return box, points, float(scores[best])


def roi_from_keypoints(centre: np.ndarray, scale_point: np.ndarray, width: int, height: int) -> Roi:
    """The landmark model's region (AlignmentPointsRects + RectTransformation of the pose graph).

    Centred on the hip centre, a square twice the distance to the scale point (in pixels),
    rotated so the hip -> scale point direction is up, then enlarged ROI_SCALE times.
    """
    x0, y0 = centre[0] * width, centre[1] * height
    x1, y1 = scale_point[0] * width, scale_point[1] * height
    side = 2.0 * math.hypot(x1 - x0, y1 - y0) * ROI_SCALE
    rotation = normalize_radians(0.5 * math.pi - math.atan2(-(y1 - y0), x1 - x0))
    return Roi(x0 / width, y0 / height, side / width, side / height, rotation)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def refine_from_heatmaps(xy: np.ndarray, heatmaps: np.ndarray) -> np.ndarray:
    """RefineLandmarksFromHeatmapCalculator: each landmark moved to the confidence-weighted mean
    cell of the 7x7 heatmap window around it, when that window's peak confidence is >= 0.5.

    Args:
        xy: (K, 2) landmarks, normalized to the model's input.
        heatmaps: (64, 64, K) raw heatmap logits.
    Returns:
        (K, 2). MediaPipe divides the weighted cell index by the heatmap size without the half
        cell, and so does this (parity over convention). The window shrinks at the heatmap's
        edges (the cells outside count as zero confidence); a landmark off the heatmap stays.
    """
    size_y, size_x, count = heatmaps.shape
    offset = (HEATMAP_KERNEL - 1) // 2
    # C++'s float -> int conversion truncates toward zero.
    col = np.trunc(xy[:, 0] * size_x).astype(int)
    row = np.trunc(xy[:, 1] * size_y).astype(int)
    inside = (col >= 0) & (col < size_x) & (row >= 0) & (row < size_y)
    steps = np.arange(-offset, offset + 1)
    rows = row[:, None] + steps  # (K, 7)
    cols = col[:, None] + steps
    valid = ((rows >= 0) & (rows < size_y))[:, :, None] & ((cols >= 0) & (cols < size_x))[:, None, :]
    k = np.arange(count)[:, None, None]
    logits = heatmaps[np.clip(rows, 0, size_y - 1)[:, :, None], np.clip(cols, 0, size_x - 1)[:, None, :], k]
    confidence = np.where(valid, _sigmoid(logits.astype(np.float64)), 0.0)  # (K, 7, 7)
    total = confidence.sum(axis=(1, 2))
    refine = inside & (confidence.max(axis=(1, 2)) >= HEATMAP_MIN_CONFIDENCE) & (total > 0)
    safe_total = np.where(total > 0, total, 1.0)
    mean_col = (confidence.sum(axis=1) * cols).sum(axis=1) / safe_total
    mean_row = (confidence.sum(axis=2) * rows).sum(axis=1) / safe_total
    out = xy.copy()
    out[refine] = np.column_stack([mean_col / size_x, mean_row / size_y])[refine]
    return out


def project_from_roi(points: np.ndarray, roi: Roi) -> np.ndarray:
    """LandmarkProjectionCalculator (NORM_RECT): (N, 3) points normalized to the region -> the
    image's normalized coordinates; z scaled like x."""
    c, s = math.cos(roi.rotation), math.sin(roi.rotation)
    x, y = points[:, 0] - 0.5, points[:, 1] - 0.5
    return np.column_stack(
        [
            (c * x - s * y) * roi.width + roi.x_center,
            (s * x + c * y) * roi.height + roi.y_center,
            points[:, 2] * roi.width,
        ]
    )


@contextmanager
def intra_op_threads(threads: int):
    """torch's intra-op thread count set for the block and restored after it."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


class BlazePose:
    """MediaPipe's BlazePose pose solution (full model, static images) on torch.

    Args:
        min_detection_confidence: the pose detector's score threshold.
        min_presence: the landmark model's pose-presence threshold (MediaPipe's
            ``min_tracking_confidence``).
        threads: torch's intra-op threads while a network runs (None: every core this process
            may use). Set around each call and restored after it, because the rest of the
            process wants one thread (``PoseLifter``: one window is too small a job to share).
            On 2 cores the landmark model takes ~16-19 ms with 2 threads, ~24 ms with one.
    """

    def __init__(
        self, min_detection_confidence: float = 0.5, min_presence: float = 0.5, threads: int | None = None
    ):
        self.threads = int(threads) if threads is not None else len(os.sched_getaffinity(0))
        if self.threads < 1:
            raise ValueError(f"threads must be at least 1, got {threads}")
        self.min_detection_confidence = float(min_detection_confidence)
        self.min_presence = float(min_presence)
        self._detector = load_graph(DETECTOR_FILE)
        self._landmarker = load_graph(LANDMARK_FILE)
        self._anchors = ssd_anchors()

    def detect_person(self, rgb: np.ndarray) -> Roi | None:
        """The landmark model's region for the best-scoring person in the image, or None."""
        people = self.detect_people(rgb, most=1)
        return people[0] if people else None

    def detect_people(self, rgb: np.ndarray, most: int = 8) -> list[Roi]:
        """The landmark model's regions for every person the pose detector sees (up to ``most``),
        best-scoring first: weighted non-maximum suppression repeated on what the previous
        clusters left (the first is MediaPipe's one detection)."""
        height, width = rgb.shape[:2]
        centre, side, (pad_x, pad_y) = letterbox(width, height)
        tensor = warp_roi(rgb, centre, (side, side), 0.0, DETECTOR_SIZE, cv2.BORDER_CONSTANT)[:, :, :3]
        with torch.inference_mode(), intra_op_threads(self.threads):
            x = torch.from_numpy(tensor).float().mul_(2.0 / 255.0).sub_(1.0)[None]
            out = self._detector(x)
        boxes, keypoints, scores = decode_detections(
            out["Identity"].numpy(), out["Identity_1"].numpy(), self._anchors, self.min_detection_confidence
        )
        people = []
        while scores.size and len(people) < most:
            _, points, _ = first_weighted_detection(boxes, keypoints, scores)
            # DetectionLetterboxRemovalCalculator: from the padded square back to the image.
            points = (points - [pad_x, pad_y]) / [1.0 - 2.0 * pad_x, 1.0 - 2.0 * pad_y]
            people.append(roi_from_keypoints(points[0], points[1], width, height))
            rest = _iou(boxes[int(np.argmax(scores))], boxes) <= NMS_MIN_IOU  # the cluster just used
            boxes, keypoints, scores = boxes[rest], keypoints[rest], scores[rest]
        return people

    def landmarks_in_roi(self, rgb: np.ndarray, roi: Roi) -> PoseLandmarks | None:
        """The landmark model on ``roi``; None when its pose presence is not above the threshold."""
        height, width = rgb.shape[:2]
        centre = (roi.x_center * width, roi.y_center * height)
        size = (roi.width * width, roi.height * height)
        if not (size[0] > 0 and size[1] > 0 and np.all(np.isfinite([*centre, *size, roi.rotation]))):
            return None
        tensor = warp_roi(rgb, centre, size, roi.rotation, LANDMARK_SIZE, cv2.BORDER_REPLICATE)[:, :, :3]
        with torch.inference_mode(), intra_op_threads(self.threads):
            out = self._landmarker(torch.from_numpy(tensor).float().div_(255.0)[None])
        score = float(out["Identity_1"].reshape(-1)[0])
        if not score > self.min_presence:
            return None
        raw = out["Identity"].numpy().reshape(NUM_MODEL_LANDMARKS, 5).astype(np.float64)
        points = raw[:, :3] / LANDMARK_SIZE
        points[:, :2] = refine_from_heatmaps(points[:, :2], out["Identity_3"].numpy()[0])
        projected = project_from_roi(points, roi)
        return PoseLandmarks(
            landmarks=projected[:NUM_LANDMARKS],
            visibility=_sigmoid(raw[:NUM_LANDMARKS, 3]),
            presence=_sigmoid(raw[:NUM_LANDMARKS, 4]),
            auxiliary=projected[NUM_LANDMARKS : NUM_LANDMARKS + 2, :2],
            roi=roi,
            score=score,
        )

    def process(self, rgb: np.ndarray) -> PoseLandmarks | None:
        """Detection, region, landmarks: MediaPipe's ``Pose(static_image_mode=True).process``."""
        rgb = np.ascontiguousarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] not in (3, 4) or rgb.dtype != np.uint8:
            raise ValueError(f"expected an (H, W, 3) uint8 RGB (or RGBA) image, got {rgb.shape} {rgb.dtype}")
        roi = self.detect_person(rgb)
        return None if roi is None else self.landmarks_in_roi(rgb, roi)
