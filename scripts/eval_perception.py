"""Evaluates the 2D skeleton detector on rendered mannequin frames (paper Sec. V).

The simulated drone hovers at 3, 5, 7, 9 and 11 m from the subject at several azimuths around it
(2 m up, the gimbal aimed at the skeleton's centre every frame, as ``GimbalAimAtPoint`` does),
the subject plays a few motion clips, and ``SkeletonDetector2D`` runs in both input modes on a
short sequence per view at the detector's period (so crop mode tracks from frame to frame).
Printed per distance and mode, beside the targets:

* detection rate (frames with ``person_found``); targets: >= 95 % at 3-7 m, >= 80 % at 7-11 m
  in crop mode;
* median pixel error of the observed joints against the ground-truth joints projected with the
  camera intrinsics, in full-resolution 1280x720 pixels (target <= 3 px);
* the same error as a share of the subject's height in the image (BlazePose's joints differ from
  the mannequin's by a roughly constant share of the body, so pixels grow as the drone nears);
* share of frames with left and right swapped (the swapped labelling fits better);
* runtime per frame of the detector system (target <= 40 ms; the paper's TX2: 218.47 ms).

Usage::

    /work/venv/bin/python scripts/eval_perception.py [--quick] [--out runs/eval_perception]
    /work/venv/bin/python scripts/eval_perception.py --calibrate-crown

Writes ``results.json`` and ``frames.png`` (a few frames, detected skeleton in red, ground truth
in green) to ``--out``. ``--calibrate-crown`` fits ``detector.CROWN_FACTOR`` instead.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.sensors import ImageRgba8U

from ttl_drake import skeleton as sk
from ttl_drake.camera import intrinsic_matrix, project_points
from ttl_drake.diagrams import MakeSimDiagram
from ttl_drake.perception.detector import (
    BLAZEPOSE,
    BlazePoseFrameDetector,
    SkeletonDetector2D,
    blazepose_to_joints,
    crop_window_around,
)
from ttl_drake.recording import draw_skeleton
from ttl_drake.scenario import LoadScenario
from ttl_drake.world.gimbal import look_angles, pivot_position
from ttl_drake.world.scene import camera_info

DISTANCES = (3.0, 5.0, 7.0, 9.0, 11.0)
MODES = ("downscale", "crop")
TARGET_RATE_NEAR, TARGET_RATE_FAR_CROP = 0.95, 0.80
TARGET_ERROR_PX, TARGET_RUNTIME_S, PAPER_RUNTIME_S = 3.0, 0.040, 0.21847
# Our joint index -> the joint with the other side's name (for the left/right swap check).
MIRROR = [
    sk.JOINT_INDEX[n.replace("left", "@").replace("right", "left").replace("@", "right")]
    for n in sk.JOINT_NAMES
]


class MannequinCamera:
    """Renders the sim's gimbal camera from a chosen hover point, without simulating the flight.

    Sets the quadrotor's state and the gimbal's angles in the sim diagram's Context directly and
    evaluates the vehicle block's ``color_image`` and ``X_WC``; the subject's joints come from
    ``human_motion`` at the Context's time.
    """

    def __init__(self, clip: str, width: int = 1280, height: int = 720, altitude: float = 2.0):
        scenario = LoadScenario()
        scenario.camera.width, scenario.camera.height = width, height
        scenario.subject.clip = clip
        self.scenario, self.altitude = scenario, altitude
        self.sim = MakeSimDiagram(scenario)
        self.context = self.sim.diagram.CreateDefaultContext()
        self.vehicle = self.sim.diagram.GetSubsystemByName("vehicle")
        self.vehicle_context = self.vehicle.GetMyContextFromRoot(self.context)
        self.plant = self.vehicle.GetSubsystemByName("quadrotor")
        self.gimbal = self.vehicle.GetSubsystemByName("gimbal")
        self.human = self.sim.diagram.GetSubsystemByName("human_motion")
        self.K = intrinsic_matrix(camera_info(scenario.camera))

    def hover_state(self, t: float, distance: float, azimuth_deg: float) -> np.ndarray:
        """Quadrotor state hovering ``distance`` (horizontal) from the subject's centre at time t,
        at ``azimuth_deg`` from the way the subject faces, nose toward the subject."""
        joints = self.human.joints_at(t)
        centre = joints.mean(axis=0)
        a = sk.facing_heading(joints) + np.radians(azimuth_deg)
        x = np.zeros(12)
        x[0:3] = [centre[0] + distance * np.cos(a), centre[1] + distance * np.sin(a), self.altitude]
        x[5] = a + np.pi
        return x

    def render(self, t: float, vehicle_state: np.ndarray, aim=True):
        """(rgba image copy, X_WC, ground-truth joints (14, 3), their pixels (14, 2)) at time t."""
        self.context.SetTime(t)
        joints = self.human.joints_at(t)
        self.plant.GetMyMutableContextFromRoot(self.context).SetContinuousState(vehicle_state)
        pivot = pivot_position(vehicle_state, self.scenario.gimbal.mount_offset)
        angles = look_angles(pivot, joints.mean(axis=0)) if aim else aim_away(vehicle_state)
        self.gimbal.GetMyMutableContextFromRoot(self.context).SetDiscreteState(np.array(angles))
        image = self.vehicle.GetOutputPort("color_image").Eval(self.vehicle_context)
        X_WC = self.vehicle.GetOutputPort("X_WC").Eval(self.vehicle_context)
        uv, _ = project_points(self.K, X_WC, joints)
        copy = ImageRgba8U(image.width(), image.height())
        copy.mutable_data[:] = image.data  # Eval returns a reference into the cache
        return copy, X_WC, joints, uv


def aim_away(vehicle_state: np.ndarray) -> tuple[float, float]:
    """Gimbal angles that look away from the subject, up into the sky."""
    return float(vehicle_state[5] + np.pi), np.radians(25.0)


def joint_errors(uv: np.ndarray, gt: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """Pixel distances of the observed joints to the ground truth."""
    return np.linalg.norm(uv[observed] - gt[observed], axis=1)


def swapped(uv: np.ndarray, gt: np.ndarray, observed: np.ndarray) -> bool | None:
    """True when the left/right-mirrored labelling fits the ground truth better, judged on the
    observed left/right joints whose true positions lie apart (>= 8 % of the subject's height:
    in a side view the two sides overlap and either labelling fits); None when none qualifies."""
    separation = np.linalg.norm(gt - gt[MIRROR], axis=1)
    paired = (np.array(MIRROR) != np.arange(sk.NUM_JOINTS)) & observed & observed[MIRROR]
    usable = paired & (separation >= 0.08 * np.ptp(gt[:, 1]))
    if not usable.any():
        return None
    direct = np.linalg.norm(uv - gt, axis=1)[usable]
    mirrored = np.linalg.norm(uv[MIRROR] - gt, axis=1)[usable]
    return bool(np.median(mirrored) < np.median(direct))


def evaluate(args) -> dict:
    detectors = {mode: SkeletonDetector2D(args.period, mode=mode, track=not args.no_track) for mode in MODES}
    records = {
        (d, m): {"found": [], "errors": [], "relative": [], "swaps": []} for d in DISTANCES for m in MODES
    }
    # Crop mode, per view: offsets (F, 14, 2) in shares of the image height, observed, swapped.
    sequences = []
    gallery = []
    start = time.perf_counter()
    for clip in args.clips:
        camera = MannequinCamera(clip)
        for distance in DISTANCES:
            for azimuth in args.azimuths:
                t0 = float(args.start_time + 0.37 * azimuth / 360.0)
                hover = camera.hover_state(t0, distance, azimuth)
                frames = [camera.render(t0 + k * args.period, hover) for k in range(args.frames)]
                for mode, dut in detectors.items():
                    context = dut.CreateDefaultContext()
                    simulator = Simulator(dut, context)
                    port = dut.GetInputPort("color_image")
                    sequence = {"offsets": [], "observed": [], "swapped": []}
                    for k, (image, _, _, gt) in enumerate(frames):
                        port.FixValue(context, image)
                        simulator.AdvanceTo((k + 0.5) * args.period)
                        skeleton = dut.GetOutputPort("joints_2d").Eval(context)
                        rec = records[(distance, mode)]
                        rec["found"].append(skeleton.person_found)
                        if skeleton.person_found:
                            errors = joint_errors(skeleton.uv, gt, skeleton.observed)
                            rec["errors"].extend(errors)
                            rec["relative"].extend(errors / np.ptp(gt[:, 1]))
                            swap = swapped(skeleton.uv, gt, skeleton.observed)
                            if swap is not None:
                                rec["swaps"].append(swap)
                            # Offsets against the labelling that fits (a swap is counted apart).
                            fit = skeleton.uv[MIRROR] if swap else skeleton.uv
                            sequence["offsets"].append((fit - gt) / np.ptp(gt[:, 1]))
                            sequence["observed"].append(
                                skeleton.observed[MIRROR] if swap else skeleton.observed
                            )
                            sequence["swapped"].append(bool(swap))
                        if mode == "crop" and k == args.frames - 1 and sequence["offsets"]:
                            sequences.append({key: np.array(v) for key, v in sequence.items()})
                        if mode == "crop" and k == args.frames - 1 and azimuth == args.azimuths[0]:
                            gallery.append((f"{clip} {distance:.0f} m", frames[k][0], gt, skeleton))
        print(f"  {clip}: done ({time.perf_counter() - start:.0f} s)", flush=True)
    runtimes = {mode: np.array(dut.runtime_seconds) for mode, dut in detectors.items()}
    return {"records": records, "runtimes": runtimes, "gallery": gallery, "sequences": sequences}


def detector_error_model(sequences: list[dict]) -> dict:
    """BlazePose's errors on the rendered mannequin (crop mode) as the lifter's training noise
    (``train_lifter.NoiseModel``): per joint, the spread of the per-view mean offset (a bias that
    holds over a window) and of the frame-to-frame residual, in shares of the subject's image
    height; the share of frames with left and right swapped; the share of joints not observed."""
    means = np.array(
        [np.nanmean(np.where(s["observed"][..., None], s["offsets"], np.nan), axis=0) for s in sequences]
    )
    residual = np.concatenate(
        [
            np.where(s["observed"][..., None], s["offsets"], np.nan) - m
            for s, m in zip(sequences, means, strict=True)
        ]
    )
    # A per-joint offset common to every view (image u right, v down), e.g. BlazePose's hips
    # sitting higher than the mannequin's hip joints; the rest of the per-view means is the bias
    # spread (it changes with the view, so it is drawn per window).
    common = np.nanmean(means, axis=0)  # (14, 2)
    bias = np.sqrt(np.nanmean((means - common) ** 2, axis=(0, 2)))  # per joint, rms over views and axes
    jitter = np.sqrt(np.nanmean(residual**2, axis=(0, 2)))
    observed = np.concatenate([s["observed"] for s in sequences])
    return {
        "joints": list(sk.JOINT_NAMES),
        "mean_share": [[round(float(v), 5) for v in row] for row in common],
        "bias_share": [round(float(v), 5) for v in bias],
        "jitter_share": [round(float(v), 5) for v in jitter],
        "swap_probability": round(float(np.mean(np.concatenate([s["swapped"] for s in sequences]))), 4),
        "dropout": round(float(1 - observed.mean()), 4),
        "views": len(sequences),
        "frames": int(observed.shape[0]),
    }


def report(results: dict, out: Path) -> dict:
    rows = []
    print()
    print("distance  mode        frames  detected  target   median err [px]  target   of height  swapped")
    for (distance, mode), rec in results["records"].items():
        n = len(rec["found"])
        rate = float(np.mean(rec["found"])) if n else float("nan")
        err = float(np.median(rec["errors"])) if rec["errors"] else float("nan")
        swaps = float(np.mean(rec["swaps"])) if rec["swaps"] else float("nan")
        relative = float(np.median(rec["relative"])) if rec["relative"] else float("nan")
        if distance <= 7.0:
            target = TARGET_RATE_NEAR
        elif mode == "crop":
            target = TARGET_RATE_FAR_CROP
        else:
            target = None
        ok_rate = "" if target is None else ("ok" if rate >= target else "MISS")
        ok_err = "ok" if err <= TARGET_ERROR_PX else "MISS"
        target_text = "   -   " if target is None else f">={target:.0%} {ok_rate:4s}"
        print(
            f"{distance:5.0f} m  {mode:10s} {n:6d}   {rate:6.1%}  {target_text}  {err:8.2f}"
            f"          <={TARGET_ERROR_PX:.0f} {ok_err:4s} {relative:7.2%}   {swaps:6.1%}"
        )
        rows.append(
            dict(
                distance=distance,
                mode=mode,
                frames=n,
                detection_rate=rate,
                median_error_px=err,
                median_error_of_height=relative,
                swapped_rate=swaps,
                target_rate=target,
            )
        )
    print()
    runtime_rows = {}
    for mode, r in results["runtimes"].items():
        med, p90 = float(np.median(r)), float(np.percentile(r, 90))
        ok = "ok" if med <= TARGET_RUNTIME_S else "MISS"
        print(
            f"runtime {mode:10s} median {1e3 * med:6.1f} ms  p90 {1e3 * p90:6.1f} ms  "
            f"(target <= {1e3 * TARGET_RUNTIME_S:.0f} ms {ok}; paper TX2 {1e3 * PAPER_RUNTIME_S:.2f} ms)"
        )
        runtime_rows[mode] = dict(median_s=med, p90_s=p90, frames=len(r))
    out.mkdir(parents=True, exist_ok=True)
    summary = {"rows": rows, "runtime": runtime_rows}
    (out / "results.json").write_text(json.dumps(summary, indent=2))
    save_gallery(results["gallery"], out / "frames.png")
    print(f"\nwrote {out / 'results.json'} and {out / 'frames.png'}")
    return summary


def save_gallery(gallery, filename: Path, tile: int = 320, per_row: int = 5) -> None:
    """Tiles cropped around the subject: detected (red) and ground-truth (green) skeletons."""
    tiles = []
    for title, image, gt, skeleton in gallery[: 2 * per_row]:
        bgr = cv2.cvtColor(image.data, cv2.COLOR_RGBA2BGR)
        lo, hi = np.nanmin(gt, axis=0), np.nanmax(gt, axis=0)
        side = int(1.3 * max(hi - lo)) + 20
        u0, v0 = (0.5 * (lo + hi)).astype(int) - side // 2
        pad = cv2.copyMakeBorder(bgr, side, side, side, side, cv2.BORDER_CONSTANT)
        crop = pad[v0 + side : v0 + 2 * side, u0 + side : u0 + 2 * side]
        crop = cv2.resize(crop, (tile, tile), interpolation=cv2.INTER_LINEAR)
        scale = tile / side

        def to_tile(uv, u0=u0, v0=v0, scale=scale):
            return (uv + 0.5 - np.array([u0, v0])) * scale - 0.5

        draw_skeleton(crop, to_tile(gt), (60, 220, 60), 2)
        if skeleton.person_found:
            draw_skeleton(crop, to_tile(skeleton.uv), (40, 40, 230), 2)
        cv2.putText(crop, title, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 2)
        tiles.append(crop)
    if not tiles:
        return
    tiles += [np.zeros_like(tiles[0])] * (-len(tiles) % per_row)
    rows = [np.hstack(tiles[i : i + per_row]) for i in range(0, len(tiles), per_row)]
    cv2.imwrite(str(filename), np.vstack(rows))


def calibrate_crown(args) -> None:
    """Fits CROWN_FACTOR: crown = (eyes + ears) / 2 + k (eyes - mouth), least squares along the
    face's up axis (eyes, ears, mouth: midpoints of the left and right landmarks).

    BlazePose runs on a crop around the ground-truth box (the crop mode's steady state) for views
    where the face is visible (azimuth within 90 deg of the front), at 3-7 m.
    """
    detector = BlazePoseFrameDetector("crop")
    num, den, residuals, errors = 0.0, 0.0, [], []
    samples = []
    for clip in args.clips:
        camera = MannequinCamera(clip)
        for distance in (3.0, 5.0, 7.0):
            for azimuth in (-80.0, -50.0, -25.0, 0.0, 25.0, 50.0, 80.0, 180.0):
                for t in (0.3, 1.1, 1.9):
                    image, _, _, gt = camera.render(t, camera.hover_state(t, distance, azimuth))
                    lo, hi = gt.min(axis=0), gt.max(axis=0)
                    d = detector.detect_in_window(
                        image.data[:, :, :3], crop_window_around(np.r_[lo, hi], 0.25)
                    )
                    if d is None:
                        continue
                    p = d.landmarks[:, :2]
                    eyes = 0.5 * (p[BLAZEPOSE["left_eye"]] + p[BLAZEPOSE["right_eye"]])
                    ears = 0.5 * (p[BLAZEPOSE["left_ear"]] + p[BLAZEPOSE["right_ear"]])
                    mouth = 0.5 * (p[BLAZEPOSE["mouth_left"]] + p[BLAZEPOSE["mouth_right"]])
                    up = eyes - mouth
                    crown = sk.joint(gt, "head")
                    if abs(azimuth) <= 90:
                        num += float((crown - 0.5 * (eyes + ears)) @ up)
                        den += float(up @ up)
                    samples.append((azimuth, d, crown, gt))
    k = num / den
    for azimuth, d, crown, _ in samples:
        uv, _ = blazepose_to_joints(d.landmarks, d.visibility, crown_factor=k)
        (errors if abs(azimuth) <= 90 else residuals).append(np.linalg.norm(uv[0] - crown))
    print(f"CROWN_FACTOR fit: {k:.3f} from {len(errors)} frontal/side frames")
    print(
        f"crown error with it: median {np.median(errors):.2f} px (front/side), "
        f"{np.median(residuals):.2f} px (back views, not used in the fit)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="a small subset (one clip, 2 azimuths)")
    parser.add_argument("--out", type=Path, default=Path("runs/eval_perception"))
    parser.add_argument("--period", type=float, default=0.1, help="detector period [s]")
    parser.add_argument(
        "--no-track", action="store_true", help="detect every frame from scratch (no region tracking)"
    )
    parser.add_argument("--calibrate-crown", action="store_true")
    parser.add_argument(
        "--error-model", type=Path, help="also write the measured 2D error model (for train_lifter) here"
    )
    args = parser.parse_args()
    args.start_time = 0.5
    if args.quick:
        args.clips, args.azimuths, args.frames = ["dance_b"], [0.0, 120.0], 4
    else:
        args.clips = ["dance_b", "walk", "punch"]
        args.azimuths = [0.0, 60.0, 120.0, 180.0, 240.0, 300.0]
        args.frames = 8
    if args.calibrate_crown:
        args.clips = ["dance_b", "walk", "punch", "kick", "dance_a"]
        calibrate_crown(args)
        return
    print(f"clips {args.clips}, azimuths {args.azimuths}, {args.frames} frames per view, 1280x720")
    results = evaluate(args)
    report(results, args.out)
    if args.error_model:
        model = detector_error_model(results["sequences"])
        model["measured_by"] = (
            f"scripts/eval_perception.py: clips {args.clips}, azimuths {args.azimuths}, "
            f"distances {list(DISTANCES)} m"
        )
        args.error_model.write_text(json.dumps(model, indent=1))
        print(f"2D error model -> {args.error_model}: {model}")


if __name__ == "__main__":
    main()
