"""Reproduces the paper's Fig. 3 (and, with --fig 4, Fig. 4): localization error against the
initialization state, over many motion clips.

Fig. 3: static subject; camera displacement {0.4, 1.2, 2.0} m x navigation noise {0, 0.04, 0.08,
0.12} m x camera-subject distance 3-11 m. Fig. 4: displacement 1.2 m, noise 0.12 m, the subject
moving within a radius {0, 0.3, 0.5, 1.0, 2.0} m. 2D joints are projected with detector-like noise
(the full grid; rendered frames through BlazePose are `ttl-drake simulate` with the BlazePose
detector); 3D poses from the trained lifter (or --lifter oracle). Runs on Ray (ttl_drake.sweeps:
local by default, ``--address`` for a cluster; resumable: finished trials in OUT/trials.csv are
not run again), prints a table beside the targets, and writes a plot and results.json.

    python scripts/reproduce_fig3.py [--fig 4] [--trials 12] [--lifter oracle] [--out runs/fig3]
        [--corpus runs/mocap] [--full] [--address auto] [--workers N]

``--full`` is the paper's grid: 9 distances (3, 4, ..., 11 m) and 42 trials per cell (the paper's
42 clips; ours cycle). With ``--corpus`` (``scripts/import_mocap.py``) the trials cycle over the
CMU clips of the lifter's held-out subjects (02, 13, 90: never seen in training, like the paper's
test clips) and the DeepMimic held-out clips, on the held-out subjects' bodies; without it, over the
DeepMimic clips below on their own body.
"""

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

# Upright motions, as the paper's (standing, jumping, walking...): a lying body has no stature to fit.
CLIPS = ("walk", "run", "dance_a", "dance_b", "jump", "kick", "punch", "spin", "spinkick")
DISTANCES = (3.0, 5.0, 7.0, 9.0, 11.0)
FULL_DISTANCES = tuple(float(d) for d in range(3, 12))
METHODS = ("errors_in_variables", "anchored", "least_squares", "eq5")  # scale_math.SCALE_METHODS
DEFAULT_METHOD = "errors_in_variables"  # the ScaleEstimator's
# The paper's reference case: Fig. 4's only one, and the one Fig. 3's targets are read at.
KEY_DISPLACEMENT, KEY_NOISE = 1.2, 0.12  # m


def trial_configs(fig: int, trials: int, distances, subjects) -> list[dict]:
    """The grid's trials: each cell's ``trials`` cycle over the (clip, body) subjects."""
    if fig == 3:
        cells = list(itertools.product((0.4, 1.2, 2.0), (0.0, 0.04, 0.08, 0.12), distances, (0.0,)))
    else:
        radii = (0.0, 0.3, 0.5, 1.0, 2.0)
        cells = list(itertools.product((KEY_DISPLACEMENT,), (KEY_NOISE,), distances, radii))
    return [
        {
            "clip": subjects[k % len(subjects)][0],
            "body": subjects[k % len(subjects)][1],
            "distance": d,
            "displacement": disp,
            "nav_noise": noise,
            "moving_radius": radius,
            "seed": hash((disp, noise, d, radius, k)) % 2**31,
        }
        for disp, noise, d, radius in cells
        for k in range(trials)
    ]


def cell_table(rows: list[dict]) -> list[dict]:
    """Medians per grid cell from the trials' rows."""
    cells: dict = {}
    for r in rows:
        cells.setdefault((r["displacement"], r["nav_noise"], r["distance"], r["moving_radius"]), []).append(r)
    table = []
    for key in sorted(cells):
        row = {"displacement": key[0], "nav_noise": key[1], "distance": key[2], "moving_radius": key[3]}
        row["trials"] = len(cells[key])
        for method in METHODS:
            row[method] = {
                "median_error_m": float(np.median([r[f"{method}_error_m"] for r in cells[key]])),
                "median_height_error_m": float(
                    np.median([abs(r[f"{method}_height_error_m"]) for r in cells[key]])
                ),
            }
        table.append(row)
    return table


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--fig", type=int, choices=(3, 4), default=3)
    parser.add_argument("--trials", type=int, default=12, help="trials per cell (clips cycle)")
    parser.add_argument("--full", action="store_true", help="the paper's grid: 9 distances, 42 trials a cell")
    parser.add_argument(
        "--lifter", default="network", help="'network' (models/lifter), 'oracle', or a weights file"
    )
    parser.add_argument("--workers", type=int, default=None, help="local Ray workers (default: all cores)")
    parser.add_argument("--address", default=None, help="a Ray cluster (e.g. auto, ray://head:10001)")
    parser.add_argument("--out", default=None)
    parser.add_argument("--corpus", type=Path, help="CMU clips of scripts/import_mocap.py")
    args = parser.parse_args()
    from ttl_drake.sweeps import run_sweep

    out = Path(args.out or f"runs/fig{args.fig}")
    out.mkdir(parents=True, exist_ok=True)
    subjects = held_out_subjects(args.corpus) if args.corpus else [(c, "") for c in CLIPS]
    print(
        f"{len(subjects)} clips: {', '.join(Path(c).stem + (f' on {b}' if b else '') for c, b in subjects)}"
    )
    trials = 42 if args.full else args.trials
    configs = trial_configs(args.fig, trials, FULL_DISTANCES if args.full else DISTANCES, subjects)
    # One table per lifter: a rerun with another lifter is another sweep, not a resume.
    table_file = out / f"trials_{Path(args.lifter).stem}.csv"
    start = time.perf_counter()
    rows = run_sweep(
        "ttl_drake.localization.experiments:localization_trial",
        configs,
        table_file,
        setup="ttl_drake.localization.experiments:load_trial_lifter",
        setup_args=(args.lifter,),
        address=args.address,
        workers=args.workers,
        desc=f"fig {args.fig}",
    )
    wall = time.perf_counter() - start
    stats = run_sweep.last_stats
    rate = stats["ran"] / wall if stats["ran"] else float("nan")
    print(
        f"{stats['trials']} trials ({stats['already_done']} already in {table_file}, {stats['ran']} run) "
        f"in {wall:.1f} s: {rate:.2f} trials/s"
    )
    failed = [r for r in rows if r["error"]]
    if failed:
        print(f"{len(failed)} trials failed (a rerun runs them again), e.g. {failed[0]['error']}")
    table = cell_table([r for r in rows if not r["error"]])
    (out / "results.json").write_text(
        json.dumps({"lifter": args.lifter, "trials": trials, "sweep": stats, "table": table}, indent=2)
    )
    _print(table, args.fig)
    _plot(table, args.fig, out / f"fig{args.fig}.png")
    print(f"\nwrote {table_file}, {out}/results.json and {out}/fig{args.fig}.png")


def held_out_subjects(corpus: Path) -> list[tuple[str, str]]:
    """(clip, body) of the lifter's held-out groups (``train_lifter.eval_groups``): each clip on
    its own body (CMU ASF clips) or on the held-out bodies in turn."""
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
        "\nmedian localization error [m] (errors in variables / anchored / Eq. 4 least squares / Eq. 5),"
        " median |height error| [m]"
    )
    for row in table:
        methods = [row[m] for m in METHODS]
        errors = " / ".join(f"{m['median_error_m']:.3f}" for m in methods)
        heights = " / ".join(f"{m['median_height_error_m']:.3f}" for m in methods)
        print(
            f"disp {row['displacement']:.1f} noise {row['nav_noise']:.2f} radius {row['moving_radius']:.1f} "
            f"d {row['distance']:4.1f} m: {errors}   height {heights}"
        )
    if fig == 3:
        key = [r for r in table if r["displacement"] == KEY_DISPLACEMENT and r["nav_noise"] == KEY_NOISE]
        near = max(r[DEFAULT_METHOD]["median_error_m"] for r in key if r["distance"] <= 7)
        far = [r[DEFAULT_METHOD]["median_error_m"] for r in key if r["distance"] == 11][0]
        h5 = [r[DEFAULT_METHOD]["median_height_error_m"] for r in key if r["distance"] == 5][0]
        print(
            f"\nTargets ({KEY_DISPLACEMENT:g} m displacement, {KEY_NOISE:g} m noise, static subject,"
            f" {DEFAULT_METHOD}):"
        )
        paper = "(paper: < 1.0 m within 7 m, real scenes)"
        print(f"  median error at 3-7 m: {near:.3f} m   target <= 0.3 m   {paper}")
        print(f"  median error at 11 m:  {far:.3f} m   target <= 0.6 m")
        from ttl_drake.localization.experiments import FRAMES, Trial
        from ttl_drake.localization.scale_math import scale_spread_limit

        # What no unbiased fit beats with these navigation errors, even knowing the poses exactly.
        limit = 0.674 * scale_spread_limit(KEY_NOISE, KEY_DISPLACEMENT, FRAMES) * Trial.height
        print(
            f"  median height error at 5 m: {100 * h5:.1f} cm   target <= 5 cm"
            f"   (limit of unbiased fits {100 * limit:.1f} cm at any distance: scale_spread_limit)"
        )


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
                    [r[DEFAULT_METHOD]["median_error_m"] for r in rows],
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
                [r[DEFAULT_METHOD]["median_error_m"] for r in rows],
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
