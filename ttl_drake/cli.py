"""The ``ttl-drake`` command line.

Every user mistake (a bad argument, file, scenario, recording, video or name) ends in one line
on stderr that names it, with exit code 2; the codes are ``ttl_drake.errors.EXIT_CODES``, printed
by every command's ``--help``. Only a defect of ours prints a traceback (exit 1).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import traceback
from pathlib import Path

from ttl_drake.errors import (
    EXIT_CLOSED_PIPE,
    EXIT_INTERNAL_ERROR,
    EXIT_INTERRUPTED,
    EXIT_INVALID_INPUT,
    EXIT_NO_FIX,
    NotFoundError,
    UserError,
    exit_code_table,
)
from ttl_drake.resources import scenarios_dir, shipped_scenarios
from ttl_drake.scenario import DEFAULT_SCENARIO, LoadScenario, ScriptedOrbit


def scenario_file(name: str | None) -> Path:
    """The scenario a command line names: a file, or a shipped scenario by name (``sitl``,
    ``ui_demo.yaml``), or the default when None."""
    if name is None:
        return DEFAULT_SCENARIO
    path = Path(name)
    if path.exists():
        return path
    shipped = scenarios_dir() / (path.name if path.suffix == ".yaml" else f"{path.name}.yaml")
    if len(path.parts) == 1 and shipped.is_file():
        return shipped
    raise NotFoundError(
        f"scenario file not found: {name} (a YAML file, or a shipped scenario: "
        f"{', '.join(shipped_scenarios())})"
    )


def _simulate(args) -> int:
    args.scenario = scenario_file(args.scenario)
    scenario = LoadScenario(args.scenario)
    if args.duration is not None:
        scenario.duration = args.duration
    if args.ui and isinstance(scenario.flight, ScriptedOrbit):
        print(
            f"ttl-drake: --ui needs a scenario whose flight is !ThroughTheLens; "
            f"{args.scenario} flies a !ScriptedOrbit, which takes no commands "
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
    print(f"Simulating {args.scenario} for {scenario.duration:g} s -> {out}/", flush=True)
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
    if "interrupted_at_s" in summary:
        print(f"ttl-drake: interrupted at {summary['interrupted_at_s']} s; the run so far is in {out}/",
              file=sys.stderr)  # fmt: skip
        return EXIT_INTERRUPTED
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
    from ttl_drake.localization.offline import LocalizeRecording

    if (args.log is None) == (args.recording is None):
        raise UserError("localize: give a RECORDING folder, or --log with --video, --camera, --time-offset")
    recording = args.recording
    if args.log is not None:
        from ttl_drake.localization.flight_log import RecordingFromLog

        missing = [
            f"--{n.replace('_', '-')}" for n in ("video", "camera", "time_offset") if getattr(args, n) is None
        ]
        if missing:
            raise UserError(f"localize --log also needs {', '.join(missing)}")
        log = Path(args.log)
        args.out = args.out or str(log.parent / f"{log.stem}_localized")
        recording = Path(args.out) / "recording"
        info = RecordingFromLog(
            log, args.video, args.camera, recording, args.time_offset, args.mount_offset, args.fps
        )
        print(
            f"Camera poses from {log}: {info['frames_with_pose']} of {info['frames']} frames -> {recording}/"
        )
    out = Path(args.out) if args.out else Path(recording) / "localized"
    summary = LocalizeRecording(
        recording, out, mode=args.mode, lifter_weights=args.lifter, progress=not args.quiet
    )
    print(json.dumps(summary, indent=2))
    print(f"Wrote {out}/: localization.csv, localization.png, summary.json")
    if "no_fix" in summary:
        print("ttl-drake localize: no fix. Why:", file=sys.stderr)
        for reason in summary["no_fix"]["reasons"]:
            print(f"  - {reason}", file=sys.stderr)
        return EXIT_NO_FIX
    return 0


def _fly(args) -> int:
    from ttl_drake.fly import dry_run, exit_code, fly, hardware_scenario

    scenario = LoadScenario(scenario_file(args.scenario))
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
    folder = Path(args.corpus or MOTIONS_DIR)
    if not folder.is_dir():
        raise NotFoundError(f"--corpus {folder}: not a folder (a corpus of scripts/import_mocap.py)")
    paths = sorted(folder.glob("*.npz"))
    if not paths:
        raise NotFoundError(f"no clips (*.npz) in {folder}")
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


def _positive(text: str) -> float:
    """An argparse type: a finite number > 0 (argparse prints the one-line error)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"must be in [0, 65535], got {value}")
    return value


class _Help(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Shows each option's default and keeps the exit-code table's layout."""


def _command(sub, name: str, help: str, description: str = ""):
    return sub.add_parser(
        name,
        help=help,
        description=(description or help[0].upper() + help[1:] + "."),
        epilog="exit codes:\n" + exit_code_table(),
        formatter_class=_Help,
    )


def _add_ui_arguments(p, what: str, served: str) -> None:
    """--ui, --host, --port: the same for `simulate` and `fly`."""
    p.add_argument("--ui", action="store_true", help=f"{what} (flight: !ThroughTheLens)")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help=f"address of the UI {served}; any other than loopback needs the printed access token",
    )
    p.add_argument("--port", type=_port, default=8000, help="TCP port of the UI page (0: any free port)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ttl-drake",
        description="Through-the-lens drone filming on Drake.",
        epilog="exit codes:\n" + exit_code_table(),
        formatter_class=_Help,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = _command(sub, "simulate", "run the full diagram in simulation and write a run folder")
    p.add_argument(
        "scenario",
        nargs="?",
        default=None,
        help=f"scenario YAML, or a shipped one by name: {', '.join(shipped_scenarios())} "
        f"(default: {DEFAULT_SCENARIO.stem})",
    )
    p.add_argument(
        "--duration", type=_positive, default=None, help="simulated time [s] (default: the scenario's)"
    )
    p.add_argument("--out", default=None, help="run folder (default: runs/<date-time>)")
    p.add_argument(
        "--meshcat", action="store_true", help="also show the scene in Meshcat (recording at the end)"
    )
    _add_ui_arguments(
        p, "run in real time with the through-the-lens browser UI as the user", "page and its Meshcat"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_simulate)

    p = _command(sub, "localize", "localize the subject in a recording (frames + camera poses)")
    p.add_argument(
        "recording",
        nargs="?",
        default=None,
        help="recording folder: camera.json, poses.csv and the frames (format: "
        "ttl_drake/localization/offline.py)",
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
        help="with --log: the autopilot's boot time at the first frame [s]",
    )
    p.add_argument(
        "--fps", type=_positive, default=None, help="with --log: the video's frame rate [Hz] (default: own)"
    )
    p.add_argument(
        "--mount-offset",
        type=float,
        nargs=3,
        default=[0.06, 0.0, -0.08],
        metavar=("X", "Y", "Z"),
        help="with --log: gimbal pivot in the body frame, x forward y left z up [m]",
    )
    p.add_argument("--mode", choices=("crop", "downscale"), default="crop", help="detector input mode")
    p.add_argument("--lifter", default=None, help="lifter weights .pt (default: the shipped lifter)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_localize)

    p = _command(
        sub,
        "fly",
        "fly a real drone over MAVLink with a real video source",
        "Fly a real drone (or an autopilot's SITL) over MAVLink with a real video source. Options "
        "left out take the scenario's vehicle: !MavlinkVehicle values (ttl_drake/hardware/config.py), "
        "or its defaults, shown here. Nothing arms without --allow-arming.",
    )
    from ttl_drake.hardware.config import MavlinkVehicle

    v = MavlinkVehicle()
    p.add_argument(
        "scenario", nargs="?", default=None, help="scenario YAML or a shipped one by name (default: default)"
    )
    p.add_argument(
        "--mavlink",
        default=None,
        help=f"connection URL: udpin:HOST:PORT (listen), tcp:HOST:PORT, or a serial device "
        f"(default: {v.url}; udpin:0.0.0.0:14550 listens on every interface)",
    )
    p.add_argument(
        "--video",
        default=None,
        help="video source: a file, a camera index (0, 1, ...), an rtsp:// or udp:// URL, or 'render' "
        "(software in the loop: Drake renders the scenario's scene from the autopilot's telemetry)",
    )
    p.add_argument(
        "--dry-run", action="store_true", help="connect, read telemetry, print what engaging would send"
    )
    p.add_argument(
        "--allow-arming",
        action="store_true",
        help="allow arming, takeoff and landing (never allowed otherwise, whatever a scenario file says)",
    )
    p.add_argument(
        "--autopilot", choices=("auto", "ardupilot", "px4"), default=None, help=f"(default: {v.autopilot})"
    )
    p.add_argument(
        "--gimbal",
        choices=("auto", "v2", "mount"),
        default=None,
        help=f"gimbal protocol: v2 (gimbal manager), mount (DO_MOUNT_CONTROL) (default: {v.gimbal})",
    )
    p.add_argument("--signing-key", default=None, help="MAVLink 2 signing key file (default: no signing)")
    p.add_argument(
        "--takeoff-altitude", type=_positive, default=None, help=f"[m] (default: {v.takeoff_altitude:g})"
    )
    p.add_argument(
        "--geofence-radius",
        type=_positive,
        default=None,
        help=f"horizontal distance from the start to keep within [m] (default: {v.geofence_radius:g})",
    )
    p.add_argument(
        "--max-altitude",
        type=_positive,
        default=None,
        help=f"ceiling above the start [m] (default: {v.max_altitude:g})",
    )
    p.add_argument("--no-engage", action="store_true", help="connect and stay in hold (engage from the UI)")
    p.add_argument("--duration", type=_positive, default=None, help="flight time [s] (default: scenario's)")
    p.add_argument("--out", default=None, help="run folder (default: runs/flight)")
    p.add_argument("--wait", type=_positive, default=10.0, help="how long to wait for telemetry [s]")
    _add_ui_arguments(p, "fly from the through-the-lens browser UI", "page")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=_fly)

    p = _command(sub, "clips", "list the shipped motion clips with source and licence")
    p.add_argument("--corpus", type=Path, help="a folder of clips made by scripts/import_mocap.py instead")
    p.add_argument("--bodies", action="store_true", help="list the bodies (people's proportions) instead")
    p.set_defaults(func=_clips)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)  # a usage mistake: argparse's one line, exit 2
    try:
        return args.func(args)
    except UserError as e:
        print(f"ttl-drake {args.command}: {e}", file=sys.stderr)
        return EXIT_INVALID_INPUT
    except KeyboardInterrupt:
        print(f"ttl-drake {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # The reader went away (`| head`): stop quietly; point stdout at nothing so that the
        # interpreter's final flush does not fail again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_CLOSED_PIPE
    except OSError as e:
        if e.filename is None:
            raise
        # A path the user gave that cannot be read or written (permissions, a full disk).
        print(f"ttl-drake {args.command}: {e.strerror}: {e.filename}", file=sys.stderr)
        return EXIT_INVALID_INPUT


def console_main() -> int:
    """The console script: ``main``, with a defect's traceback and exit code 1."""
    try:
        return main()
    except Exception:
        traceback.print_exc()
        print("ttl-drake: this is a defect of ttl_drake; please report it with the lines above",
              file=sys.stderr)  # fmt: skip
        return EXIT_INTERNAL_ERROR


if __name__ == "__main__":
    sys.exit(console_main())
