"""Reproduces the paper's Table II: subject-oriented tracking on a slow, a medium and a fast motion.

Paper setup: model height 1.8 m, vmax 1.5 m/s, amax 1.0 m/s^2, viewpoint 3.5 m in front of the
subject. Each run launches the drone 3.5 m in front of the subject, initializes (sideways
manoeuvre), switches to tracking, and films for the rest of the run. ASDV is the average speed of
the desired viewpoint; the tracking error is the distance between the camera and the desired
viewpoint (both as the paper defines them), averaged over the tracking phase after it settles.
Our clips stand in for the paper's CMU clips (walk, Tai Chi, dance): a slow walk along a path,
a slow dance turning in place (the slow upper-body motion of Tai Chi), and a dance turning fast.

    python scripts/reproduce_table2.py [--duration 40] [--detector projected|blazepose] [--out runs/table2]
"""

import argparse
import json
import os
import tempfile
from multiprocessing import Pool
from pathlib import Path

import numpy as np

PAPER = {"walk": (0.11, 0.12), "medium (Tai Chi stand-in)": (0.47, 0.39), "dance": (1.04, 0.53)}
TARGET = {"walk": 0.08, "medium (Tai Chi stand-in)": 0.26, "dance": 0.35}
MOTIONS = {
    "walk": (
        "clip: walk\n  speed: 0.14\n"
        "  path: !WalkPath {waypoints: [[0, 0], [6, 0], [6, 6], [0, 6]], speed: 0.15, closed: true}"
    ),
    "medium (Tai Chi stand-in)": "clip: dance_b\n  speed: 0.4\n  path: !Turning {yaw_rate_deg: 6}",
    "dance": "clip: dance_a\n  path: !Turning {yaw_rate_deg: 12}",
}
TRACK_AT = 8.0
SETTLE = 4.0


def scenario_text(motion: str, duration: float, detector: str) -> str:
    det = (
        "!ProjectedDetector {noise_px: 1.0}" if detector == "projected" else "!BlazePoseDetector {mode: crop}"
    )
    res = "{width: 640, height: 360, processing_width: 304, processing_height: 176, fps: 10}"
    return f"""
duration: {duration}
camera: {res}
subject:
  height: 1.8
  {MOTIONS[motion]}
perception: {{detector: {det}}}
localization: {{nav_noise_std: 0.02}}
budget: {{preset: paper}}
flight: !ThroughTheLens
  start_distance: 3.5
  max_speed: 1.5
  max_acceleration: 1.0
  min_distance: 2.0
  commands: [!Track {{at: {TRACK_AT}}}]
output: {{video: false}}
"""


def run(args):
    motion, duration, detector = args
    import torch

    torch.set_num_threads(1)
    from ttl_drake.scenario import LoadScenario
    from ttl_drake.simulate import run_simulation

    with tempfile.TemporaryDirectory() as out:
        summary = run_simulation(
            LoadScenario(data=scenario_text(motion, duration, detector)), out, progress=False
        )
        s = dict(np.load(Path(out) / "signals.npz"))
    # Desired viewpoint (the mapper's, as requested) at each log time, and the camera position.
    t_map, desired, modes = s["mapper_state_t"], s["mapper_state_desired_W"], s["mapper_state_mode"]
    t, state = s["vehicle_state_t"], s["vehicle_state"]
    track_start = t_map[np.nonzero(modes == "tracking")[0][0]] if np.any(modes == "tracking") else np.inf
    phase = t_map >= track_start + SETTLE
    idx = np.clip(np.searchsorted(t, t_map[phase]), 0, len(t) - 1)
    camera = state[idx, 0:3]  # the airframe; the gimbal pivot is 10 cm from it
    error = np.linalg.norm(camera - desired[phase], axis=1)
    steps = np.diff(desired[phase], axis=0)
    asdv = (
        np.linalg.norm(steps, axis=1).sum() / max(t_map[phase][-1] - t_map[phase][0], 1e-9)
        if phase.sum() > 1
        else np.nan
    )
    pelvis = s["subject_position_W"][idx]
    distance = np.linalg.norm(camera - pelvis, axis=1)
    return motion, {
        "asdv_mps": float(asdv),
        "tracking_error_m": float(np.mean(error)) if len(error) else float("nan"),
        "tracking_error_median_m": float(np.median(error)) if len(error) else float("nan"),
        "camera_subject_distance_m": float(np.mean(distance)) if len(distance) else float("nan"),
        "localization_error_median_m": (summary["localization"].get("position_error_m") or {}).get("median"),
        "height_estimate_m": summary["localization"].get("height_estimate_m"),
        "requests": summary["planning"]["requests"],
        "infeasible": len(summary["planning"]["infeasible"]),
    }


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--duration", type=float, default=40.0)
    parser.add_argument("--detector", choices=("projected", "blazepose"), default="projected")
    parser.add_argument("--out", default="runs/table2")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(m, args.duration, args.detector) for m in MOTIONS]
    print(f"running {len(jobs)} simulations of {args.duration:g} s on {os.cpu_count()} cores ...", flush=True)
    with Pool(min(len(jobs), os.cpu_count())) as pool:
        results = dict(pool.imap_unordered(run, jobs))
    print("\nTable II: subject-oriented tracking (3.5 m frontal view, vmax 1.5 m/s, amax 1.0 m/s^2, 1.8 m)")
    print(
        f"{'motion':28s} {'ASDV':>6s} {'error':>7s} {'target':>7s} | {'paper ASDV':>10s} {'paper error':>11s}"
    )
    for motion in MOTIONS:
        r = results[motion]
        paper_asdv, paper_error = PAPER[motion]
        print(
            f"{motion:28s} {r['asdv_mps']:6.2f} {r['tracking_error_m']:7.3f} {TARGET[motion]:7.2f} | "
            f"{paper_asdv:10.2f} {paper_error:11.2f}"
        )
    (out / "table2.json").write_text(json.dumps({"detector": args.detector, "results": results}, indent=2))
    print(f"\n(details: {out}/table2.json)")


if __name__ == "__main__":
    main()
