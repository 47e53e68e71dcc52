"""Measures the lifter's depth bias on *training* windows and stores it with the weights.

Usage::

    python scripts/calibrate_lifter.py [--weights models/lifter/lifter.pt] [--corpus runs/mocap]
        [--windows 3000] [--seed 123] [--write]

The localizer places the lifted pose at unit stature (its bone lengths) and reads the pelvis
depth off the 2D by weak perspective (``scale_math.subject_reference``). A network trained on a
mean-squared error returns the mean of the poses the 2D allows: its bones come out short against
the pose's spread (the mean of unit directions is shorter than one), so that depth is a few per
cent too far, and the scale estimate (camera baseline over the change of that reference) the
same share too short. This script measures the ratio, lifted over true pelvis depth at the true
stature, median over windows synthesized exactly as in training (``train_lifter.synth_windows``:
the training clips on the training bodies, drone views) with BlazePose-like 2D
(``train_lifter.EVAL_DETECTOR``, the input the loop gives the lifter). Only training data: the
held-out subjects stay unseen, and ``scripts/eval_lifter.py`` then checks the corrected ratio on
them. ``--write`` stores it as ``depth_bias`` in the checkpoint's config (``load_lifter`` reads
it into ``Skeleton3d.depth_bias``; localization divides it out).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import eval_lifter  # noqa: E402  (sibling scripts, not a package)
import train_lifter  # noqa: E402

from ttl_drake.perception.lifter import LIFTER_WEIGHTS, load_lifter  # noqa: E402


def measure(weights: Path, corpus: Path | None, windows: int, seed: int) -> dict:
    """Median depth ratio of the raw lifted pose (no correction) per view and overall."""
    model = load_lifter(weights)
    model.depth_bias = 1.0  # measure the network itself
    train_people, _, _ = train_lifter.split_people(train_lifter.bodies.BODIES_FILE)
    bank = train_lifter.ClipBank(train_lifter.training_clips(corpus))
    rng = np.random.default_rng(seed)
    data = train_lifter.synth_windows(
        bank, rng, windows, model.window, train_lifter.EVAL_DETECTOR, people=train_people
    )
    ratios = eval_lifter.depth_ratios(model, data, use_true_2d=False)
    views = eval_lifter.view_direction(data["p_C"][:, -1])
    out = {"all": float(np.nanmedian(ratios)), "windows": int(np.sum(np.isfinite(ratios)))}
    for view in eval_lifter.VIEWS:
        out[view] = float(np.nanmedian(ratios[views == view]))
    return out


def write_depth_bias(weights: Path, depth_bias: float) -> None:
    """Stores ``depth_bias`` in the checkpoint's config, everything else as it was."""
    data = torch.load(weights, map_location="cpu", weights_only=True)
    data["config"]["depth_bias"] = float(depth_bias)
    torch.save(data, weights)


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--weights", type=Path, default=LIFTER_WEIGHTS)
    parser.add_argument("--corpus", type=Path, default=None, help="scripts/import_mocap.py output")
    parser.add_argument("--windows", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=123)
    parser.add_argument("--write", action="store_true", help="store the median as depth_bias in --weights")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    result = measure(args.weights, args.corpus, args.windows, args.seed)
    views = "  ".join(f"{v} {result[v]:.4f}" for v in eval_lifter.VIEWS)
    print(f"pelvis depth ratio on {result['windows']} training windows: {result['all']:.4f} ({views})")
    if args.write:
        write_depth_bias(args.weights, result["all"])
        print(f"wrote depth_bias {result['all']:.4f} into {args.weights}")


if __name__ == "__main__":
    main()
