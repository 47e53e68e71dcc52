"""Evaluates the 2D-to-3D pose lifter on the held-out motion clips (paper Sec. III-A).

Usage::

    /work/venv/bin/python scripts/eval_lifter.py [--weights models/lifter/lifter.pt]
        [--windows 2000] [--seed 7]

Prints MPJPE [mm] of the last frame of each window (the frame ``PoseLifter`` outputs) on the clips
``train_lifter.HELD_OUT_CLIPS``, with ground-truth 2D and with noisy 2D (sigma U(1, 3) px, 3 %
dropout filled with the previous frame), each after a least-squares scale fit to the ground truth
and after a full Procrustes alignment; then the run time of one ``lift_window`` call on one CPU
thread, beside the targets (45 / 60 mm) and the paper's run time (37.44 ms on a TK1-class GPU).
The windows are synthesized exactly as in training (``train_lifter.synth_windows``) but with a
different seed and without the training augmentations.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train_lifter  # noqa: E402  (a sibling script, not a package)

from ttl_drake.perception.lifter import LIFTER_WEIGHTS, load_lifter  # noqa: E402

TARGET_GT_2D_MM = 45.0
TARGET_NOISY_2D_MM = 60.0
PAPER_RUNTIME_MS = 37.44  # Huang et al. 2018, Table I: 2D-to-3D estimation on the DJI Manifold (Jetson TK1)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--weights", type=Path, default=LIFTER_WEIGHTS)
    parser.add_argument("--windows", type=int, default=2000, help="windows per held-out clip")
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    model = load_lifter(args.weights)
    results = train_lifter.evaluate(
        model, train_lifter.make_eval_sets(model.window, args.windows, seed=args.seed)
    )
    model.eval()
    print(f"lifter {args.weights}: W = {model.window}, {model.config()}")
    print(f"held-out clips: {', '.join(train_lifter.HELD_OUT_CLIPS)}; {args.windows} windows each\n")
    print("MPJPE [mm], last frame of each window (scale fitted by least squares):")
    print(train_lifter.format_results(results))
    gt, noisy = results["all"]["gt2d"], results["all"]["noisy2d"]
    ms = train_lifter.runtime_per_call(model)
    print()
    print(f"{'':28s}{'ours':>10s}{'target':>10s}")
    print(f"{'GT 2D':28s}{gt[0]:10.1f}{TARGET_GT_2D_MM:10.0f}   (Procrustes {gt[1]:.1f})")
    print(f"{'noisy 2D':28s}{noisy[0]:10.1f}{TARGET_NOISY_2D_MM:10.0f}   (Procrustes {noisy[1]:.1f})")
    print(f"{'runtime per call [ms]':28s}{ms:10.2f}{3.0:10.1f}   (paper: {PAPER_RUNTIME_MS} ms on a TK1 GPU)")
    return results, ms


if __name__ == "__main__":
    main()
