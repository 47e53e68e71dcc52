"""The ``ttl-drake`` command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ttl_drake.scenario import DEFAULT_SCENARIO, LoadScenario, ScenarioError, ScriptedOrbit


def _simulate(args) -> int:
    scenario = LoadScenario(args.scenario)
    if args.duration is not None:
        if args.duration <= 0:
            raise ScenarioError(f"--duration must be positive, got {args.duration}")
        scenario.duration = args.duration
    if args.ui and isinstance(scenario.flight, ScriptedOrbit):
        print(
            f"ttl-drake: --ui needs a scenario whose flight is !ThroughTheLens; "
            f"{args.scenario or DEFAULT_SCENARIO} flies a !ScriptedOrbit, which takes no commands "
            "(try diagrams/ui_demo.yaml)",
            file=sys.stderr,
        )
        return 2
    from ttl_drake.simulate import default_run_folder, run_simulation

    out = Path(args.out) if args.out else default_run_folder()
    meshcat = None
    if args.meshcat:
        from pydrake.geometry import Meshcat

        meshcat = Meshcat()
        print(f"Meshcat: {meshcat.web_url()}")
    ui = None
    if args.ui:
        ui = _start_ui(scenario, args, out)
        if ui is None:
            return 2
    print(f"Simulating {args.scenario or DEFAULT_SCENARIO} for {scenario.duration:g} s -> {out}/", flush=True)
    try:
        summary = run_simulation(
            scenario, out, meshcat=meshcat, progress=not args.quiet, realtime=ui is not None, user_commands=ui
        )
    finally:
        if ui is not None:
            ui.close()
    print(
        json.dumps({k: summary[k] for k in ("real_time_factor", "render_ms_per_frame", "tracking_error_m")})
    )
    print(f"Wrote {out}/: camera.mp4, signals.npz, flight.png, summary.json, diagram.dot")
    return 0


def _start_ui(scenario, args, out: Path, **kwargs):
    """The browser UI on ``args.host``:``args.port`` (None, with the reason on stderr, if it cannot
    listen there); prints its URL (with the access token off loopback)."""
    import torch

    # Real time on 2 shared cores: torch's second thread makes each lift ~100x slower
    # (spin-waiting for a busy core) instead of faster.
    torch.set_num_threads(1)
    # The page's server threads wait for the GIL while the simulation holds it: hand it over
    # every millisecond (default 5 ms) so a click reaches the UI's queue within a few ms.
    sys.setswitchinterval(0.001)
    from ttl_drake.ui import MakeThroughTheLensUI

    try:
        ui = MakeThroughTheLensUI(scenario, host=args.host, port=args.port, log_folder=out, **kwargs)
    except OSError as e:
        print(f"ttl-drake: cannot serve the UI on {args.host}:{args.port}: {e}", file=sys.stderr)
        return None
    print(f"Through-the-lens UI: {ui.url}", flush=True)
    if ui.token:
        print("  (not on loopback: the page and every command need the access token in that URL)", flush=True)
    return ui


def _localize(args) -> int:
    from ttl_drake.localization.offline import LocalizeRecording, RecordingError

    if (args.log is None) == (args.recording is None):
        print(
            "ttl-drake localize: give a RECORDING folder, or --log with --video, --camera, --time-offset",
            file=sys.stderr,
        )
        return 2
    recording = args.recording
    try:
        if args.log is not None:
            from ttl_drake.localization.flight_log import RecordingFromLog

            missing = [
                f"--{n.replace('_', '-')}"
                for n in ("video", "camera", "time_offset")
                if getattr(args, n) is None
            ]
            if missing:
                print(f"ttl-drake localize --log also needs {', '.join(missing)}", file=sys.stderr)
                return 2
            log = Path(args.log)
            args.out = args.out or str(log.parent / f"{log.stem}_localized")
            recording = Path(args.out) / "recording"
            info = RecordingFromLog(
                log, args.video, args.camera, recording, args.time_offset, args.mount_offset, args.fps
            )
            print(
                f"Camera poses from {log}: {info['frames_with_pose']} of {info['frames']} frames "
                f"-> {recording}/"
            )
        out = Path(args.out) if args.out else Path(recording) / "localized"
        summary = LocalizeRecording(
            recording, out, mode=args.mode, lifter_weights=args.lifter, progress=not args.quiet
        )
    except RecordingError as e:
        print(f"ttl-drake: invalid recording: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    if "no_fix" in summary:
        print("ttl-drake localize: no fix. Why:", file=sys.stderr)
        for reason in summary["no_fix"]["reasons"]:
            print(f"  - {reason}", file=sys.stderr)
    print(f"Wrote {out}/: localization.csv, localization.png, summary.json")
    return 0


def _fly(args) -> int:
    from ttl_drake.fly import dry_run, exit_code, fly, hardware_scenario

    scenario = LoadScenario(args.scenario)
    if args.duration is not None:
        scenario.duration = args.duration
    overrides = dict(
        url=args.mavlink,
        video=args.video,
        allow_arming=True if args.allow_arming else None,
        autopilot=args.autopilot,
        gimbal=args.gimbal,
        signing_key_file=args.signing_key,
        takeoff_altitude=args.takeoff_altitude,
        geofence_radius=args.geofence_radius,
        max_altitude=args.max_altitude,
        engage_on_start=False if args.no_engage else None,
    )
    scenario = hardware_scenario(scenario, **overrides)
    if args.dry_run:
        return dry_run(scenario, args.wait)
    out = Path(args.out) if args.out else Path("runs") / "flight"
    ui = None
    if args.ui:
        if isinstance(scenario.flight, ScriptedOrbit):
            print("ttl-drake: fly --ui needs a scenario whose flight is !ThroughTheLens", file=sys.stderr)
            return 2
        ui = _start_ui(scenario, args, out, hardware=True, allow_arming=scenario.vehicle.allow_arming)
        if ui is None:
            return 2
    try:
        summary = fly(scenario, out, wait=args.wait, progress=not args.quiet, ui=ui)
    finally:
        if ui is not None:
            ui.close()
    keys = ("connected_at_start", "outcome", "final_mode", "released_to_hold", "setpoint_interval_ms")
    print(
        json.dumps({k: summary.get(k) for k in keys + ("localized_fraction", "height_estimate_m", "error")})
    )
    code = exit_code(summary)
    if code:
        print(f"ttl-drake fly: the flight did not end as planned (exit {code}); see {out}/summary.json",
              file=sys.stderr)  # fmt: skip
    return code


def _clips(args) -> int:
    from ttl_drake.motion.bodies import load_bodies
    from ttl_drake.motion.clips import MOTIONS_DIR, clip_info, load_clip_file

    if args.bodies:
        for body in load_bodies().values():
            print(f"{body.name:12s} stature {body.stature:.3f} m  {body.source}")
        return 0
    folder = args.corpus or MOTIONS_DIR
    paths = sorted(Path(folder).glob("*.npz"))
    if not paths:
        print(f"no clips in {folder}", file=sys.stderr)
        return 2
    for path in paths:
        clip, info = load_clip_file(path), clip_info(path)
        licence = (
            info["licence"] or "zlib (pybullet 3.2.7 wheel; DeepMimic MIT), see models/motions/SOURCE.md"
        )
        print(f"{clip.name:18s} {clip.duration:6.2f} s  {clip.fps:5.1f} fps  stature {clip.stature:.3f} m")
        print(f"{'':18s} source: {info['source']}")
        print(
            f"{'':18s} licence: {licence}" + (f"; CMU subject {info['subject']}" if info["subject"] else "")
        )
    return 0


def _add_ui_arguments(p, what: str, served: str) -> None:
    """--ui, --host, --port: the same for `simulate` and `fly`."""
    p.add_argument("--ui", action="store_true", help=f"{what} (flight: !ThroughTheLens)")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help=f"address of the UI {served} (default 127.0.0.1; any other address needs the printed "
        "access token)",
    )
    p.add_argument("--port", type=int, default=8000, help="port of the UI page (default 8000; 0: any free)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ttl-drake", description="Through-the-lens drone filming on Drake.")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("simulate", help="run the full diagram in simulation and write a run folder")
    p.add_argument(
        "scenario", nargs="?", default=None, help=f"scenario YAML (default: {DEFAULT_SCENARIO.name})"
    )
    p.add_argument("--duration", type=float, default=None, help="override the scenario's duration [s]")
    p.add_argument("--out", default=None, help="run folder (default: runs/<date-time>)")
    p.add_argument(
        "--meshcat", action="store_true", help="also show the scene in Meshcat (recording at the end)"
    )
    _add_ui_arguments(
        p, "run in real time with the through-the-lens browser UI as the user", "page and its Meshcat"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_simulate)
    p = sub.add_parser("localize", help="localize the subject in a recording (frames + camera poses)")
    p.add_argument(
        "recording",
        nargs="?",
        default=None,
        help="recording folder (format: ttl_drake/localization/offline.py)",
    )
    p.add_argument("--out", default=None, help="output folder (default: RECORDING/localized)")
    p.add_argument(
        "--log",
        default=None,
        help="instead of a recording: a MAVLink telemetry log (.tlog) or an ArduPilot DataFlash log (.bin)",
    )
    p.add_argument("--video", default=None, help="with --log: the camera's video file")
    p.add_argument(
        "--camera", default=None, help="with --log: camera.json, or an OpenCV calibration file (.yaml/.xml)"
    )
    p.add_argument(
        "--time-offset",
        type=float,
        default=None,
        help="with --log: the autopilot's boot time [s] at the first frame",
    )
    p.add_argument(
        "--fps", type=float, default=None, help="with --log: the video's frame rate (default: its own)"
    )
    p.add_argument(
        "--mount-offset",
        type=float,
        nargs=3,
        default=[0.06, 0.0, -0.08],
        help="with --log: gimbal pivot in the body frame, x forward y left z up [m]",
    )
    p.add_argument("--mode", choices=("crop", "downscale"), default="crop", help="detector input mode")
    p.add_argument("--lifter", default=None, help="lifter weights (default: models/lifter/lifter.pt)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_localize)
    p = sub.add_parser("fly", help="fly a real drone over MAVLink with a real video source")
    p.add_argument("scenario", nargs="?", default=None, help="scenario YAML (default: the default scenario)")
    p.add_argument(
        "--mavlink", default=None, help="connection URL, e.g. udpin:0.0.0.0:14550, tcp:127.0.0.1:5760"
    )
    p.add_argument(
        "--video",
        default=None,
        help="video source: a file, a device index, an RTSP/UDP URL, or 'render' (software in the loop: "
        "Drake renders the scenario's scene from the autopilot's telemetry)",
    )
    p.add_argument("--dry-run", action="store_true", help="connect, read telemetry, show what would be sent")
    p.add_argument("--allow-arming", action="store_true", help="allow arming and takeoff (off by default)")
    p.add_argument("--autopilot", choices=("auto", "ardupilot", "px4"), default=None)
    p.add_argument("--gimbal", choices=("auto", "v2", "mount"), default=None)
    p.add_argument("--signing-key", default=None, help="MAVLink 2 signing key file")
    p.add_argument("--takeoff-altitude", type=float, default=None)
    p.add_argument("--geofence-radius", type=float, default=None)
    p.add_argument("--max-altitude", type=float, default=None)
    p.add_argument("--no-engage", action="store_true", help="connect and stay in hold")
    p.add_argument("--duration", type=float, default=None)
    p.add_argument("--out", default=None, help="run folder (default: runs/flight)")
    p.add_argument("--wait", type=float, default=10.0, help="seconds to wait for telemetry")
    _add_ui_arguments(p, "fly from the through-the-lens browser UI", "page")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_fly)
    p = sub.add_parser("clips", help="list the motion clips (models/motions) with source and licence")
    p.add_argument("--corpus", type=Path, help="a folder of clips made by scripts/import_mocap.py instead")
    p.add_argument("--bodies", action="store_true", help="list the bodies of models/bodies/bodies.json")
    p.set_defaults(func=_clips)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ScenarioError as e:
        print(f"ttl-drake: invalid scenario: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
