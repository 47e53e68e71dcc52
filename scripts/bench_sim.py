"""Benchmark: the default scenario's real-time factor, headless and with the browser UI.

Runs the default scenario (or the one given) as configured: the camera at its full resolution
(1280x720, rendered when the detector samples it) and the video at its own size and rate (a
second, smaller camera). Then the same with the browser UI attached (``simulate --ui``'s
systems, no browser connected), first unpaced (the headroom) and then paced at the wall clock
as ``--ui`` runs (it keeps up when the factor stays at 1.0). Last, for comparison, the video at
the camera's resolution and rate (every frame rendered at 1280x720, as before the video had
its own camera). Prints each figure beside the target (>= 1.0x on this 2-core machine).

    python scripts/bench_sim.py [SCENARIO] [--duration 20] [--skip-full-video]
"""

import argparse
import dataclasses
import os
import sys
import tempfile
from pathlib import Path

from ttl_drake.scenario import LoadScenario, ScriptedOrbit
from ttl_drake.simulate import run_simulation

TARGET_RTF = 1.0


def bench(scenario, label, ui=False, realtime=False):
    with tempfile.TemporaryDirectory() as out:
        commands = None
        if ui:
            import torch

            from ttl_drake.ui import MakeThroughTheLensUI

            torch.set_num_threads(1)  # as `ttl-drake simulate --ui` does
            sys.setswitchinterval(0.001)
            commands = MakeThroughTheLensUI(scenario, log_folder=Path(out))
        try:
            summary = run_simulation(scenario, out, progress=True, realtime=realtime, user_commands=commands)
        finally:
            if commands is not None:
                commands.close()
    render, detector, video = (
        summary["render_ms_per_frame"],
        summary["detector_ms_per_frame"],
        summary["video"],
    )
    rtf = summary["real_time_factor"]
    verdict = "ok" if rtf >= TARGET_RTF - (0.01 if realtime else 0.0) else "MISS"
    print(
        f"{label:44s} real-time factor {rtf:.2f}x (target >= {TARGET_RTF:.1f}x {verdict}); "
        f"video {video['size'][0]}x{video['size'][1]} @ {video['fps']:g} fps, "
        f"render {render['median']:.1f} ms/frame; "
        + (
            f"detector {detector['median']:.1f} ms/frame (p90 {detector['p90']:.1f})"
            if detector
            else "no detector"
        ),
        flush=True,
    )
    return summary


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("scenario", nargs="?", default=None)
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument(
        "--skip-full-video", action="store_true", help="not the video-at-camera-resolution run"
    )
    args = parser.parse_args()
    print(f"cores: {os.cpu_count()}; the paper runs onboard (no real-time figure)")

    def scenario():
        s = LoadScenario(args.scenario)
        s.duration = args.duration
        return s

    s = scenario()
    camera = f"camera {s.camera.width}x{s.camera.height}"
    bench(s, f"default scenario ({camera})")
    if not isinstance(s.flight, ScriptedOrbit):
        bench(scenario(), "with the UI, unpaced (headroom)", ui=True)
        bench(scenario(), "with the UI, paced at the wall clock (--ui)", ui=True, realtime=True)
    if not args.skip_full_video:
        s = scenario()
        s.output = dataclasses.replace(
            s.output, video_width=s.camera.width, video_height=s.camera.height, video_fps=s.camera.fps
        )
        bench(s, "video at the camera's size and rate (before)")


if __name__ == "__main__":
    main()
