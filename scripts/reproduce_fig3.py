"""Reproduces the paper's Fig. 3 (and, with --fig 4, Fig. 4): localization error against the
initialization state, over many motion clips.

Fig. 3: static subject; camera displacement {0.4, 1.2, 2.0} m x navigation noise {0, 0.04, 0.08,
0.12} m x camera-subject distance 3-11 m. Fig. 4: displacement 1.2 m, noise 0.12 m, the subject
moving within a radius {0, 0.3, 0.5, 1.0, 2.0} m. 2D joints are projected with detector-like noise
(the full grid; rendered frames through BlazePose are `ttl-drake simulate` with the BlazePose
detector); 3D poses from the trained lifter (or --lifter oracle). Runs on a process pool, prints a
table beside the targets, and writes a plot and results.json.

    python scripts/reproduce_fig3.py [--fig 4] [--trials 20] [--lifter oracle] [--out runs/fig3]
        [--corpus runs/mocap]

With ``--corpus`` (``scripts/import_mocap.py``) the trials cycle over the CMU clips of the lifter's
held-out subjects (02, 13, 90: never seen in training, like the paper's test clips) and the
DeepMimic held-out clips, on the held-out subjects' bodies; without it, over the DeepMimic clips
below on their own body.
"""

import argparse
import itertools
import json
import os
from multiprocessing import Pool
from pathlib import Path

import numpy as np
from tqdm import tqdm

# Upright motions, as the paper's (standing, jumping, walking...): a lying body has no stature to fit.
CLIPS = ("walk", "run", "dance_a", "dance_b", "jump", "kick", "punch", "spin", "spinkick")
DISTANCES = (3.0, 5.0, 7.0, 9.0, 11.0)
_lifter = None


def _init(lifter_choice):
    global _lifter
    import torch

    torch.set_num_threads(1)
    if lifter_choice != "oracle":
        from ttl_drake.perception.lifter import load_lifter

        _lifter = load_lifter(None if lifter_choice == "network" else lifter_choice)


def _run(trial):
    from ttl_drake.localization.experiments import run_trial

    return trial, run_trial(trial, _lifter)


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--fig", type=int, choices=(3, 4), default=3)
    parser.add_argument("--trials", type=int, default=12, help="trials per cell (clips cycle)")
    parser.add_argument(
        "--lifter", default="network", help="'network' (models/lifter), 'oracle', or a weights file"
    )
    parser.add_argument("--workers", type=int, default=os.cpu_count())
    parser.add_argument("--out", default=None)
    parser.add_argument("--corpus", type=Path, help="CMU clips of scripts/import_mocap.py")
    args = parser.parse_args()
    from ttl_drake.localization.experiments import Trial

    out = Path(args.out or f"runs/fig{args.fig}")
    out.mkdir(parents=True, exist_ok=True)
    if args.fig == 3:
        cells = list(itertools.product((0.4, 1.2, 2.0), (0.0, 0.04, 0.08, 0.12), DISTANCES, (0.0,)))
    else:
        cells = list(itertools.product((1.2,), (0.12,), DISTANCES, (0.0, 0.3, 0.5, 1.0, 2.0)))
    subjects = held_out_subjects(args.corpus) if args.corpus else [(c, "") for c in CLIPS]
    print(
        f"{len(subjects)} clips: {', '.join(Path(c).stem + (f' on {b}' if b else '') for c, b in subjects)}"
    )
    trials = [
        Trial(
            subjects[k % len(subjects)][0],
            d,
            disp,
            noise,
            radius,
            seed=hash((disp, noise, d, radius, k)) % 2**31,
            body=subjects[k % len(subjects)][1],
        )
        for disp, noise, d, radius in cells
        for k in range(args.trials)
    ]
    results = {}
    with Pool(args.workers, initializer=_init, initargs=(args.lifter,)) as pool:
        for trial, r in tqdm(pool.imap_unordered(_run, trials, chunksize=8), total=len(trials), unit="trial"):
            key = (trial.displacement, trial.nav_noise, trial.distance, trial.moving_radius)
            results.setdefault(key, []).append(r)
    table = []
    for key in sorted(results):
        row = {"displacement": key[0], "nav_noise": key[1], "distance": key[2], "moving_radius": key[3]}
        for method in ("anchored", "least_squares", "eq5"):
            pos = [r[method][0] for r in results[key]]
            hgt = [abs(r[method][1]) for r in results[key]]
            row[method] = {
                "median_error_m": float(np.median(pos)),
                "median_height_error_m": float(np.median(hgt)),
            }
        table.append(row)
    (out / "results.json").write_text(
        json.dumps({"lifter": args.lifter, "trials": args.trials, "table": table}, indent=2)
    )
    _print(table, args.fig)
    _plot(table, args.fig, out / f"fig{args.fig}.png")
    print(f"\nwrote {out}/results.json and {out}/fig{args.fig}.png")


def held_out_subjects(corpus: Path) -> list[tuple[str, str]]:
    """(clip, body) of the lifter's held-out groups (``train_lifter.eval_groups``): each clip on
    its own body (CMU ASF clips) or on the held-out bodies in turn."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import train_lifter

    _, _, held_names = train_lifter.split_people(train_lifter.bodies.BODIES_FILE)
    out = []
    for clips, people in train_lifter.eval_groups(corpus, np.zeros((1, 15))).values():
        for c in clips:
            body = held_names[len(out) % len(held_names)] if people is not None and held_names else ""
            out.append((str(c), body))
    return out


def _print(table, fig):
    print(
        "\nmedian localization error [m] (anchored / Eq. 4 least squares / Eq. 5), median |height error| [m]"
    )
    for row in table:
        methods = [row[m] for m in ("anchored", "least_squares", "eq5")]
        errors = " / ".join(f"{m['median_error_m']:.3f}" for m in methods)
        heights = " / ".join(f"{m['median_height_error_m']:.3f}" for m in methods)
        print(
            f"disp {row['displacement']:.1f} noise {row['nav_noise']:.2f} radius {row['moving_radius']:.1f} "
            f"d {row['distance']:4.1f} m: {errors}   height {heights}"
        )
    if fig == 3:
        key = [r for r in table if r["displacement"] == 1.2 and r["nav_noise"] == 0.12]
        near = max(r["anchored"]["median_error_m"] for r in key if r["distance"] <= 7)
        far = [r["anchored"]["median_error_m"] for r in key if r["distance"] == 11][0]
        h5 = [r["anchored"]["median_height_error_m"] for r in key if r["distance"] == 5][0]
        print("\nTargets (1.2 m displacement, 0.12 m noise, static subject, anchored estimator):")
        paper = "(paper: < 1.0 m within 7 m, real scenes)"
        print(f"  median error at 3-7 m: {near:.3f} m   target <= 0.3 m   {paper}")
        print(f"  median error at 11 m:  {far:.3f} m   target <= 0.6 m")
        print(f"  median height error at 5 m: {100 * h5:.1f} cm   target <= 5 cm")


def _plot(table, fig, filename):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if fig == 3:
        groups = sorted({r["displacement"] for r in table})
        fig_, axes = plt.subplots(1, len(groups), figsize=(5 * len(groups), 4), sharey=True)
        for ax, disp in zip(np.atleast_1d(axes), groups, strict=True):
            for noise in sorted({r["nav_noise"] for r in table}):
                rows = [r for r in table if r["displacement"] == disp and r["nav_noise"] == noise]
                ax.plot(
                    [r["distance"] for r in rows],
                    [r["anchored"]["median_error_m"] for r in rows],
                    "o-",
                    label=f"noise {noise:.2f} m",
                )
            ax.set(title=f"displacement {disp} m", xlabel="camera-subject distance [m]")
        np.atleast_1d(axes)[0].set_ylabel("median localization error [m]")
        np.atleast_1d(axes)[0].legend()
    else:
        fig_, ax = plt.subplots(figsize=(6, 4))
        for radius in sorted({r["moving_radius"] for r in table}):
            rows = [r for r in table if r["moving_radius"] == radius]
            ax.plot(
                [r["distance"] for r in rows],
                [r["anchored"]["median_error_m"] for r in rows],
                "o-",
                label=f"radius {radius} m",
            )
        ax.set(
            xlabel="camera-subject distance [m]",
            ylabel="median localization error [m]",
            title="Fig. 4: moving subject",
        )
        ax.legend()
    fig_.tight_layout()
    fig_.savefig(filename, dpi=90)


if __name__ == "__main__":
    main()
