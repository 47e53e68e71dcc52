"""Reproduces the paper's Table II: subject-oriented tracking at the paper's three motion speeds.

Paper setup: model height 1.8 m, vmax 1.5 m/s, amax 1.0 m/s^2, viewpoint 3.5 m in front of the
subject. Each run launches the drone 3.5 m in front of the subject, initializes (sideways
manoeuvre), switches to tracking, and films for the rest of the run. ASDV is the average speed of
the desired viewpoint; the tracking error is the distance between the camera and the desired
viewpoint (both as the paper defines them), averaged over the tracking phase after it settles.

On the paper's terms: the paper's CMU motions (walking, Tai Chi, dancing) had ASDVs of 0.11 /
0.47 / 1.04 m/s. Our motions are CMU clips (subject 02's walk, held out from the lifter's
training; a salsa of the ACRNN set for both the slow and the fast dance: no Tai Chi clip is
shipped), and each one's speed factor is chosen *before* any simulation so that the speed of
its *true* desired viewpoint (3.5 m in front of the true pelvis, facing the true body heading
filtered as the mapper does) is within 3 % of the paper's ASDV (``true_asdv``, bisection on the
factor). The table prints that true ASDV, the ASDV of the desired viewpoints the system computed
(Eq. 9 from its estimate of the subject; localization noise inflates it, the subject filter
smooths it), the tracking error against them (the requests themselves lead them by the mapper's
lookahead and are not the paper's desired viewpoint), and what a viewer sees: the
subject's offset from the image centre (% of the image height) and its apparent size against the
size when tracking started.

    python scripts/reproduce_table2.py [--duration 40] [--detector projected|blazepose]
        [--raw-fixes] [--moving-goal] [--lookahead 0.6] [--intercept 0.5 1 2] [--no-follower]
        [--out runs/table2] [--dance-clips CORPUS/acrnn_*.npz] [--address auto]
        [--workers N]

The paper's dance clip is not named; ``--dance-clips`` adds any converted clips (e.g. the fetched
corpus's ACRNN salsas and Indian dances) as more dance rows, each at the paper's dance ASDV, and
prints their median.

The three simulations run on Ray (ttl_drake.sweeps; OUT/trials.csv holds one row per motion and
settings, and a rerun only runs what it does not hold).
"""

import argparse
import functools
import json
import math
import tempfile
from pathlib import Path

import numpy as np

PAPER = {"walk": (0.11, 0.12), "slow dance (Tai Chi stand-in)": (0.47, 0.39), "dance": (1.04, 0.53)}
TARGET = {"walk": 0.08, "slow dance (Tai Chi stand-in)": 0.26, "dance": 0.35}
# Each motion as a function of its speed factor k: the clip's playback and the path scale together
# (a walk's cadence with its ground speed, a dance's steps with its turning).
WALK_CLIP = "cmu02_01"


@functools.cache
def _walk_clip_speed() -> float:
    """The walk clip's own pelvis speed [m/s]: playback at k / it keeps the feet from sliding."""
    from ttl_drake.motion.clips import load_clip, root_speed

    return root_speed(load_clip(WALK_CLIP))


DANCE_CLIP = "acrnn_salsa_01"


def base_motion(motion: str) -> str:
    """The Table II row a motion belongs to: "dance @ <clip.npz>" (``--dance-clips``) is a dance."""
    return "dance" if motion.startswith("dance @ ") else motion


def motion_label(motion: str) -> str:
    return f"dance {Path(motion.split(' @ ', 1)[1]).stem}" if " @ " in motion else motion


def motion_text(motion: str, k: float) -> str:
    if motion == "walk":
        return (
            f"clip: {WALK_CLIP}\n  speed: {max(k / _walk_clip_speed(), 0.05):.4f}\n"
            f"  path: !WalkPath {{waypoints: [[0, 0], [40, 0]], speed: {k:.4f}}}"
        )
    if motion == "slow dance (Tai Chi stand-in)":
        return (
            f"clip: acrnn_salsa_01\n  speed: {0.5 * k:.4f}\n  path: !Turning {{yaw_rate_deg: {4.0 * k:.4f}}}"
        )
    clip = motion.split(" @ ", 1)[1] if " @ " in motion else DANCE_CLIP
    playback, turning = min(1.0 * k, 5.0), 9.0 * k
    return f"clip: {clip}\n  speed: {playback:.4f}\n  path: !Turning {{yaw_rate_deg: {turning:.4f}}}"


TRACK_AT = 8.0
SETTLE = 4.0
VIEW_DISTANCE = 3.5
V_MAX, A_MAX = 1.5, 1.0  # the paper's limits


@functools.cache
def true_desired_path(
    motion: str, k: float, duration: float, heading_time_constant: float = 1.2
) -> tuple[np.ndarray, np.ndarray]:
    """Times and positions of the true desired viewpoint over the tracking phase: 3.5 m in front
    of the true pelvis, facing the true body heading low-passed as the mapper's heading filter."""
    from ttl_drake import skeleton as sk
    from ttl_drake.motion.human_motion import HumanMotion
    from ttl_drake.scenario import LoadScenario

    subject = LoadScenario(data=scenario_text(motion, k, duration, "projected")).subject
    human = HumanMotion(subject)
    dt = 1.0 / 30.0
    times = np.arange(TRACK_AT + SETTLE, duration, dt)
    heading, views = None, []
    for t in times:
        joints = human.joints_at(t)
        h = sk.body_facing_heading(joints)
        if heading is None:
            heading = h
        heading += (1 - math.exp(-dt / heading_time_constant)) * math.remainder(h - heading, 2 * math.pi)
        views.append(
            sk.mid_hip(joints) + VIEW_DISTANCE * np.array([math.cos(heading), math.sin(heading), 0.0])
        )
    return times, np.array(views)


def true_asdv(motion: str, k: float, duration: float) -> float:
    """Average speed of the true desired viewpoint (``true_desired_path``) [m/s]."""
    times, views = true_desired_path(motion, k, duration)
    return float(np.linalg.norm(np.diff(views, axis=0), axis=1).sum() / (times[-1] - times[0]))


def tracking_floor(times: np.ndarray, desired: np.ndarray) -> float:
    """The smallest mean tracking error [m] any flight within the paper's limits could reach on
    this desired path, knowing all of it in advance (``tracking_bound``)."""
    from ttl_drake.planning.tracking_bound import best_possible_tracking

    return float(np.mean(best_possible_tracking(times, desired, V_MAX, A_MAX)))


def causal_reference(times: np.ndarray, desired: np.ndarray) -> float:
    """The mean tracking error [m] of the best saturated PD follower that knows the desired
    viewpoint only up to now, with no delay, within the paper's limits (``tracking_bound``)."""
    from ttl_drake.planning.tracking_bound import best_causal_reference

    return float(np.mean(best_causal_reference(times, desired, V_MAX, A_MAX)[0]))


def speed_factor(motion: str, duration: float, tolerance: float = 0.03) -> tuple[float, float]:
    """The factor k whose true ASDV is within ``tolerance`` of the paper's (bisection in log k)."""
    goal = PAPER[base_motion(motion)][0]
    lo, hi = 0.05, 5.0
    for _ in range(30):
        k = math.sqrt(lo * hi)
        asdv = true_asdv(motion, k, duration)
        if abs(asdv / goal - 1) <= tolerance:
            break
        lo, hi = (k, hi) if asdv < goal else (lo, k)
    return k, asdv


def scenario_text(
    motion: str,
    k: float,
    duration: float,
    detector: str,
    subject_filter: bool = True,
    moving_goal: bool = False,
    lookahead: float = 0.6,
    intercept: str = "",
    follower: bool = True,
) -> str:
    """The scenario of one motion; ``intercept``: the planner's intercept horizons [s], space
    separated ("" for the limits' own timing)."""
    horizons = "[" + ", ".join(intercept.split()) + "]"
    det = (
        "!ProjectedDetector {noise_px: 1.0}" if detector == "projected" else "!BlazePoseDetector {mode: crop}"
    )
    res = "{width: 640, height: 360, processing_width: 304, processing_height: 176, fps: 10}"
    return f"""
duration: {duration}
camera: {res}
subject:
  height: 1.8
  {motion_text(motion, k)}
perception: {{detector: {det}}}
localization: {{nav_noise_std: 0.02, subject_filter: {str(subject_filter).lower()}}}
budget: {{preset: paper}}
flight: !ThroughTheLens
  start_distance: 3.5
  max_speed: {V_MAX}
  max_acceleration: {A_MAX}
  min_distance: 2.0
  tracking_moving_goal: {str(moving_goal).lower()}
  tracking_intercept_horizons: {horizons}
  tracking_follower: {str(follower).lower()}
  tracking_lookahead: {lookahead}
  commands: [!Track {{at: {TRACK_AT}}}]
output: {{video: false}}
"""


def table2_trial(config: dict, context=None) -> dict:
    """One motion's simulation (a sweep trial: ``ttl_drake.sweeps``); the metrics of ``run``."""
    keys = ("motion", "speed_factor", "duration", "detector", "subject_filter", "moving_goal", "lookahead")
    keys += ("intercept", "follower")
    return run(tuple(config[key] for key in keys))[1]


def run(args):
    motion, k, duration, detector, subject_filter, moving_goal, lookahead, intercept, follower = args
    from ttl_drake.geometry import rotation_z
    from ttl_drake.scenario import LoadScenario
    from ttl_drake.simulate import run_simulation

    scenario = LoadScenario(
        data=scenario_text(
            motion, k, duration, detector, subject_filter, moving_goal, lookahead, intercept, follower
        )
    )
    with tempfile.TemporaryDirectory() as out:
        summary = run_simulation(scenario, out, progress=False)
        s = dict(np.load(Path(out) / "signals.npz"))
    # The desired viewpoint (the paper's: Eq. 9 from the estimated subject at each update, not the
    # request, which leads it by the mapper's lookahead) at each log time, and the camera position.
    t_map, desired, modes = s["mapper_state_t"], s["mapper_state_target_W"], s["mapper_state_mode"]
    t, state = s["vehicle_state_t"], s["vehicle_state"]
    track_start = t_map[np.nonzero(modes == "tracking")[0][0]] if np.any(modes == "tracking") else np.inf
    phase = (t_map >= track_start + SETTLE) & np.all(np.isfinite(desired), axis=1)
    idx = np.clip(np.searchsorted(t, t_map[phase]), 0, len(t) - 1)
    # The camera (the gimbal's pivot, which the desired viewpoint places): the airframe plus the
    # mount offset turned by the heading (level flight, as the mapper converts them).
    mount = np.asarray(scenario.gimbal.mount_offset, float)
    camera = state[idx, 0:3] + np.array([rotation_z(yaw) @ mount for yaw in state[idx, 5]]).reshape(-1, 3)
    error = np.linalg.norm(camera - desired[phase], axis=1)
    steps = np.diff(desired[phase], axis=0)
    asdv = (
        np.linalg.norm(steps, axis=1).sum() / max(t_map[phase][-1] - t_map[phase][0], 1e-9)
        if phase.sum() > 1
        else np.nan
    )
    pelvis = s["subject_position_W"][idx]
    distance = np.linalg.norm(camera - pelvis, axis=1)
    # What a viewer sees: the true skeleton's centre in the image, and its apparent size (inverse
    # distance) against the size in the first second of tracking, when the user framed the shot.
    frames = s["frame_t"] >= track_start + SETTLE
    uv = s["ground_truth_pixels"][frames]
    centre_offset = np.linalg.norm(uv.mean(axis=1) - [320.0, 180.0], axis=1) / 360.0
    framed = (t >= track_start) & (t < track_start + 1.0)
    d_all = np.linalg.norm(state[:, 0:3] - s["subject_position_W"], axis=1)
    d0 = float(np.median(d_all[framed])) if framed.any() else float("nan")
    size_error = np.abs(d0 / distance - 1.0)
    return motion, {
        "speed_factor": k,
        "asdv_mps": float(asdv),
        "tracking_error_m": float(np.mean(error)) if len(error) else float("nan"),
        "tracking_error_median_m": float(np.median(error)) if len(error) else float("nan"),
        # The same desired path followed by the best flight within the limits (hindsight).
        "tracking_floor_m": tracking_floor(t_map[phase], desired[phase])
        if phase.sum() > 2 and np.ptp(t_map[phase]) > 1.0
        else float("nan"),
        "causal_reference_m": causal_reference(t_map[phase], desired[phase])
        if phase.sum() > 2
        else float("nan"),
        "camera_subject_distance_m": float(np.mean(distance)) if len(distance) else float("nan"),
        "image_centre_offset_median_pct": 100 * float(np.median(centre_offset)) if len(uv) else float("nan"),
        "apparent_size_error_median_pct": 100 * float(np.median(size_error))
        if len(size_error)
        else float("nan"),
        "localization_error_median_m": (summary["localization"].get("position_error_m") or {}).get("median"),
        "height_estimate_m": summary["localization"].get("height_estimate_m"),
        "requests": summary["planning"]["requests"],
        "infeasible": len(summary["planning"]["infeasible"]),
    }


def plot_dances(dances: dict[str, dict], path: Path) -> None:
    """Each dance's tracking error against its causal reference (own path) and its floor: how far
    the system is from what knowing the present (or the future) allows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted(dances.items(), key=lambda item: item[1]["causal_reference_m"])
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(max(6.0, 0.28 * len(rows) + 2.0), 4.0))
    ax.bar(x, [r["tracking_error_m"] for _, r in rows], color="tab:red", label="system")
    ax.plot(x, [r["causal_reference_m"] for _, r in rows], "ko", label="causal reference (no delay)")
    floors = [r["tracking_floor_m"] for _, r in rows]
    ax.plot(x, floors, "k_", markersize=12, label="floor (knows the future)")
    ax.axhline(TARGET["dance"], color="tab:green", linestyle="--", label=f"target {TARGET['dance']:.2f} m")
    ax.axhline(PAPER["dance"][1], color="tab:blue", linestyle=":", label=f"paper {PAPER['dance'][1]:.2f} m")
    ax.set_xticks(x, [motion_label(m).removeprefix("dance ") for m, _ in rows], rotation=90, fontsize=7)
    ax.set_ylabel("mean tracking error [m]")
    ax.set_title("Table II dances at the paper's ASDV (1.04 m/s), sorted by the causal reference")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--duration", type=float, default=40.0)
    parser.add_argument("--detector", choices=("projected", "blazepose"), default="projected")
    parser.add_argument("--out", default="runs/table2")
    parser.add_argument(
        "--raw-fixes",
        action="store_true",
        help="use the localizer's raw fixes (no subject filter), as the paper",
    )
    parser.add_argument(
        "--moving-goal",
        action="store_true",
        help="tracking plans pass their request at the viewpoint's velocity (default: end at rest there)",
    )
    parser.add_argument("--lookahead", type=float, default=0.6, help="the requests' lead [s]")
    parser.add_argument(
        "--intercept",
        type=float,
        nargs="*",
        default=[],
        help="tracking plans reach their request in the shortest feasible of these horizons [s], e.g. 0.5 1 2"
        " (implies --moving-goal; default: the limits' own timing)",
    )
    parser.add_argument(
        "--dance-clips",
        nargs="*",
        default=[],
        metavar="CLIP.npz",
        help="more dances, each a row at the paper's dance ASDV (clips converted by import_mocap.py, e.g."
        " the ACRNN salsas and Indian dances of the fetched corpus): the paper's dance clip is not known",
    )
    parser.add_argument(
        "--no-follower",
        dest="follower",
        action="store_false",
        help="tracking plans without the follower timing (FollowerTiming, the default): the limits' timing",
    )
    parser.add_argument("--address", default=None, help="a Ray cluster (e.g. auto)")
    parser.add_argument("--workers", type=int, default=None)
    args = parser.parse_args()
    from ttl_drake.sweeps import run_sweep

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print("choosing each motion's speed so its true ASDV is the paper's ...", flush=True)
    for clip in args.dance_clips:
        if not Path(clip).is_file():
            raise SystemExit(f"--dance-clips: no clip file {clip}")
    motions = [*PAPER, *(f"dance @ {Path(clip).resolve()}" for clip in args.dance_clips)]
    factors = {}
    for motion in motions:
        factors[motion] = speed_factor(motion, args.duration)
        print(
            f"  {motion_label(motion)}: speed factor {factors[motion][0]:.3f},"
            f" true ASDV {factors[motion][1]:.3f} m/s",
            flush=True,
        )
    configs = [
        {
            "motion": m,
            "speed_factor": factors[m][0],
            "duration": args.duration,
            "detector": args.detector,
            "subject_filter": not args.raw_fixes,
            "moving_goal": args.moving_goal,
            "lookahead": args.lookahead,
            "intercept": " ".join(f"{h:g}" for h in args.intercept),
            "follower": args.follower,
        }
        for m in motions
    ]
    print(f"{len(configs)} simulations of {args.duration:g} s ...", flush=True)
    rows = run_sweep(
        "reproduce_table2:table2_trial",
        configs,
        out / "trials.csv",
        paths=[Path(__file__).parent],
        address=args.address,
        workers=args.workers,
        desc="simulations",
    )
    for r in rows:
        if r["error"]:
            raise SystemExit(f"{r['motion']}: the simulation failed: {r['error']} (rerun to retry)")
    results = {r["motion"]: r for r in rows}
    for motion, (k, asdv) in factors.items():
        results[motion]["true_asdv_mps"] = asdv
        true_path = true_desired_path(motion, k, args.duration)
        results[motion]["true_path_floor_m"] = tracking_floor(*true_path)
        results[motion]["true_path_causal_reference_m"] = causal_reference(*true_path)
        speeds = np.linalg.norm(np.gradient(true_path[1], true_path[0], axis=0), axis=1)
        results[motion]["true_path_time_over_vmax_pct"] = 100 * float(np.mean(speeds > V_MAX))
    filtered = "raw fixes (paper)" if args.raw_fixes else "subject filter"
    moving = args.moving_goal or args.intercept or args.follower
    filtered += ", moving goal" if moving else ", plans end at rest"
    filtered += f", lookahead {args.lookahead:g} s"
    if args.follower:
        filtered += ", follower timing"
    if args.intercept:
        filtered += ", intercept in " + " / ".join(f"{h:g}" for h in args.intercept) + " s"
    print(
        f"\nTable II: subject-oriented tracking (3.5 m frontal view, vmax 1.5 m/s, amax 1.0 m/s^2, 1.8 m; "
        f"{args.detector} detector, {filtered})"
    )
    print(
        f"{'motion':30s} {'ASDV true':>9s} {'asked':>6s} {'error':>6s} {'target':>6s} {'paper':>6s} |"
        f" {'floor':>5s} {'true':>5s} | {'causal':>6s} {'true':>5s} {'>vmax':>5s} | {'centre off':>10s}"
        f" {'size err':>8s}"
    )
    for motion in motions:
        r = results[motion]
        paper_asdv, paper_error = PAPER[base_motion(motion)]
        print(
            f"{motion_label(motion)[:30]:30s} {r['true_asdv_mps']:9.2f} {r['asdv_mps']:6.2f} "
            f"{r['tracking_error_m']:6.2f} {TARGET[base_motion(motion)]:6.2f} {paper_error:6.2f} | "
            f"{r['tracking_floor_m']:5.2f} {r['true_path_floor_m']:5.2f} | "
            f"{r['causal_reference_m']:6.2f} {r['true_path_causal_reference_m']:5.2f} "
            f"{r['true_path_time_over_vmax_pct']:4.0f}% | "
            f"{r['image_centre_offset_median_pct']:9.1f}% "
            f"{r['apparent_size_error_median_pct']:7.1f}%"
        )
    # The shipped salsa is also one of the corpus's: count it once.
    dance_rows = {m: results[m] for m in motions if m.startswith("dance @ ")} or {"dance": results["dance"]}
    dances = list(dance_rows.values())
    if len(dances) > 1:
        plot_dances(dance_rows, out / "dances.png")
        med = {
            key: float(np.median([r[key] for r in dances]))
            for key in ("tracking_error_m", "causal_reference_m")
        }
        print(
            f"{len(dances)} dances: median error {med['tracking_error_m']:.2f} m, median causal reference"
            f" {med['causal_reference_m']:.2f} m (own path); under the 0.35 m target:"
            f" {sum(r['tracking_error_m'] <= 0.35 for r in dances)}"
        )
    print("(paper ASDV: " + ", ".join(f"{m} {a:.2f}" for m, (a, _) in PAPER.items()) + " m/s)")
    print(
        "(floor: the smallest mean error any flight within vmax/amax could reach, knowing the whole path in"
        " advance, on the desired path the system computed; true: on the true desired path)"
    )
    print(
        "(causal: the best saturated PD follower within vmax/amax knowing the desired viewpoint up to now,"
        " with no delay: what knowing only the present allows; >vmax: share of the time the true desired"
        " viewpoint moves faster than vmax)"
    )
    (out / "table2.json").write_text(
        json.dumps(
            {"detector": args.detector, "subject_filter": not args.raw_fixes, "results": results}, indent=2
        )
    )
    print(f"\n(details: {out}/table2.json" + (f", {out}/dances.png)" if len(dances) > 1 else ")"))


if __name__ == "__main__":
    main()
