"""The ``ttl-drake`` command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ttl_drake.scenario import DEFAULT_SCENARIO, LoadScenario, ScenarioError


def _simulate(args) -> int:
    scenario = LoadScenario(args.scenario)
    if args.duration is not None:
        if args.duration <= 0:
            raise ScenarioError(f"--duration must be positive, got {args.duration}")
        scenario.duration = args.duration
    from ttl_drake.simulate import default_run_folder, run_simulation

    out = Path(args.out) if args.out else default_run_folder()
    meshcat = None
    if args.meshcat:
        from pydrake.geometry import Meshcat

        meshcat = Meshcat()
        print(f"Meshcat: {meshcat.web_url()}")
    print(f"Simulating {args.scenario or DEFAULT_SCENARIO} for {scenario.duration:g} s -> {out}/")
    summary = run_simulation(scenario, out, meshcat=meshcat, progress=not args.quiet)
    print(
        json.dumps({k: summary[k] for k in ("real_time_factor", "render_ms_per_frame", "tracking_error_m")})
    )
    print(f"Wrote {out}/: camera.mp4, signals.npz, flight.png, summary.json, diagram.dot")
    return 0


def _localize(args) -> int:
    from ttl_drake.localization.offline import LocalizeRecording, RecordingError

    out = Path(args.out) if args.out else Path(args.recording) / "localized"
    try:
        summary = LocalizeRecording(
            args.recording, out, mode=args.mode, lifter_weights=args.lifter, progress=not args.quiet
        )
    except RecordingError as e:
        print(f"ttl-drake: invalid recording: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    print(f"Wrote {out}/: localization.csv, localization.png, summary.json")
    return 0


def _clips(args) -> int:
    from ttl_drake.motion.clips import available_clips, load_clip

    for name in available_clips():
        clip = load_clip(name)
        print(f"{name:16s} {clip.duration:6.2f} s  {clip.fps:5.1f} fps  stature {clip.stature:.3f} m")
    return 0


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
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_simulate)
    p = sub.add_parser("localize", help="localize the subject in a recording (frames + camera poses)")
    p.add_argument("recording", help="recording folder (format: ttl_drake/localization/offline.py)")
    p.add_argument("--out", default=None, help="output folder (default: RECORDING/localized)")
    p.add_argument("--mode", choices=("crop", "downscale"), default="crop", help="detector input mode")
    p.add_argument("--lifter", default=None, help="lifter weights (default: models/lifter/lifter.pt)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_localize)
    p = sub.add_parser("clips", help="list the motion clips in models/motions")
    p.set_defaults(func=_clips)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ScenarioError as e:
        print(f"ttl-drake: invalid scenario: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
