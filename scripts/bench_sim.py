"""Benchmark: the simulation's real-time factor with the camera at 30 fps, and render time per frame.

Runs the default scenario (or the one given) headless, once at the processing resolution (the
target: >= 1.0x real time on this 2-core machine) and once at the full camera resolution, and
prints the measured figures beside the targets.

    python scripts/bench_sim.py [SCENARIO] [--duration 20] [--skip-full]
"""

import argparse
import os
import tempfile

from ttl_drake.scenario import LoadScenario
from ttl_drake.simulate import run_simulation


def bench(scenario, width, height, label):
    scenario.camera.width, scenario.camera.height = width, height
    scenario.camera.processing_width = min(scenario.camera.processing_width, width)
    scenario.camera.processing_height = min(scenario.camera.processing_height, height)
    with tempfile.TemporaryDirectory() as out:
        summary = run_simulation(scenario, out, progress=True)
    render = summary["render_ms_per_frame"]
    print(
        f"{label:28s} {width}x{height} @ {scenario.camera.fps:g} fps: real-time factor "
        f"{summary['real_time_factor']:.2f}x, render {render['median']:.1f} ms/frame median "
        f"({render['max']:.1f} max, first {render['first']:.0f})"
    )
    return summary


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("scenario", nargs="?", default=None)
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--skip-full", action="store_true", help="only the processing resolution")
    args = parser.parse_args()
    print(f"cores: {os.cpu_count()}")
    s = LoadScenario(args.scenario)
    s.duration = args.duration
    full = (s.camera.width, s.camera.height)
    processing = bench(s, s.camera.processing_width, s.camera.processing_height, "processing resolution")
    if not args.skip_full:
        bench(LoadScenario(args.scenario), *full, "full resolution (video)")
    rtf = processing["real_time_factor"]
    print(
        f"\nreal-time factor at processing resolution: {rtf:.2f}x"
        "  (target >= 1.0x; paper: runs onboard, no figure)"
    )
    print(f"render per frame at processing resolution: {processing['render_ms_per_frame']['median']:.1f} ms")


if __name__ == "__main__":
    main()
