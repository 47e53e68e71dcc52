"""Monte Carlo safety sweep: thousands of random viewpoint requests through the mapper's limits
and the planner (ttl_drake/planning/monte_carlo.py), on Ray; 0 violations of the floor, the
minimum distance, vmax, amax and the yaw rate is the target (the paper states the limits, not a figure).

    python scripts/safety_sweep.py [--requests 5000] [--out runs/safety] [--address auto] [--workers N]

Resumable (finished requests in OUT/trials.csv are not run again); prints the violations, the
extremes beside the limits, and writes safety.png (the extremes' histograms).
"""

import argparse
import math
from pathlib import Path

import numpy as np

from ttl_drake.planning.monte_carlo import CONFIG, LIMITS
from ttl_drake.sweeps import run_sweep


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--requests", type=int, default=5000)
    parser.add_argument("--out", type=Path, default=Path("runs/safety"))
    parser.add_argument("--address", default=None, help="a Ray cluster (e.g. auto)")
    parser.add_argument("--workers", type=int, default=None)
    args = parser.parse_args()
    rows = run_sweep(
        "ttl_drake.planning.monte_carlo:safety_trial",
        [{"seed": s} for s in range(args.requests)],
        args.out / "trials.csv",
        address=args.address,
        workers=args.workers,
        desc="requests",
    )
    stats = run_sweep.last_stats
    failed = [r for r in rows if r["error"]]
    if failed:
        print(f"{len(failed)} requests raised (counted as violations), e.g. {failed[0]['error']}")
    rows = [r for r in rows if not r["error"]]
    feasible = [r for r in rows if r["feasible"]]
    held = sum(bool(r["held"]) for r in rows if not r["feasible"])
    violations = sum(int(r["violations"]) for r in rows) + len(failed)
    print(
        f"{len(rows)} requests ({stats['already_done']} from the table, {stats['ran']} run in "
        f"{stats['wall_s']:.1f} s): {len(feasible)} feasible, {len(rows) - len(feasible)} infeasible "
        f"({held} of them held the old trajectory)"
    )
    lim = CONFIG.limits
    worst = {
        "min altitude [m]": (min(r["min_altitude_m"] for r in feasible), f">= {lim.min_altitude}"),
        "min distance to subject [m]": (
            min(r["min_distance_m"] for r in feasible),
            f">= {LIMITS.min_distance}",
        ),
        "max speed [m/s]": (max(r["max_speed_m_s"] for r in feasible), f"<= {lim.max_speed}"),
        "max acceleration [m/s^2]": (
            max(r["max_acceleration_m_s2"] for r in feasible),
            f"<= {lim.max_acceleration}",
        ),
        "max yaw rate [rad/s]": (max(r["max_yaw_rate_rad_s"] for r in feasible), f"<= {lim.max_yaw_rate}"),
    }
    for name, (value, target) in worst.items():
        print(f"  worst {name:30s} {value:8.4f}   target {target}")
    print(
        f"  violations: {violations}   target 0   "
        "(paper: the same limits, 1 m floor, 1.5 m/s, 2.5 m/s^2; the yaw rate limit is ours)"
    )
    _plot(feasible, args.out / "safety.png")
    print(f"wrote {args.out}/trials.csv and {args.out}/safety.png")
    return 1 if violations else 0


def _plot(rows, filename):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lim = CONFIG.limits
    panels = (
        ("min_altitude_m", "lowest altitude [m]", lim.min_altitude),
        ("min_distance_m", "closest to the subject [m]", LIMITS.min_distance),
        ("max_speed_m_s", "fastest [m/s]", lim.max_speed),
        ("max_acceleration_m_s2", "largest acceleration [m/s^2]", lim.max_acceleration),
        ("max_yaw_rate_rad_s", "fastest yaw [rad/s]", lim.max_yaw_rate),
    )
    fig, axes = plt.subplots(1, len(panels), figsize=(20, 3.2))
    for ax, (key, label, limit) in zip(axes, panels, strict=True):
        values = np.array([r[key] for r in rows if math.isfinite(r[key])])
        ax.hist(values, bins=60, color="#2f7de1")
        ax.axvline(limit, color="red", label="limit")
        ax.set(xlabel=label, ylabel="plans")
        ax.legend()
    fig.suptitle(f"{len(rows)} feasible plans of random viewpoint requests")
    fig.tight_layout()
    filename.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(filename, dpi=90)


if __name__ == "__main__":
    raise SystemExit(main())
