"""Benchmark: `ttl-drake localize`'s memory does not grow with the recording's length.

Writes a synthetic 1080p 30 fps recording (a moving gradient, camera poses on a line), localizes
it in a subprocess that samples its own RSS every second, and prints the peak RSS, the run time
per frame and the RSS growth per frame over the steady part (after the first 20 % of the run:
the detector's and the lifter's start-up allocations), extrapolated to a 10-minute video, beside
the target (<= 1.5 GB; before streaming every frame was in RAM: ~6 MB a frame, ~55 GB for 5
minutes).

    python scripts/bench_localize_memory.py [--seconds 120] [--out runs/bench_memory]
"""

import argparse
import json
import subprocess
import sys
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


CHILD = """
import json, sys, threading, time
from ttl_drake.localization.offline import LocalizeRecording

def rss_mb():
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) / 1e3 for line in f if line.startswith("VmRSS"))

samples, done = [], threading.Event()
def sample():
    while not done.is_set():
        samples.append((time.perf_counter(), rss_mb()))
        time.sleep(1.0)

threading.Thread(target=sample, daemon=True).start()
start = time.perf_counter()
LocalizeRecording(sys.argv[1], sys.argv[2], progress=False)
end = time.perf_counter()
done.set()
print(json.dumps({"start": start, "end": end, "samples": samples}))
"""


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seconds", type=float, default=120.0, help="length of the recording [s]")
    parser.add_argument("--out", type=Path, default=Path("runs/bench_memory"))
    args = parser.parse_args()
    folder = args.out / f"rec_{args.seconds:g}s"
    n = write_recording(folder, args.seconds)
    print(f"localizing {n} frames of 1080p ...", flush=True)
    result = subprocess.run(
        [sys.executable, "-c", CHILD, str(folder), str(folder / "localized")],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    run = json.loads(result.stdout.strip().splitlines()[-1])
    t, mb = np.array(run["samples"]).T
    seconds_per_frame = (run["end"] - run["start"]) / n
    steady = (t >= run["start"] + 0.2 * (run["end"] - run["start"])) & (t <= run["end"])
    slope_mb_per_s = np.polyfit(t[steady], mb[steady], 1)[0] if steady.sum() >= 3 else float("nan")
    growth_kb = 1e3 * slope_mb_per_s * seconds_per_frame
    peak_gb = mb.max() / 1e3
    ten_minutes = peak_gb + growth_kb * 1e-6 * max(600 * FPS - n, 0)
    frame = (t - run["start"]) / seconds_per_frame
    np.savetxt(
        args.out / "rss.csv", np.column_stack([frame, mb]), "%.1f", ",", header="frame,rss_mb", comments=""
    )
    _plot(frame, mb, n, args.out / "rss.png")
    print(f"frames {n}, peak RSS {peak_gb:.2f} GB, {1000 * seconds_per_frame:.1f} ms per frame")
    print(f"steady growth: {growth_kb:.1f} kB per frame (a frame of 1080p RGB is 6220 kB)")
    print(f"extrapolated to 10 minutes (18000 frames): {ten_minutes:.2f} GB   target <= {TARGET_GB} GB")


def _plot(frame, mb, n, filename: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(frame, mb / 1e3, "b")
    ax.axhline(TARGET_GB, color="r", ls="--", label=f"target {TARGET_GB} GB (10 min)")
    ax.axvline(n, color="k", ls=":", label="last frame")
    ax.set(xlabel="frame", ylabel="RSS [GB]", title="ttl-drake localize, 1080p 30 fps")
    ax.legend()
    fig.tight_layout()
    fig.savefig(filename, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()
