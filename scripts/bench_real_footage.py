"""Real people on real footage: ``localize`` on recordings with an independent 3D reference.

Each RECORDING is a folder in the recording format (ttl_drake/localization/offline.py) with a
``ground_truth.csv`` made independently of the method under test (e.g. the pelvis triangulated from
every view of a calibrated multi-camera capture: scripts/make_real_recording.py). Each is run
through the same LeafSystems as ``ttl-drake localize``, then scored here from its
``localization.csv`` against the reference: pelvis error median / p95 / max over the fixes, height
error, fixes, time to the first fix (seconds of footage). Every figure is printed beside its
target (issue "Real people"), exit 1 when one is missed. ``--sim`` adds the default scenario's
localization figures (rendered pixels, the same code) so real and simulated stand side by side.

Mark the recordings kept out of tuning with ``--held-out NAME`` (their figures are printed under
that label: look at them, never tune on them).

    .venv/bin/python scripts/bench_real_footage.py /work/data/real/multiperson_full \\
        /work/data/real/multiperson_15 --out runs/bench_real
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from ttl_drake.localization.offline import LoadRecording, LocalizeRecording

# Targets (issue "Real people on real footage", done-when).
MEDIAN_TARGET_M = 0.15
MAX_TARGET_M = 0.5
HEIGHT_TARGET = 0.05  # relative
# The paper reports no localization figure on real footage (its Table I is height, simulated).
PAPER = "-"


def score(folder: Path, out: Path, progress: bool) -> dict:
    """Localizes one recording and scores it against its ground_truth.csv."""
    rec = LoadRecording(folder)
    if rec.ground_truth is None:
        raise SystemExit(f"{folder}: no ground_truth.csv, nothing to score against")
    summary = LocalizeRecording(folder, out, progress=progress)
    with open(out / "localization.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["status"] == "localized"]
    t0 = float(rec.times[0])
    result = {
        "frames": summary["frames"],
        "footage_s": float(rec.times[-1] - rec.times[0]),
        "person_found": summary["person_found_fraction"],
        "fixes": len(rows),
    }
    if not rows:
        result["no_fix"] = summary.get("no_fix")
        return result
    t = np.array([float(r["t"]) for r in rows])
    est = np.array([[float(r[k]) for k in "xyz"] for r in rows])
    gt = rec.ground_truth
    pelvis = np.column_stack([np.interp(t, gt[:, 0], gt[:, k]) for k in (1, 2, 3)])
    error = np.linalg.norm(est - pelvis, axis=1)
    height_true = float(np.median(gt[:, 4]))
    height = float(rows[-1]["height"])
    result.update(
        first_fix_s=float(t[0] - t0),
        median_m=float(np.median(error)),
        p95_m=float(np.percentile(error, 95)),
        max_m=float(error.max()),
        height_m=height,
        height_true_m=height_true,
        height_error=height / height_true - 1.0,
    )
    return result


def simulated(out: Path) -> dict:
    """The default scenario's localization figures (a 20 s simulation on rendered pixels)."""
    from ttl_drake.scenario import LoadScenario
    from ttl_drake.simulate import run_simulation

    loc = run_simulation(LoadScenario(), out, progress=False)["localization"]
    error = loc.get("position_error_m") or {}
    height, true = loc.get("height_estimate_m"), loc.get("height_true_m")
    return {
        "median_m": error.get("median"),
        "max_m": error.get("max"),
        "height_error": None if height is None else height / true - 1.0,
        "first_fix_s": loc.get("first_localized_s"),
    }


def table(name: str, r: dict, held_out: bool) -> list[bool]:
    """Prints one recording's figures beside their targets; the list of pass/fail."""
    label = f"{name} (held out of tuning)" if held_out else name
    print(f"\n{label}: {r['frames']} frames, {r['footage_s']:.2f} s, person found {r['person_found']:.0%}")
    print(f"  {'figure':28s} {'measured':>10s} {'target':>10s} {'paper':>6s}")
    checks = []

    def row(what, value, target, ok, fmt="{:.3f}"):
        shown = "none" if value is None else fmt.format(value)
        print(f"  {what:28s} {shown:>10s} {target:>10s} {PAPER:>6s}  {'ok' if ok else 'MISSED'}")
        checks.append(ok)

    row("fixes", r["fixes"], ">= 1", r["fixes"] >= 1, "{:d}")
    if r["fixes"] == 0:
        print(f"  no fix: {r.get('no_fix')}")
        return checks
    row("first fix [s of footage]", r["first_fix_s"], "(report)", True)
    row("pelvis error median [m]", r["median_m"], f"<= {MEDIAN_TARGET_M}", r["median_m"] <= MEDIAN_TARGET_M)
    row("pelvis error p95 [m]", r["p95_m"], "(report)", True)
    row("pelvis error max [m]", r["max_m"], f"<= {MAX_TARGET_M}", r["max_m"] <= MAX_TARGET_M)
    row(
        f"height [m] (true {r['height_true_m']:.3f})",
        r["height_m"],
        f"+-{HEIGHT_TARGET:.0%}",
        abs(r["height_error"]) <= HEIGHT_TARGET,
    )
    print(f"  height error {r['height_error']:+.1%}")
    return checks


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("recordings", nargs="+", type=Path, help="recording folders with ground_truth.csv")
    parser.add_argument("--out", type=Path, default=Path("runs/bench_real_footage"), help="output folder")
    parser.add_argument("--held-out", action="append", default=[], help="a recording name kept out of tuning")
    parser.add_argument("--sim", action="store_true", help="also the default scenario's figures (simulated)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    results, checks = {}, []
    for folder in args.recordings:
        name = folder.name
        print(f"localizing {name} ...", flush=True)
        results[name] = score(folder, args.out / name, not args.quiet)
        checks += table(name, results[name], name in args.held_out)
    if args.sim:
        print("\nsimulating the default scenario for the simulated figures ...", flush=True)
        results["simulated_default"] = sim = simulated(args.out / "simulated_default")
        print("\nside by side (real | simulated default scenario):")
        for key in ("median_m", "max_m", "height_error", "first_fix_s"):
            real = ", ".join(
                "none" if r.get(key) is None else f"{r[key]:.3f}"
                for n, r in results.items()
                if n != "simulated_default"
            )
            print(f"  {key:14s} {real} | {sim.get(key)}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=2))
    missed = checks.count(False)
    results_file = args.out / "results.json"
    print(f"\n{len(checks) - missed} of {len(checks)} figures meet their targets; results: {results_file}")
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
