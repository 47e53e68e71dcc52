"""Fits the autopilot model (``ttl_drake/control/autopilot_model.py``) to how a real autopilot flew.

Input: recordings of targets sent against the autopilot's own telemetry, either from
``scripts/replay_targets_sitl.py`` (``replay.npz``) or from a ``ttl-drake fly`` run folder
(``signals.npz``: ``targets_sent`` and ``vehicle_state``). Each is replayed through the model from
the vehicle's measured state at the first target; the velocity of the model is compared with the
measured one. The response lags (``attitude_tc``, ``response_delay``) are fitted on a grid by the
velocity error over all recordings; the script prints, per recording, the top speed of the
targets, the measured one and the model's (default and fitted parameters), beside the 20 %
agreement the tests hold the model to, and exits 1 if the fitted model misses it anywhere::

    python scripts/fit_autopilot_model.py --autopilot ardupilot runs/replay_*/replay.npz
    python scripts/fit_autopilot_model.py --autopilot px4 runs/flight/signals.npz
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from ttl_drake.control.autopilot_model import (  # noqa: E402
    ArduCopterGuided,
    Px4Offboard,
    simulate_targets,
    state_velocity,
)
from ttl_drake.control.tracking_controller import make_setpoint  # noqa: E402

# The model's top speed must be within this of the measured one (the tests' criterion).
AGREEMENT = 0.20
# Speeds are compared after a moving average of this many seconds (both SITL's and the model's).
SMOOTHING = 0.5


@dataclasses.dataclass
class Recording:
    name: str
    sent_t: np.ndarray  # (N,) [s]
    sent: np.ndarray  # (N, 9) p, v, a in W
    measured_t: np.ndarray  # (M,)
    measured: np.ndarray  # (M, 6) p, v in W


def load(path: Path) -> Recording:
    d = np.load(path)
    if "sent" in d:
        return Recording(str(path), d["sent_t"], d["sent"], d["measured_t"], d["measured"])
    state = d["vehicle_state"]
    return Recording(
        str(path),
        d["targets_sent_t"],
        d["targets_sent"][:, :9],
        d["vehicle_state_t"],
        np.column_stack([state[:, 0:3], state[:, 6:9]]),
    )


def _smooth(t: np.ndarray, v: np.ndarray, window: float = SMOOTHING) -> np.ndarray:
    """A centred moving average over ``window`` seconds: PX4 SIH's LOCAL_POSITION_NED carries
    0.2-0.35 m/s of noise at a hover, which a top speed would otherwise measure."""
    n = max(1, int(round(window / np.median(np.diff(t)))))
    kernel = np.ones(n) / n
    return np.column_stack([np.convolve(v[:, k], kernel, mode="same") for k in range(v.shape[1])])


def evaluate(params, rec: Recording, v_max: float, a_max: float) -> dict:
    """The model flown on a recording's targets: top speeds and the velocity error."""
    t0 = rec.sent_t[0]
    k0 = int(np.searchsorted(rec.measured_t, t0))
    start = rec.measured[min(k0, len(rec.measured) - 1)]
    targets = np.array([make_setpoint(x[0:3], x[3:6], x[6:9]) for x in rec.sent])
    t, x = simulate_targets(params, rec.sent_t - t0, targets, (start[0:3], 0.0), v_max, a_max)
    window = (rec.measured_t >= t0) & (rec.measured_t <= rec.sent_t[-1])
    mt = rec.measured_t[window] - t0
    v_model = _smooth(mt, np.column_stack([np.interp(mt, t, state_velocity(x)[:, k]) for k in range(3)]))
    v_meas = _smooth(mt, rec.measured[window, 3:6])
    return {
        "targets": float(np.linalg.norm(rec.sent[:, 3:6], axis=1).max()),
        "measured": float(np.linalg.norm(v_meas, axis=1).max()),
        "model": float(np.linalg.norm(v_model, axis=1).max()),
        "velocity_rms": float(np.sqrt(np.mean(np.sum((v_model - v_meas) ** 2, axis=1)))),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("recordings", nargs="+", type=Path)
    parser.add_argument("--autopilot", choices=("ardupilot", "px4"), required=True)
    parser.add_argument("--max-speed", type=float, default=1.5, help="WPNAV_SPEED / MPC_XY_VEL_MAX set [m/s]")
    parser.add_argument("--max-acceleration", type=float, default=2.5, help="WPNAV_ACCEL set [m/s^2]")
    args = parser.parse_args()
    recordings = [load(p) for p in args.recordings]
    default = ArduCopterGuided() if args.autopilot == "ardupilot" else Px4Offboard()
    grid = {
        "attitude_tc": np.arange(0.05, 0.81, 0.05),
        "response_delay": np.arange(0.0, 0.151, 0.025),
    }
    best, best_cost = default, np.inf
    for values in itertools.product(*grid.values()):
        params = dataclasses.replace(default, **dict(zip(grid, values, strict=True)))
        cost = sum(
            evaluate(params, r, args.max_speed, args.max_acceleration)["velocity_rms"] ** 2
            for r in recordings
        )
        if cost < best_cost:
            best, best_cost = params, cost
    print(
        f"{args.autopilot}: fitted attitude_tc {best.attitude_tc:.3f} s, response_delay "
        f"{best.response_delay:.3f} s (defaults {default.attitude_tc}, {default.response_delay})"
    )
    print(
        f"{'recording':60s} {'targets':>8s} {'SITL':>6s} {'model':>6s} {'fitted':>6s} {'v rms':>6s}  target"
    )
    missed = 0
    for rec in recordings:
        d = evaluate(default, rec, args.max_speed, args.max_acceleration)
        f = evaluate(best, rec, args.max_speed, args.max_acceleration)
        ok = abs(f["model"] / f["measured"] - 1.0) <= AGREEMENT
        missed += not ok
        speeds = f"{d['targets']:8.2f} {d['measured']:6.2f} {d['model']:6.2f} {f['model']:6.2f}"
        verdict = "ok" if ok else "MISSED"
        print(f"{rec.name[-60:]:60s} {speeds} {f['velocity_rms']:6.3f}  within {AGREEMENT:.0%}: {verdict}")
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
