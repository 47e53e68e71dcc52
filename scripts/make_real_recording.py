"""Turns Pose2Sim's calibrated 4-camera demo capture into a ttl_drake recording with a 3D reference.

    python scripts/make_real_recording.py POSE2SIM_DEMO_FOLDER OUT_FOLDER [--frames N --start S]
        [--switch-every 0.3333] [--scale 1.0] [--order auto|1,2,3,4]

Input: Pose2Sim's ``Demo_MultiPerson`` folder (from the BSD-3-Clause ``pose2sim`` wheel):
``videos/cam01..cam04.mp4`` (synchronized, 60 fps, 1088x1920 portrait) and
``calibration/Calib.qca.txt`` (Qualisys). Output: a recording folder in the format of
``ttl_drake/localization/offline.py`` (camera.json, poses.csv v2, frames/%06d.jpg,
ground_truth.csv, SOURCE.md), plus ``detections.npz`` (the BlazePose cache) and
``reference.npz`` (the triangulated joints).

Steps:

1. Calibration, read as Pose2Sim's ``calibration.read_qca`` / ``calib_qca_fun`` read it:
   image size from ``fov_video`` (right - left + 1, bottom - top + 1); focal lengths, principal
   point and the distortion coefficients (k1, k2, p1, p2) divided by 64 (Qualisys' sub-pixel
   units); the ``transform`` (x, y, z in mm) is the camera centre in world, and world -> OpenCV
   camera is ``R_CW = Rx(pi) @ M`` with M the r11..r33 matrix read row by row (Pose2Sim's
   "by-column to by-line" transpose followed by ``world_to_camera_persp``'s transpose, then
   ``rotate_cam(ang_x=pi)``). Qualisys' world is z up (camera centres at z = 1.7-2.1 m; the
   triangulated people have their ankles lowest, their heads highest and stand at z ~ 0).
2. BlazePose (ttl_drake's port, ``BlazePoseFrameDetector`` in crop mode on windows) on every
   frame of every camera, several people per frame: the windows are the pose detector's regions
   for every person it sees (``BlazePose.detect_people``) and the previous frame's people's
   boxes; duplicate detections (box IoU > 0.5) are merged. 33 landmarks -> 14 joints with
   ``blazepose_to_joints``. Cached in ``detections.npz``.
3. Cross-view association and triangulation per frame: every assignment of one detection (or
   none) per camera with >= 2 cameras is triangulated on the torso (shoulders, hips; DLT on
   undistorted points) and scored by its RMS reprojection error; assignments are taken greedily,
   most cameras first then lowest error, while the error is under ``--assoc-px``. People are
   linked over frames by their 3D mid-hip (nearest, < 0.5 m per frame).
4. The reference person: the track present in the most frames with all 4 cameras, ties broken
   by the lowest median reprojection error (Pose2Sim's own single-person rule is "the person
   with the lowest reprojection error"). Checked: it is the real man on the treadmill (the CG
   woman and a real woman in the background are the other tracks).
5. Each joint of the reference person: DLT from every camera where it was detected with
   visibility >= 0.5, then views with reprojection error > ``--gate-px`` (15 px) are dropped
   and the joint re-solved (>= 2 views left, else NaN). Reference per frame: pelvis = mid-hip,
   centroid = mean of the 14 joints (frames missing a joint interpolate it in time for the
   centroid only); stature: see ``stature_estimate``.
6. A virtual moving camera: recording frame n is frame S + n of one camera, switching camera
   every ``--switch-every`` s in an order that sweeps around the subject (cameras sorted by
   azimuth about the subject's mean position); t = n / 60. Frames are undistorted
   (``cv2.undistort`` with the camera's own K kept as the frame's intrinsics), all at the common
   1088x1920 (times ``--scale``, intrinsics scaled with ``ttl_drake.camera.scale_intrinsics``).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from ttl_drake import skeleton as sk
from ttl_drake.camera import scale_intrinsics
from ttl_drake.perception.blazepose import BlazePose
from ttl_drake.perception.detector import (
    BlazePoseFrameDetector,
    blazepose_to_joints,
    landmark_box,
    square_window,
)

FPS = 60.0
MAX_PEOPLE = 4
VIS_MIN = 0.5
MAX_FILL = 6  # [frames] longest gap of a joint interpolated in time for the ground truth
TORSO = [sk.JOINT_INDEX[n] for n in ("right_shoulder", "left_shoulder", "right_hip", "left_hip")]
HIPS = [sk.JOINT_INDEX["right_hip"], sk.JOINT_INDEX["left_hip"]]


def log(*args):
    print(*args, flush=True)


# --- Calibration --------------------------------------------------------------------------------


@dataclass
class Camera:
    name: str
    size: tuple[int, int]  # (width, height)
    K: np.ndarray
    D: np.ndarray  # OpenCV k1, k2, p1, p2
    R_CW: np.ndarray  # world -> OpenCV/Drake camera frame
    p_WC: np.ndarray  # camera centre in world [m]

    @property
    def P(self) -> np.ndarray:
        return self.K @ np.hstack([self.R_CW, (-self.R_CW @ self.p_WC)[:, None]])

    def project(self, p_W: np.ndarray) -> np.ndarray:
        """Ideal pinhole (undistorted) pixels of (N, 3) world points."""
        p_C = (np.asarray(p_W, float) - self.p_WC) @ self.R_CW.T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = p_C[:, :2] / p_C[:, 2:3] @ self.K[:2, :2].T + self.K[:2, 2]
        uv[p_C[:, 2] <= 0] = np.nan
        return uv

    def distort(self, uv: np.ndarray) -> np.ndarray:
        """Ideal pinhole pixels -> distorted (raw image) pixels."""
        uv = np.asarray(uv, float)
        xy = (uv - self.K[:2, 2]) / np.diag(self.K)[:2]
        pts = np.column_stack([xy, np.ones(len(xy))])
        out, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.D)
        return out.reshape(-1, 2)

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """Distorted (detected) pixels -> ideal pinhole pixels with the same K."""
        uv = np.asarray(uv, float)
        out = np.full_like(uv, np.nan)
        ok = np.all(np.isfinite(uv), axis=1)
        if ok.any():
            pts = cv2.undistortPoints(uv[ok].reshape(-1, 1, 2), self.K, self.D, P=self.K)
            out[ok] = pts.reshape(-1, 2)
        return out


def read_qca(path: Path, distortion_units: float = 64.0) -> list[Camera]:
    """Cameras of a Qualisys .qca.txt as Pose2Sim reads it (see the module docstring), sorted by name."""
    root = ET.parse(path).getroot()
    cams = []
    Rx = np.diag([1.0, -1.0, -1.0])  # rotation by pi about x
    for tag in root.findall("cameras/camera"):
        fov = tag.find("fov_video")
        left, top = float(fov.get("left")), float(fov.get("top"))
        w = int(float(fov.get("right")) - left + 1)
        h = int(float(fov.get("bottom")) - top + 1)
        intrinsic = tag.find("intrinsic")

        def g(k, intrinsic=intrinsic):
            return float(intrinsic.get(k))

        K = np.array(
            [
                [g("focalLengthU") / 64, 0.0, g("centerPointU") / 64 - left],
                [0.0, g("focalLengthV") / 64, g("centerPointV") / 64 - top],
                [0.0, 0.0, 1.0],
            ]
        )
        D = np.array(
            [
                g(k)
                for k in (
                    "radialDistortion1",
                    "radialDistortion2",
                    "tangentalDistortion1",
                    "tangentalDistortion2",
                )
            ]
        )
        D = D / distortion_units
        t = tag.find("transform")
        M = np.array([[float(t.get(f"r{a}{b}")) for b in "123"] for a in "123"])
        p = np.array([float(t.get(k)) for k in "xyz"]) / 1000.0
        cams.append(Camera(tag.get("serial"), (w, h), K, D, Rx @ M, p))
    cams.sort(key=lambda c: c.name)
    return cams


# --- Detection ----------------------------------------------------------------------------------


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    lo, hi = np.maximum(a[:2], b[:2]), np.minimum(a[2:], b[2:])
    inter = np.prod(np.clip(hi - lo, 0, None))
    area = lambda x: np.prod(np.clip(x[2:] - x[:2], 0, None))  # noqa: E731
    return float(inter / max(area(a) + area(b) - inter, 1e-9))


class FrameDetections:
    """The people found in one frame: (box, mean visibility, PoseDetection), boxes deduplicated."""

    def __init__(self):
        self.found = []

    def add(self, d) -> bool:
        if d is None:
            return False
        box = landmark_box(d.landmarks)
        score = float(np.mean(d.visibility))
        dup = [k for k, (b, _, _) in enumerate(self.found) if _iou(b, box) > 0.5]
        if dup:
            if score > self.found[dup[0]][1]:
                self.found[dup[0]] = (box, score, d)
            return False
        self.found.append((box, score, d))
        return True


def detect_frame(rgb, detector, finder, previous) -> FrameDetections:
    """Every person BlazePose finds: the previous frame's people tracked by their regions
    (MediaPipe's video mode: the landmark model on the region, no face-based pose detector, so a
    person seen from behind is kept), then the pose detector's people, then again with the people
    found so far masked out (the detector and the landmark model report one person per window)."""
    h, w = rgb.shape[:2]
    out = FrameDetections()
    for box, region in previous:
        out.add(detector.detect(rgb, previous_box=box, previous_region=region))
    for _ in range(3):
        masked = rgb.copy() if out.found else rgb
        for b, _, _ in out.found:
            u0, v0 = np.clip(np.floor(b[:2]).astype(int), 0, [w, h])
            u1, v1 = np.clip(np.ceil(b[2:]).astype(int), 0, [w, h])
            masked[v0:v1, u0:u1] = 127
        new = 0
        for roi in finder.detect_people(masked, most=MAX_PEOPLE):
            side = max(roi.width * w, roi.height * h)
            window = square_window(np.array([roi.x_center * w, roi.y_center * h]), side)
            new += out.add(detector.detect_in_window(rgb, window))
        if not new or len(out.found) >= MAX_PEOPLE:
            break
    return out


def detect_video(video: Path, detector: BlazePoseFrameDetector, finder: BlazePose, n_frames: int):
    """All people BlazePose finds in each frame: landmarks (F, P, 33, 3), visibility (F, P, 33)."""
    lm = np.full((n_frames, MAX_PEOPLE, 33, 3), np.nan, np.float32)
    vis = np.zeros((n_frames, MAX_PEOPLE, 33), np.float32)
    cap = cv2.VideoCapture(str(video))
    previous = []
    for f in range(n_frames):
        ok, bgr = cap.read()
        if not ok:
            raise SystemExit(f"{video}: only {f} frames, expected {n_frames}")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        found = detect_frame(rgb, detector, finder, previous).found
        found.sort(key=lambda x: -x[1])
        found = found[:MAX_PEOPLE]
        for p, (_, _, d) in enumerate(found):
            lm[f, p], vis[f, p] = d.landmarks, d.visibility
        previous = [(b, d.region) for b, _, d in found]
        if f % 25 == 0:
            log(f"  {video.name} frame {f}/{n_frames}: {len(found)} people")
    return lm, vis


def prompted_video(video: Path, detector, prompts: dict, lm: np.ndarray, vis: np.ndarray) -> int:
    """Second pass: in each frame of ``prompts`` (frame -> [(box, region)], a person triangulated
    from the other cameras projected into this one), the landmark model on that region; a new
    person (no box IoU > 0.5 with this frame's) fills a free slot of lm, vis. Returns how many."""
    cap = cv2.VideoCapture(str(video))
    added = 0
    for f in range(lm.shape[0]):
        ok, bgr = cap.read()
        if not ok or f not in prompts:
            continue
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        have = FrameDetections()
        for p in range(MAX_PEOPLE):
            if np.all(np.isfinite(lm[f, p, :, :2])):
                have.found.append((landmark_box(lm[f, p]), 1.0, None))
        for box, region in prompts[f]:
            d = detector.detect(rgb, previous_box=box, previous_region=region)
            free = [p for p in range(MAX_PEOPLE) if not np.all(np.isfinite(lm[f, p, :, :2]))]
            if free and have.add(d):
                lm[f, free[0]], vis[f, free[0]] = d.landmarks, d.visibility
                added += 1
    return added


def projected_prompt(cam: Camera, joints: np.ndarray, size: tuple[int, int]):
    """A person's (14, 3) world joints seen by ``cam`` (distorted pixels) as a BlazePose box and
    region (hip centre and a scale point above it enclosing the body), or None if off-image."""
    ok = np.all(np.isfinite(joints), axis=1)
    if ok.sum() < 6:
        return None
    uv = cam.distort(cam.project(joints[ok]))
    if not np.all(np.isfinite(uv)):
        return None
    w, h = size
    box = np.concatenate([uv.min(0), uv.max(0)])
    centre = np.nanmean(cam.distort(cam.project(joints[HIPS])), axis=0)
    if not (0 <= centre[0] < w and 0 <= centre[1] < h):
        return None
    top = np.nanmean(cam.distort(cam.project(joints[[0, 2, 5]])), axis=0)  # crown, shoulders
    up = top - centre
    radius = 1.1 * np.max(np.linalg.norm(uv - centre, axis=1))
    scale_point = centre + up / max(np.linalg.norm(up), 1e-6) * radius
    region = np.concatenate([centre, scale_point]) + 0.5  # continuous pixel coordinates
    return box, region


def detections(demo: Path, out: Path, cams: list[Camera], n_frames: int, threads: int, assoc_px: float):
    cache = out / "detections.npz"
    if cache.exists():
        data = np.load(cache)
        if data["landmarks"].shape[:2] == (len(cams), n_frames):
            log(f"detections: cached in {cache}")
            return data["landmarks"], data["visibility"]
    detector = BlazePoseFrameDetector(mode="crop", threads=threads)
    finder = BlazePose(threads=threads)
    lms, viss = [], []
    log("detections, pass 1 (BlazePose on every frame of every camera):")
    for cam in cams:
        t0 = time.time()
        lm, vis = detect_video(demo / "videos" / f"{cam.name}.mp4", detector, finder, n_frames)
        log(f"  {cam.name}: {time.time() - t0:.0f} s")
        lms.append(lm)
        viss.append(vis)
    lm, vis = np.stack(lms), np.stack(viss)
    # Pass 2: people triangulated from >= 2 cameras, prompted where another camera missed them.
    uv, conf = to_joints(lm, vis, cams)
    prompts = [dict() for _ in cams]
    for f in range(n_frames):
        for choice, *_ in associate(cams, uv[:, f], conf[:, f], assoc_px):
            X = triangulate_person(cams, uv[:, f], conf[:, f], choice, gate=assoc_px)[0]
            for c, cam in enumerate(cams):
                if choice[c] < 0:
                    p = projected_prompt(cam, X, cam.size)
                    if p is not None:
                        prompts[c].setdefault(f, []).append(p)
    log("detections, pass 2 (people triangulated from the other cameras, prompted where missed):")
    for c, cam in enumerate(cams):
        n = sum(len(v) for v in prompts[c].values())
        added = prompted_video(demo / "videos" / f"{cam.name}.mp4", detector, prompts[c], lm[c], vis[c])
        log(f"  {cam.name}: {n} prompts, {added} people added")
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(cache, landmarks=lm, visibility=vis)
    log(f"detections: written to {cache}")
    return lm, vis


def to_joints(lm: np.ndarray, vis: np.ndarray, cams: list[Camera]):
    """(C, F, P, 14, 2) undistorted joint pixels and (C, F, P, 14) confidences (0: no person)."""
    C, F, P = lm.shape[:3]
    uv = np.full((C, F, P, sk.NUM_JOINTS, 2), np.nan)
    conf = np.zeros((C, F, P, sk.NUM_JOINTS))
    for c in range(C):
        for f in range(F):
            for p in range(P):
                if not np.all(np.isfinite(lm[c, f, p, :, :2])):
                    continue
                j, s = blazepose_to_joints(lm[c, f, p], vis[c, f, p])
                uv[c, f, p] = cams[c].undistort(j)
                conf[c, f, p] = s
    return uv, conf


# --- Triangulation -----------------------------------------------------------------------------


def dlt(Ps: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Linear triangulation of one point from (V, 3, 4) projections and (V, 2) pixels."""
    A = np.concatenate([uv[:, :1] * Ps[:, 2] - Ps[:, 0], uv[:, 1:2] * Ps[:, 2] - Ps[:, 1]])
    # Row scaling keeps the conditioning of pixel-scale equations reasonable.
    A = A / np.linalg.norm(A, axis=1, keepdims=True)
    X = np.linalg.svd(A)[2][-1]
    return X[:3] / X[3]


def reproject(cams, views, X):
    return np.array([cams[v].project(X[None])[0] for v in views])


def triangulate_gated(cams, uv: np.ndarray, ok: np.ndarray, gate: float):
    """One point from views ``ok`` (bool (C,)) of ``uv`` (C, 2): DLT, drop views reprojecting
    > gate px (the worst first), re-solve. Returns X (3,), used views (C,) bool, errors (C,)."""
    views = list(np.nonzero(ok)[0])
    Ps = np.stack([c.P for c in cams])
    while len(views) >= 2:
        X = dlt(Ps[views], uv[views])
        err = np.linalg.norm(reproject(cams, views, X) - uv[views], axis=1)
        if np.all(err <= gate):
            used = np.zeros(len(cams), bool)
            used[views] = True
            e = np.full(len(cams), np.nan)
            e[views] = err
            return X, used, e
        views.pop(int(np.argmax(err)))
    return np.full(3, np.nan), np.zeros(len(cams), bool), np.full(len(cams), np.nan)


def triangulate_person(cams, uv_f, conf_f, choice, gate: float):
    """The 14 joints of one person (``choice``: its detection per camera, -1: none), each by
    ``triangulate_gated`` from the cameras where it is visible (confidence >= VIS_MIN).

    A view whose right/left joints reproject better swapped (against the joints triangulated
    from the other views) is swapped first: BlazePose mixes the sides of a person seen from
    behind. Returns joints (14, 3), errors (14, C) [px] and the swapped views (C,) bool."""
    C = len(cams)
    uv_f = uv_f.copy()
    conf_f = conf_f.copy()
    swap_of = np.arange(sk.NUM_JOINTS)
    for r, l in MIRROR:
        swap_of[r], swap_of[l] = l, r

    def solve(views_ok):
        X = np.full((sk.NUM_JOINTS, 3), np.nan)
        E = np.full((sk.NUM_JOINTS, C), np.nan)
        for j in range(sk.NUM_JOINTS):
            pts = np.full((C, 2), np.nan)
            ok = np.zeros(C, bool)
            for c in range(C):
                if views_ok[c] and choice[c] >= 0 and conf_f[c, choice[c], j] >= VIS_MIN:
                    pts[c], ok[c] = uv_f[c, choice[c], j], True
            X[j], _, E[j] = triangulate_gated(cams, pts, ok, gate)
        return X, E

    swapped = np.zeros(C, bool)
    views = [c for c in range(C) if choice[c] >= 0]
    if len(views) >= 3:
        lateral = [j for pair in MIRROR for j in pair]
        for c in views:
            others = np.array([o != c for o in range(C)])
            X, _ = solve(others)
            proj = cams[c].project(X)
            mine = uv_f[c, choice[c]]
            good = conf_f[c, choice[c]] >= VIS_MIN
            straight = [
                np.linalg.norm(proj[j] - mine[j]) for j in lateral if good[j] and np.isfinite(proj[j, 0])
            ]
            crossed = [
                np.linalg.norm(proj[swap_of[j]] - mine[j])
                for j in lateral
                if good[j] and np.isfinite(proj[swap_of[j], 0])
            ]
            if len(straight) >= 4 and np.median(crossed) < 0.5 * np.median(straight):
                swapped[c] = True
        for c in np.nonzero(swapped)[0]:
            uv_f[c, choice[c]] = uv_f[c, choice[c]][swap_of]
            conf_f[c, choice[c]] = conf_f[c, choice[c]][swap_of]
    X, E = solve(np.ones(C, bool))
    return X, E, swapped


MIRROR = [(2, 5), (3, 6), (4, 7), (8, 11), (9, 12), (10, 13)]  # right/left joint pairs


def centre_points(uv: np.ndarray, conf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points of a detection that a left/right swap (BlazePose's usual mistake seen from behind)
    leaves in place: mid-shoulder, mid-hip, mid-knee, mid-ankle (not the face: from behind
    BlazePose guesses the nose and the crown estimate is front-calibrated). (4, 2), ok (4,)."""
    pts, ok = [], []
    for r, l in ((2, 5), (8, 11), (9, 12), (10, 13)):
        pts.append(0.5 * (uv[r] + uv[l]))
        ok.append(min(conf[r], conf[l]) >= VIS_MIN)
    return np.array(pts), np.array(ok)


def associate(cams, uv_f, conf_f, max_px: float, view_penalty: float = 8.0):
    """People of one frame: list of (choice per camera (-1: none), RMS px, mean point).

    Every assignment of one detection or none per camera (>= 2 cameras) is triangulated on the
    left/right-invariant ``centre_points`` and scored by RMS reprojection error plus
    ``view_penalty`` px per camera left out; assignments under ``max_px`` RMS are taken
    greedily, cheapest first, each detection used once."""
    C, P = uv_f.shape[:2]
    present = [[p for p in range(P) if conf_f[c, p].max() > 0] for c in range(C)]
    cp = {(c, p): centre_points(uv_f[c, p], conf_f[c, p]) for c in range(C) for p in present[c]}
    Ps = np.stack([c.P for c in cams])
    hyps = []
    for choice in itertools.product(*[[-1] + present[c] for c in range(C)]):
        views = [c for c in range(C) if choice[c] >= 0]
        if len(views) < 2:
            continue
        errs, Xs = [], np.full((4, 3), np.nan)
        for k in range(4):
            vv = [c for c in views if cp[c, choice[c]][1][k]]
            if len(vv) < 2:
                continue
            pts = np.array([cp[c, choice[c]][0][k] for c in vv])
            X = dlt(Ps[vv], pts)
            e = np.linalg.norm(reproject(cams, vv, X) - pts, axis=1)
            errs += list(e)
            Xs[k] = X
        if np.isfinite(Xs[:, 0]).sum() < 3:
            continue
        rms = float(np.sqrt(np.mean(np.square(errs))))
        if rms < max_px:
            hyps.append((rms + view_penalty * (C - len(views)), rms, choice, Xs))
    hyps.sort(key=lambda h: h[0])
    used = set()
    people = []
    for _, rms, choice, Xs in hyps:
        keys = {(c, p) for c, p in enumerate(choice) if p >= 0}
        if keys & used:
            continue
        used |= keys
        people.append((np.array(choice), rms, np.nanmean(Xs, axis=0), Xs))
    return people


def track_people(per_frame, base: float = 0.15, per_frame_step: float = 0.05, max_gap: int = 10):
    """Links each frame's people into tracks by the nearest 3D centre: a track last seen ``gap``
    frames ago may continue within ``base + per_frame_step * gap`` [m] (a person moves at most
    ~3 cm per 60 fps frame; the rest is triangulation noise). Returns a list of tracks, each a
    dict frame -> hypothesis (choice, rms, centre, centre points)."""
    tracks: list[dict] = []
    for f, people in enumerate(per_frame):
        taken = set()
        for hyp in sorted(people, key=lambda p: -np.sum(p[0] >= 0)):
            X = hyp[2]
            best, best_d = None, np.inf
            for k, tr in enumerate(tracks):
                last = max(tr)
                gap = f - last
                if k in taken or gap > max_gap:
                    continue
                d = np.linalg.norm(tr[last][2] - X)
                if d < base + per_frame_step * gap and d < best_d:
                    best, best_d = k, d
            if best is None:
                tracks.append({})
                best = len(tracks) - 1
            tracks[best][f] = hyp
            taken.add(best)
    return tracks


def merge_tracks(tracks, dist: float = 0.35, gap: int = 10):
    """Fragments of one person (the per-frame association may split a person into two partial
    camera sets, or lose them for a few frames) merged: tracks whose points are within ``dist``
    [m] (median over shared frames, or end to start across a gap of <= ``gap`` frames).
    Returns a list of persons, each a dict frame -> list of hypotheses."""
    persons = [{f: [h] for f, h in t.items()} for t in tracks]

    def close(a, b):
        shared = sorted(set(a) & set(b))
        if shared:
            d = [
                np.linalg.norm(np.mean([h[2] for h in a[f]], 0) - np.mean([h[2] for h in b[f]], 0))
                for f in shared
            ]
            return np.median(d) < dist
        first, second = (a, b) if max(a) < min(b) else (b, a)
        if min(second) - max(first) > gap:
            return False
        pa = np.mean([h[2] for h in first[max(first)]], 0)
        pb = np.mean([h[2] for h in second[min(second)]], 0)
        return np.linalg.norm(pa - pb) < dist

    merged = True
    while merged:
        merged = False
        for i, j in itertools.combinations(range(len(persons)), 2):
            if close(persons[i], persons[j]):
                for f, hs in persons[j].items():
                    persons[i].setdefault(f, []).extend(hs)
                persons.pop(j)
                merged = True
                break
    return persons


def select_detections(cams, uv, conf, person, max_frac: float = 0.2):
    """The detection of ``person`` in every camera and frame: its triangulated centre points
    (interpolated over frames it was not associated in) projected into each camera, and the
    detection whose centre points lie nearest (median, under ``max_frac`` of the detection's
    height). Returns choice (F, C), -1 where none."""
    C, F = uv.shape[:2]
    track = np.full((F, 4, 3), np.nan)
    for f, hs in person.items():
        best = min(hs, key=lambda h: (-np.sum(h[0] >= 0), h[1]))
        track[f] = best[3]
    t = np.arange(F)
    for k in range(4):
        for a in range(3):
            good = np.isfinite(track[:, k, a])
            if good.sum() >= 2:
                track[~good, k, a] = np.interp(t[~good], t[good], track[good, k, a])
    choice = np.full((F, C), -1)
    for f in range(F):
        for c in range(C):
            proj = cams[c].project(track[f])
            best, best_d = -1, np.inf
            for p in range(uv.shape[2]):
                if conf[c, f, p].max() == 0:
                    continue
                cp, ok = centre_points(uv[c, f, p], conf[c, f, p])
                ok &= np.isfinite(proj[:, 0])
                if ok.sum() < 2:
                    continue
                d = np.median(np.linalg.norm(cp[ok] - proj[ok], axis=1))
                good = uv[c, f, p][conf[c, f, p] >= VIS_MIN]
                tall = np.ptp(good[:, 1]) if len(good) >= 2 else 0.0
                if d < max_frac * tall and d < best_d:
                    best, best_d = p, d
            choice[f, c] = best
    return choice


def stature_estimate(joints: np.ndarray) -> dict:
    """Stature candidates from (F, 14, 3) world joints (z up).

    * ``upright``: the largest, over frames, of head (crown) z minus the lower ankle's z, divided
      by (1 - ANKLE_HEIGHT_FRACTION) (the chain ends at the ankles, the stature at the soles):
      exact only for a frame in which the subject stands straight; a lower bound otherwise.
    * ``chain``: the median over frames of crown -> mid-shoulder + mid-shoulder -> mid-hip +
      the mean thigh + shank lengths, over (1 - ANKLE_HEIGHT_FRACTION): pose independent but
      it sums a bent chain (the spine, the hip offsets) so it is an upper bound.
    """
    head = joints[:, sk.JOINT_INDEX["head"]]
    feet = joints[:, [sk.JOINT_INDEX["right_foot"], sk.JOINT_INDEX["left_foot"]]]
    span = head[:, 2] - np.min(feet[:, :, 2], axis=1)
    keep = 1.0 - sk.ANKLE_HEIGHT_FRACTION
    mh, ms = sk.mid_hip(joints), sk.mid_shoulder(joints)
    leg = lambda a, b: np.linalg.norm(joints[:, sk.JOINT_INDEX[a]] - joints[:, sk.JOINT_INDEX[b]], axis=1)  # noqa: E731
    legs = 0.5 * (leg("right_hip", "right_knee") + leg("left_hip", "left_knee")) + 0.5 * (
        leg("right_knee", "right_foot") + leg("left_knee", "left_foot")
    )
    chain = np.linalg.norm(head - ms, axis=1) + np.linalg.norm(ms - mh, axis=1) + legs
    return {
        "upright": float(np.nanmax(span) / keep),
        "upright_p90": float(np.nanpercentile(span, 90) / keep),
        "chain": float(np.nanmedian(chain) / keep),
        "head_minus_ankle_median": float(np.nanmedian(span)),
    }


# --- The virtual moving camera ------------------------------------------------------------------


def camera_order(cams: list[Camera], centre: np.ndarray) -> list[int]:
    """Cameras sorted by azimuth about ``centre`` (a sweep around the subject)."""
    az = [np.arctan2(*(c.p_WC[:2] - centre[:2])[::-1]) for c in cams]
    return list(np.argsort(az))


def write_recording(args, cams, ref, gt_rows, order):
    out = Path(args.out)
    frames_dir = out / "frames"
    frames_dir.mkdir(parents=True, exist_ok=True)
    for old in frames_dir.glob("*.jpg"):
        old.unlink()
    per_switch = max(int(round(args.switch_every * FPS)), 1)
    n = args.frames
    w0, h0 = cams[0].size
    w, h = int(round(w0 * args.scale)), int(round(h0 * args.scale))
    caps = [cv2.VideoCapture(str(Path(args.demo) / "videos" / f"{c.name}.mp4")) for c in cams]
    for cap in caps:
        cap.set(cv2.CAP_PROP_POS_FRAMES, args.start)
    rows, which, Ks = [], [], []
    for i in range(n):
        f = args.start + i
        c = order[(i // per_switch) % len(order)]
        images = [cap.read() for cap in caps]  # keep all streams in step
        ok, bgr = images[c]
        if not ok:
            raise SystemExit(f"{cams[c].name}: frame {f} unreadable")
        cam = cams[c]
        if cam.size != (w0, h0) or bgr.shape[1::-1] != (w0, h0):
            raise SystemExit(f"{cam.name}: size {bgr.shape[1::-1]} differs from {w0}x{h0}")
        img = cv2.undistort(bgr, cam.K, cam.D, None, cam.K)
        K = cam.K
        if args.scale != 1.0:
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
            K = scale_intrinsics(cam.K, w / w0, h / h0)
        cv2.imwrite(str(frames_dir / f"{i:06d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 92])
        X_WC = RigidTransform(RotationMatrix(cam.R_CW.T), cam.p_WC)
        q = X_WC.rotation().ToQuaternion()
        rows.append([i, i / FPS, *cam.p_WC, q.w(), q.x(), q.y(), q.z(), K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
        which.append(c)
        Ks.append(K)
    K0 = Ks[0]
    camera = {"width": w, "height": h, "fx": K0[0, 0], "fy": K0[1, 1], "cx": K0[0, 2], "cy": K0[1, 2]}
    (out / "camera.json").write_text(json.dumps(camera, indent=2) + "\n")
    with open(out / "poses.csv", "w") as fh:
        fh.write("frame,t,x,y,z,qw,qx,qy,qz,fx,fy,cx,cy\n")
        for r in rows:
            fh.write(f"{int(r[0])},{r[1]:.6f}," + ",".join(f"{v:.9g}" for v in r[2:]) + "\n")
    with open(out / "ground_truth.csv", "w") as fh:
        fh.write("t,x,y,z,height,cx,cy,cz\n")
        for i in range(n):
            row = gt_rows[args.start + i]
            if np.all(np.isfinite(row)):
                fh.write(f"{i / FPS:.6f}," + ",".join(f"{v:.6f}" for v in row) + "\n")
    return np.array(which), np.array(Ks)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("demo", help="Pose2Sim Demo_MultiPerson folder (videos/, calibration/Calib.qca.txt)")
    ap.add_argument("out", help="output recording folder")
    ap.add_argument("--frames", type=int, default=None, help="number of frames (default: all from --start)")
    ap.add_argument("--start", type=int, default=0, help="first source frame")
    ap.add_argument("--switch-every", type=float, default=1 / 3, help="camera switch period [s]")
    ap.add_argument("--scale", type=float, default=1.0, help="downscale factor of the written frames")
    ap.add_argument("--order", default="auto", help="camera order, e.g. 1,2,3,4 (default: by azimuth)")
    ap.add_argument("--gate-px", type=float, default=15.0, help="triangulation reprojection gate [px]")
    ap.add_argument("--assoc-px", type=float, default=40.0, help="cross-view association gate [px]")
    ap.add_argument("--threads", type=int, default=2, help="torch threads for BlazePose")
    ap.add_argument(
        "--detections", default=None, help="detections.npz to reuse (default: OUT/detections.npz)"
    )
    args = ap.parse_args(argv)
    demo, out = Path(args.demo), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cams = read_qca(demo / "calibration" / "Calib.qca.txt")
    log("cameras (world z up, metres):")
    for c in cams:
        axis = c.R_CW[2]
        log(
            f"  {c.name}: centre {np.round(c.p_WC, 3)}, optical axis {np.round(axis, 3)}, "
            f"f {c.K[0, 0]:.1f}/{c.K[1, 1]:.1f} px, c ({c.K[0, 2]:.1f}, {c.K[1, 2]:.1f}), "
            f"D {np.round(c.D, 6)}"
        )
    cap = cv2.VideoCapture(str(demo / "videos" / f"{cams[0].name}.mp4"))
    n_src = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.release()
    if args.detections:
        data = np.load(args.detections)
        lm, vis = data["landmarks"], data["visibility"]
        log(f"detections: from {args.detections}")
    else:
        lm, vis = detections(demo, out, cams, n_src, args.threads, args.assoc_px)
    uv, conf = to_joints(lm, vis, cams)
    C, F = uv.shape[:2]

    # Association, tracks, persons.
    per_frame = [associate(cams, uv[:, f], conf[:, f], args.assoc_px) for f in range(F)]
    persons = [p for p in merge_tracks(track_people(per_frame)) if len(p) >= 5]
    log(f"people (associated in >= 5 frames): {len(persons)}")
    summary = []
    for k, person in enumerate(persons):
        full = sum(len({c for h in hs for c in np.nonzero(h[0] >= 0)[0]}) == C for hs in person.values())
        four = [h[1] for hs in person.values() for h in hs if np.all(h[0] >= 0)]
        rms = [h[1] for hs in person.values() for h in hs]
        X = np.array([h[2] for hs in person.values() for h in hs])
        summary.append((full, -float(np.median(four)) if four else -np.inf, k))
        log(
            f"  person {k}: frames {min(person)}-{max(person)} ({len(person)}), seen by all {C} cameras in "
            f"{full}, RMS median {np.median(rms):.1f} px (with all {C} cameras: "
            f"{np.median(four) if four else float('nan'):.1f} px), mean centre {np.round(X.mean(0), 2)}"
        )
    ref_k = max(summary)[2]
    choice_fc = select_detections(cams, uv, conf, persons[ref_k])
    ref_track = {f: (choice_fc[f], None, None) for f in range(F) if np.sum(choice_fc[f] >= 0) >= 2}
    log(
        f"reference person: person {ref_k} (the most frames seen consistently by all {C} cameras, then the "
        f"lowest {C}-camera RMS); detections selected by projection: "
        + ", ".join(f"{cams[c].name} {np.sum(choice_fc[:, c] >= 0)}" for c in range(C))
        + f" of {F} frames"
    )

    # Per-joint gated triangulation of the reference person.
    joints = np.full((F, sk.NUM_JOINTS, 3), np.nan)
    errors = np.full((F, sk.NUM_JOINTS, C), np.nan)
    nviews = np.zeros((F, sk.NUM_JOINTS), int)
    dropped = swaps = 0
    for f, (choice, _, _) in ref_track.items():
        joints[f], errors[f], swapped = triangulate_person(cams, uv[:, f], conf[:, f], choice, args.gate_px)
        nviews[f] = np.isfinite(errors[f]).sum(axis=1)
        swaps += swapped.sum()
        for c in range(C):
            if choice[c] >= 0:
                dropped += int(np.sum(conf[c, f, choice[c]] >= VIS_MIN)) - int(
                    np.isfinite(errors[f, :, c]).sum()
                )
    log(f"reference person: {len(ref_track)} frames; views with left/right swapped back: {swaps}")
    # A joint no 2 views agree on within the gate is retried with twice the gate (e.g. an arm
    # BlazePose places loosely in every view); those joints are counted, their errors reported.
    loose = 0
    for f, (choice, _, _) in ref_track.items():
        missing = ~np.isfinite(joints[f, :, 0])
        if missing.any():
            X, E, _ = triangulate_person(cams, uv[:, f], conf[:, f], choice, 2 * args.gate_px)
            redo = missing & np.isfinite(X[:, 0])
            joints[f, redo], errors[f, redo] = X[redo], E[redo]
            nviews[f, redo] = np.isfinite(E[redo]).sum(axis=1)
            loose += int(redo.sum())
    log(f"joints triangulated only with the {2 * args.gate_px:.0f} px gate: {loose}")
    e = errors[np.isfinite(errors)]
    log(
        f"triangulation: {np.isfinite(joints[..., 0]).sum()} joint-frames of {F * sk.NUM_JOINTS}; "
        f"reprojection error median {np.median(e):.2f} px, mean {e.mean():.2f}, "
        f"p90 {np.percentile(e, 90):.2f}, "
        f"max {e.max():.2f}; views dropped by the {args.gate_px:.0f} px gate: {dropped}; "
        f"views per joint: mean {nviews[nviews > 0].mean():.2f}"
    )
    for j, name in enumerate(sk.JOINT_NAMES):
        ej = errors[:, j][np.isfinite(errors[:, j])]
        if ej.size:
            log(
                f"  {name:15s} median {np.median(ej):5.2f} px  p90 {np.percentile(ej, 90):5.2f}  "
                f"frames {np.isfinite(joints[:, j, 0]).sum()}"
            )
    z = joints[..., 2]
    log(
        f"heights (z, median over frames): head {np.nanmedian(z[:, 0]):.3f}, "
        f"hips {np.nanmedian(z[:, HIPS]):.3f}, feet {np.nanmedian(z[:, [10, 13]]):.3f}, "
        f"lowest foot {np.nanmin(z[:, [10, 13]]):.3f} m"
    )
    st = stature_estimate(joints)
    log("stature: " + ", ".join(f"{k} {v:.3f}" for k, v in st.items()) + " m")
    height = st["chain"]

    # A joint missing (gated out) in a few frames is interpolated in time over gaps of at most
    # MAX_FILL frames; frames still missing a joint get no ground-truth row.
    filled = joints.copy()
    t = np.arange(F)
    for j in range(sk.NUM_JOINTS):
        good = np.isfinite(joints[:, j, 0])
        if good.sum() < 2:
            continue
        idx = np.nonzero(good)[0]
        for f in np.nonzero(~good)[0]:
            before, after = idx[idx < f], idx[idx > f]
            if before.size and after.size and after[0] - before[-1] - 1 <= MAX_FILL:
                for a in range(3):
                    filled[f, j, a] = np.interp(f, t[good], joints[good, j, a])
    pelvis = sk.mid_hip(filled)
    centroid = filled.mean(axis=1)
    gt_rows = np.column_stack([pelvis, np.full(F, height), centroid])
    known = np.all(np.isfinite(gt_rows), axis=1)
    log(
        f"ground truth: {known.sum()} of {F} frames (joints interpolated over gaps <= {MAX_FILL} frames: "
        f"{int(np.isfinite(filled[..., 0]).sum() - np.isfinite(joints[..., 0]).sum())} joint-frames; "
        f"height = the chain stature {height:.3f} m)"
    )
    np.savez_compressed(
        out / "reference.npz",
        joints=joints,
        filled=filled,
        errors=errors,
        nviews=nviews,
        height=height,
        **{f"stature_{k}": v for k, v in st.items()},
    )

    # Virtual camera.
    centre = np.nanmean(pelvis, axis=0)
    if args.order == "auto":
        order = camera_order(cams, centre)
    else:
        order = [int(s) - 1 for s in args.order.split(",")]
    if args.frames is None:
        args.frames = F - args.start
    if args.start < 0 or args.start + args.frames > F or args.frames < 2:
        raise SystemExit(f"--start {args.start} --frames {args.frames} outside 0..{F}")
    log("camera order: " + " -> ".join(cams[c].name for c in order))
    for a, b in zip(order, order[1:] + order[:1], strict=False):
        d = np.linalg.norm(cams[a].p_WC - cams[b].p_WC)
        va, vb = cams[a].p_WC[:2] - centre[:2], cams[b].p_WC[:2] - centre[:2]
        ang = np.degrees(np.arccos(np.dot(va, vb) / np.linalg.norm(va) / np.linalg.norm(vb)))
        log(f"  {cams[a].name} -> {cams[b].name}: baseline {d:.2f} m, {ang:.0f} deg about the subject")
    which, Ks = write_recording(args, cams, joints, gt_rows, order)
    log(f"wrote {args.frames} frames to {out} (cameras used: {sorted({cams[c].name for c in which})})")

    # Sanity: the triangulated pelvis projected into each written frame vs the detected mid-hip.
    s = args.scale
    errs = []
    for i in range(args.frames):
        f, c = args.start + i, which[i]
        if not np.all(np.isfinite(pelvis[f])):
            continue
        cam = cams[c]
        p_C = cam.R_CW @ (pelvis[f] - cam.p_WC)
        px = Ks[i][:2, :2] @ (p_C[:2] / p_C[2]) + Ks[i][:2, 2]
        choice = ref_track.get(f, (np.full(C, -1),))[0]
        if choice[c] < 0:
            continue
        det = 0.5 * (uv[c, f, choice[c], HIPS[0]] + uv[c, f, choice[c], HIPS[1]])
        det = scale_intrinsics(np.eye(3), Ks[i][0, 0] / cam.K[0, 0], Ks[i][1, 1] / cam.K[1, 1]) @ [*det, 1]
        errs.append(np.linalg.norm(px - det[:2]) / s)
    errs = np.array(errs)
    if errs.size:
        log(
            f"check: triangulated pelvis projected with poses.csv vs detected mid-hip in {errs.size} frames: "
            f"median {np.median(errs):.1f} px, max {errs.max():.1f} px (full-size pixels)"
        )
    write_source(out, args, cams, order, st, e, ref_k)
    return 0


def write_source(out, args, cams, order, st, e, ref_k):
    text = f"""# Real recording from Pose2Sim's Demo_MultiPerson

* Origin: the `pose2sim` 0.10.49 wheel (https://github.com/perfanalytics/pose2sim),
  `Pose2Sim/Demo_MultiPerson`: 4 synchronized 60 fps 1088x1920 videos (cam01-cam04) and the
  Qualisys calibration `calibration/Calib.qca.txt`. Licence: BSD-3-Clause (Pose2Sim,
  (c) David Pagnon and contributors); the recording is a derived work under the same licence.
* Made by `scripts/make_real_recording.py {args.demo} {args.out} --start {args.start} --frames {args.frames}
  --switch-every {args.switch_every:.4f} --scale {args.scale}` (see its docstring for every step).
* Virtual moving camera: frame n is source frame {args.start} + n of one camera, switching every
  {args.switch_every:.4f} s in the order {" -> ".join(cams[c].name for c in order)} (azimuth around the
  subject); t = n / 60 s. Frames undistorted with that camera's own K kept (poses.csv v2 carries
  each frame's fx, fy, cx, cy); camera.json's intrinsics are the first frame's.
* World: Qualisys' (z up, metres, the floor at z ~ 0). Camera frame: Drake's (+z optical axis,
  +x right, +y down).
* Reference (ground_truth.csv): BlazePose (ttl_drake's detector) in all 4 views, undistorted, each
  joint triangulated by DLT from the views where it is visible (visibility >= 0.5), views
  reprojecting > {args.gate_px:.0f} px dropped and re-solved. Reprojection error of the used views:
  median {np.median(e):.2f} px, p90 {np.percentile(e, 90):.2f} px. pelvis = mid-hip; centroid = mean
  of the 14 joints;
  height = {st["chain"]:.3f} m: the "chain" stature, median over frames of crown -> mid-shoulder +
  mid-shoulder -> mid-hip + thigh + shank, over (1 - 0.039) (skeleton.ANKLE_HEIGHT_FRACTION: the
  chain ends at the ankles). It does not depend on the pose, nor on where BlazePose puts the hip
  joints along the chain; the crown is BlazePose's estimate. The subject walks and lunges on a
  treadmill and never stands straight: the largest crown-to-lower-ankle span gives only a lower
  bound, {st["upright"]:.3f} m. Joints gated out in <= 6 consecutive frames are interpolated in time;
  frames still missing a joint have no ground-truth row. This is a BlazePose-derived reference,
  not marker mocap: expect a few cm of error in it.
* Scene: the floor is at z ~ 0 (the other, CG, woman's ankles triangulate at z ~ 0.07 m); the man
  walks on a treadmill whose belt is ~ 0.09 m above the floor (his supporting ankle at z ~ 0.16 m).
* The person rule: every cross-view association is tracked in 3D; the reference is the track seen
  by all 4 cameras in the most frames, ties broken by the lowest median torso reprojection error
  (track {ref_k}). It is the real man on the treadmill (checked visually); the other people are a CG
  woman and a real woman in the background.
"""
    (out / "SOURCE.md").write_text(text)


if __name__ == "__main__":
    sys.exit(main())
