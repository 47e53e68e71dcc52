"""Benchmark: `ttl-drake localize`'s memory does not grow with the recording's length.

Writes synthetic 1080p 30 fps recordings (a moving gradient, camera poses on a line) of two lengths,
localizes each in a subprocess and prints its peak RSS and run time per frame beside the target
(<= 1.5 GB for a 10-minute 1080p video; before streaming every frame was in RAM: ~6 MB a frame,
~55 GB for 5 minutes).

    python scripts/bench_localize_memory.py [--seconds 10 60] [--out runs/bench_memory]
"""

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

TARGET_GB = 1.5
W, H, FPS = 1920, 1080, 30.0


def write_recording(folder: Path, seconds: float) -> int:
    folder.mkdir(parents=True, exist_ok=True)
    n = int(seconds * FPS)
    f = 0.5 * H / np.tan(np.radians(25.0))
    camera = {"width": W, "height": H, "fx": f, "fy": f, "cx": (W - 1) / 2, "cy": (H - 1) / 2}
    (folder / "camera.json").write_text(json.dumps(camera))
    with open(folder / "poses.csv", "w") as out:
        out.write("frame,t,x,y,z,qw,qx,qy,qz\n")
        for i in range(n):  # facing +x (east), level, sliding north
            out.write(f"{i},{i / FPS:.6f},0,{0.02 * i:.4f},2,0.5,-0.5,0.5,-0.5\n")
    writer = cv2.VideoWriter(str(folder / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (W, H))
    ramp = np.tile(np.linspace(0, 255, W, dtype=np.uint8), (H, 1))
    for i in range(n):
        frame = np.roll(ramp, 7 * i, axis=1)
        writer.write(cv2.merge([frame, frame[::-1], np.full_like(frame, 128)]))
    writer.release()
    return n


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seconds", type=float, nargs="+", default=[10.0, 60.0])
    parser.add_argument("--out", type=Path, default=Path("runs/bench_memory"))
    args = parser.parse_args()
    rows = []
    for seconds in args.seconds:
        folder = args.out / f"rec_{seconds:g}s"
        n = write_recording(folder, seconds)
        code = (
            "import resource, sys, time; from ttl_drake.localization.offline import LocalizeRecording; "
            "t = time.perf_counter(); LocalizeRecording(sys.argv[1], sys.argv[2], progress=False); "
            "print(time.perf_counter() - t, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)"
        )
        start = time.perf_counter()
        result = subprocess.run(
            [sys.executable, "-c", code, str(folder), str(folder / "localized")],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        seconds_run, rss_kb = result.stdout.split()[-2:]
        rows.append(
            (seconds, n, float(rss_kb) / 1e6, 1000 * float(seconds_run) / n, time.perf_counter() - start)
        )
    print(f"{'recording':>12s} {'frames':>7s} {'peak RSS':>9s} {'per frame':>10s}   target <= {TARGET_GB} GB")
    for seconds, n, gb, ms, _ in rows:
        print(f"{seconds:10.0f} s {n:7d} {gb:7.2f} GB {ms:8.1f} ms")
    growth = (rows[-1][2] - rows[0][2]) / max(rows[-1][1] - rows[0][1], 1) * 1e6
    print(f"growth: {growth:.1f} kB per frame (a frame of 1080p RGB is 6220 kB)")
    ten_minutes = rows[-1][2] + growth * 1e-6 * (600 * FPS - rows[-1][1])
    print(f"extrapolated to 10 minutes: {ten_minutes:.2f} GB   target <= {TARGET_GB} GB")


if __name__ == "__main__":
    main()
