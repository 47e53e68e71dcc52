"""Evaluates the 2D-to-3D pose lifter on held-out subjects and clips (paper Sec. III-A).

Usage::

    python scripts/eval_lifter.py [--weights models/lifter/lifter.pt] [--compare OTHER.pt]
        [--corpus runs/mocap] [--windows 1000] [--seed 7] [--out runs/eval_lifter] [--address auto]

Each (weights, held-out group) is a trial on Ray (``ttl_drake.sweeps``; OUT/trials.csv, resumable).

Held out (``train_lifter.eval_groups``): the DeepMimic clips dance_b, kick, spin and, with
``--corpus`` (``scripts/import_mocap.py``), every clip of CMU subjects 02, 13 and 90, on the
held-out subjects' bodies (cmu02: subject 02's own ASF clips on its own skeleton). The windows
are synthesized as in training (``train_lifter.synth_windows``: drone views 3-12 m, elevation
-10 to 60 deg, field of view 40-90 deg, roll +-5 deg) with another seed and no augmentation.

Printed beside the targets:

* MPJPE [mm] of the last frame of each window (the one ``PoseLifter`` outputs) from exact 2D
  and from BlazePose-like 2D (``train_lifter.EVAL_DETECTOR``), scale fitted by least squares
  (target 45 / 60 mm);
* the pelvis depth ratio: the lifted pose at the subject's true stature placed by the
  localizer's own weak-perspective step (``scale_math.subject_reference``), its pelvis depth
  over the true one, median per view direction (the subject facing the camera within 45 deg,
  side-on, or facing away); target within +-3 %;
* the run time of one ``lift_window`` call on one CPU thread (target 3 ms; the paper: 37.44 ms
  on a TK1-class GPU).

``--compare`` evaluates a second set of weights on the very same windows (e.g. the previous
lifter), so the two are side by side.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train_lifter  # noqa: E402  (a sibling script, not a package)

from ttl_drake import skeleton as sk  # noqa: E402
from ttl_drake.localization.scale_math import subject_reference  # noqa: E402
from ttl_drake.motion import bodies  # noqa: E402
from ttl_drake.perception.lifter import LIFTER_WEIGHTS, load_lifter, normalize_poses  # noqa: E402

TARGET_GT_2D_MM = 45.0
TARGET_NOISY_2D_MM = 60.0
TARGET_DEPTH_RATIO = 0.03
TARGET_RUNTIME_MS = 3.0
PAPER_RUNTIME_MS = 37.44  # Huang et al. 2018, Table I: 2D-to-3D estimation on the DJI Manifold (Jetson TK1)
VIEWS = ("front", "side", "back")


def view_direction(p_C: np.ndarray) -> np.ndarray:
    """(n,) "front" / "side" / "back" of camera-frame poses (n, 14, 3): the body's forward
    (left x up, up = pelvis to neck) against the direction to the camera (-z)."""
    up = sk.mid_shoulder(p_C) - sk.mid_hip(p_C)
    left = sk.joint(p_C, "left_hip") - sk.joint(p_C, "right_hip")
    forward = np.cross(left, up)
    forward /= np.linalg.norm(forward, axis=-1, keepdims=True)
    cos = -forward[:, 2]
    return np.where(cos > np.sqrt(0.5), "front", np.where(cos < -np.sqrt(0.5), "back", "side"))


def depth_ratios(model, data: dict, use_true_2d: bool) -> np.ndarray:
    """(n,) pelvis depth of the lifted pose placed at the true stature over the true depth, as
    localization sees it: divided by the weights' ``depth_bias`` (``scripts/calibrate_lifter.py``,
    measured on training windows; 1 for weights without one)."""
    pred = train_lifter.predict_last(model, data, use_true_2d)
    uv = (data["uv_true"] if use_true_2d else data["uv"])[:, -1] - np.array(train_lifter.CENTER)
    truth = sk.mid_hip(data["p_C"][:, -1])[:, 2]
    out = np.full(len(pred), np.nan)
    for i in range(len(pred)):
        try:
            f, bias = data["focal"][i], getattr(model, "depth_bias", 1.0)
            T = subject_reference(uv[i], pred[i], f, f, bias) * data["stature"][i]
            out[i] = T[2] / truth[i]
        except ValueError:
            pass  # no positive weak-perspective scale: counted as a failure below
    return out


def exact_depth_lift(data: dict, use_true_2d: bool) -> np.ndarray:
    """(n, 14, 3) the last frame's detected joints back-projected at their true depths: a lift
    that knows depth exactly, so its MPJPE is the share of the 2D error alone (a floor for any
    lifter that does not remove the detector's errors)."""
    uv = (data["uv_true"] if use_true_2d else data["uv"])[:, -1] - np.array(train_lifter.CENTER)
    z = data["p_C"][:, -1, :, 2:3]
    return np.concatenate([uv / data["focal"][:, None, None] * z, z], axis=-1)


def group_trial(config: dict, context=None) -> dict:
    """One held-out group evaluated with one set of weights (a sweep trial, ``ttl_drake.sweeps``):
    the group's windows are the very ones ``train_lifter.make_eval_sets`` makes for it (same seed,
    same group index), so the pooled figures equal a single evaluation of all groups."""
    _, held_people, _ = train_lifter.split_people(Path(config["bodies"]))
    groups = train_lifter.eval_groups(Path(config["corpus"]) if config["corpus"] else None, held_people)
    clips, people = groups[config["group"]]
    bank = train_lifter.ClipBank(clips)
    model = load_lifter(Path(config["weights"]))
    model.eval()
    out = {}
    for i, (kind, noise, true_2d) in enumerate(
        (("gt2d", train_lifter.EVAL_CLEAN, True), ("noisy2d", train_lifter.EVAL_DETECTOR, False))
    ):
        rng = np.random.default_rng([config["seed"], config["group_index"], i])
        data = train_lifter.synth_windows(bank, rng, config["windows"], model.window, noise, people=people)
        pred = train_lifter.predict_last(model, data, true_2d)
        truth = data["p_C"][:, -1]
        out[f"mpjpe_{kind}_mm"] = 1000 * float(train_lifter.scaled_errors(pred, truth).mean())
        out[f"mpjpe_{kind}_procrustes_mm"] = 1000 * float(train_lifter.procrustes_errors(pred, truth).mean())
        # Footage without attitude: the same windows with the up input unknown.
        pred = train_lifter.predict_last(model, data, true_2d, use_up=False)
        out[f"mpjpe_{kind}_no_up_mm"] = 1000 * float(train_lifter.scaled_errors(pred, truth).mean())
        # What the 2D error alone costs: each detected joint put back at its true depth.
        out[f"mpjpe_{kind}_exact_depth_mm"] = 1000 * float(
            train_lifter.scaled_errors(normalize_poses(exact_depth_lift(data, true_2d)), truth).mean()
        )
        ratios, views = depth_ratios(model, data, true_2d), view_direction(truth)
        for view in VIEWS:
            r = ratios[views == view]
            out[f"depth_{kind}_{view}_median"] = (
                float(np.nanmedian(r)) if np.any(np.isfinite(r)) else float("nan")
            )
            out[f"depth_{kind}_{view}_n"] = int(len(r))
            out[f"depth_{kind}_{view}_failures"] = int(np.sum(np.isnan(r)))
    out["windows"] = int(config["windows"])
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--weights", type=Path, default=LIFTER_WEIGHTS)
    parser.add_argument("--compare", type=Path, help="second weights, evaluated on the same windows")
    parser.add_argument("--corpus", type=Path, help="clips of scripts/import_mocap.py (held-out subjects)")
    parser.add_argument("--bodies", type=Path, default=bodies.BODIES_FILE)
    parser.add_argument("--windows", type=int, default=1000, help="windows per held-out group")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--out", type=Path, default=Path("runs/eval_lifter"), help="the trials' table")
    parser.add_argument("--address", default=None, help="a Ray cluster (e.g. auto)")
    parser.add_argument("--workers", type=int, default=None)
    args = parser.parse_args(argv)
    from ttl_drake.sweeps import run_sweep

    torch.set_num_threads(1)
    _, held_people, held_names = train_lifter.split_people(args.bodies)
    groups = train_lifter.eval_groups(args.corpus, held_people)
    print(
        f"held-out groups: {', '.join(groups)}; bodies: {', '.join(held_names) or 'their own'}; "
        f"{args.windows} windows each"
    )
    weights = [("weights", args.weights)] + ([("compare", args.compare)] if args.compare else [])
    configs = [
        {
            "weights": str(path.resolve()),
            "group": name,
            "group_index": j,
            "windows": args.windows,
            "seed": args.seed,
            "corpus": str(args.corpus.resolve()) if args.corpus else "",
            "bodies": str(args.bodies.resolve()),
        }
        for _, path in weights
        for j, name in enumerate(groups)
    ]
    rows = run_sweep(
        "eval_lifter:group_trial",
        configs,
        args.out / "trials.csv",
        paths=[Path(__file__).parent],
        address=args.address,
        workers=args.workers,
        desc="groups",
    )
    for r in rows:
        if r["error"]:
            raise SystemExit(f"{r['group']}: the evaluation failed: {r['error']} (rerun to retry)")
    out = {}
    for label, path in weights:
        mine = {r["group"]: r for r in rows if r["weights"] == str(path.resolve())}
        model = load_lifter(path)
        ms = train_lifter.runtime_per_call(model)
        out[label] = (mine, ms)
        print(f"\n== {path} (W = {model.window}, {model.config()})")
        print("MPJPE [mm], last frame of each window (scale fitted by least squares):")
        results = {g: {k: (r[f"mpjpe_{k}_mm"], r[f"mpjpe_{k}_procrustes_mm"]) for k in ("gt2d", "noisy2d")}
                   for g, r in mine.items()}  # fmt: skip
        n = np.array([r["windows"] for r in mine.values()], float)
        results["all"] = {
            k: tuple(float(np.average([v[k][i] for v in results.values()], weights=n)) for i in range(2))
            for k in ("gt2d", "noisy2d")
        }
        print(train_lifter.format_results(results))
        gt, noisy = results["all"]["gt2d"], results["all"]["noisy2d"]
        print(f"\n{'':46s}{'measured':>10s}{'target':>10s}")
        print(f"{'MPJPE, GT 2D [mm]':46s}{gt[0]:10.1f}{TARGET_GT_2D_MM:10.0f}   (Procrustes {gt[1]:.1f})")
        print(
            f"{'MPJPE, BlazePose-like 2D [mm]':46s}{noisy[0]:10.1f}{TARGET_NOISY_2D_MM:10.0f}"
            f"   (Procrustes {noisy[1]:.1f})"
        )
        for key, label_, note in (
            ("mpjpe_gt2d_no_up_mm", "MPJPE, GT 2D, up input unknown [mm]", "footage without attitude"),
            (
                "mpjpe_noisy2d_no_up_mm",
                "MPJPE, BlazePose-like 2D, up unknown [mm]",
                "footage without attitude",
            ),
            (
                "mpjpe_noisy2d_exact_depth_mm",
                "BlazePose-like 2D at the true depths [mm]",
                "the 2D error's own share",
            ),
        ):
            value = np.average([r[key] for r in mine.values()], weights=n)
            print(f"{label_:46s}{value:10.1f}{'':10s}   ({note})")
        for kind, name in (("gt2d", "GT 2D"), ("noisy2d", "BlazePose-like 2D")):
            for view in VIEWS:
                medians = [r[f"depth_{kind}_{view}_median"] for r in mine.values()]
                count = sum(r[f"depth_{kind}_{view}_n"] for r in mine.values())
                fails = sum(r[f"depth_{kind}_{view}_failures"] for r in mine.values())
                label_ = f"pelvis depth ratio, {name}, {view}"
                print(
                    f"{label_:46s}{np.nanmedian(medians):10.3f}{'1 +- 0.03':>10s}"
                    f"   (median of the groups' medians; {count} windows, {fails} without a fit)"
                )
        print(
            f"{'runtime per call [ms]':46s}{ms:10.2f}{TARGET_RUNTIME_MS:10.1f}"
            f"   (paper: {PAPER_RUNTIME_MS} ms on a TK1 GPU)"
        )
    return out


if __name__ == "__main__":
    main()
