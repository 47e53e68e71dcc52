"""Benchmark the min-snap planner on a 10-waypoint trajectory (paper Table I: planning 33.87 ms).

The problem: a camera 4 m from a subject swings 150 deg around it and climbs 1 m; Eq. 10 with
N = 10 interpolated points gives 10 waypoints after the start (10 segments), timed by the
trapezoidal profile, rest at both ends; x, y, z and yaw. Measured:

* our documented path ``solve_min_snap``: the knot-derivative form (derivatives at the knots as
  unknowns, an unconstrained QP), one MathematicalProgram for all four dimensions built once per
  layout, solved by ``pydrake.solvers.Solve``; and the same program given to ``ClarabelSolver``;
* the full form (Eq. 15 as written, coefficients as unknowns): its numpy KKT
  ``solve_min_snap_kkt``, and a fresh MathematicalProgram of it, split into building the numpy
  Q / A, building the program and solving it (``Solve``'s pick, or Clarabel);
* the full ``plan_min_snap`` (the feasibility loop) on the three paths, a new request each call
  (as the planner gets them), from rest and from a moving start;
* a tracking replan through ``plan_viewpoint`` with the default follower timing
  (``FollowerTiming``: the follower's path, then min-snap through its knots);
* the PyPI ``minsnap-trajectories`` package on the same problem (degree 7, derivatives 0..3
  continuous, the same end conditions; its closed-form Bry-Roy solver), with the snap cost of its
  result compared to ours.

Usage: ``python scripts/bench_planning.py [--repeats N]``. BLAS is limited to one thread (set
before numpy loads): on this 2-core machine shared with other jobs, OpenBLAS's threads make
these small solves up to 100x slower and noisy.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import importlib.metadata  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from pydrake.solvers import ClarabelSolver, MathematicalProgram, Solve  # noqa: E402

from ttl_drake.planning.messages import ViewpointRequest  # noqa: E402
from ttl_drake.planning.min_snap import (  # noqa: E402
    _SOLVER_OPTIONS,
    KinematicLimits,
    min_snap_qp,
    plan_min_snap,
    snap_hessian,
    solve_min_snap,
    solve_min_snap_kkt,
    trajectory_from_coefficients,
    trapezoidal_segment_times,
)
from ttl_drake.planning.planner import FollowerTiming, PlannerConfig, plan_viewpoint  # noqa: E402
from ttl_drake.planning.waypoints import slerp_waypoints  # noqa: E402

TARGET_MS = 1.5  # issue 12: a full plan (the feasibility loop included)
PAPER_MS = 33.87


def _problem(swing_deg: float = 150.0):
    subject = np.array([0.0, 0.0, 1.0])
    start = np.array([4.0, 0.0, 2.0])
    angle = math.radians(swing_deg)
    goal = subject + np.array([4.0 * math.cos(angle), 4.0 * math.sin(angle), 2.0])
    positions = slerp_waypoints(start, goal, subject, 10, min_distance=2.0, min_altitude=1.0)
    yaw = np.pi + np.linspace(0.0, angle, 11)  # nose toward the subject
    waypoints = np.column_stack([np.vstack([start, positions]), yaw])
    durations = trapezoidal_segment_times(waypoints, KinematicLimits())
    return waypoints, durations, np.zeros((3, 4))


def _flown(result):
    """A plan as the planner uses it: with its PiecewisePolynomial, which ``MinSnapResult`` builds
    on first use (so the timings include it)."""
    result.trajectory  # noqa: B018  (built on first read)
    return result


def _median_ms(fn, repeats: int, inputs=None) -> tuple[float, object]:
    """Median time of ``fn()``, or of ``fn(*inputs[i % len(inputs)])``: a different request each
    call, as the planner gets them (a cached program then updates its coefficients every time)."""
    calls = [()] if inputs is None else inputs
    fn(*calls[0])  # warm up (imports, first-call allocation)
    times = []
    for i in range(repeats):
        args = calls[(i + 1) % len(calls)]
        start = time.perf_counter()
        out = fn(*args)
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times)), out


def _snap_cost(local_coefficients: np.ndarray, durations: np.ndarray) -> float:
    """J of coefficients in local seconds (M, dims, n + 1), via the normalized-time Hessian."""
    q_hat = snap_hessian(local_coefficients.shape[2] - 1)
    total = 0.0
    for segment, duration in zip(local_coefficients, durations, strict=True):
        normalized = segment * duration ** np.arange(segment.shape[1])
        total += float(np.einsum("dj,jk,dk->", normalized, q_hat, normalized)) / duration**7
    return total


def _program_parts(waypoints, durations, start, solver=None):
    """Times (ms) of the three stages inside ``solve_min_snap`` (``solver``: instead of Solve)."""
    t0 = time.perf_counter()
    q, a, d, _ = min_snap_qp(durations, waypoints, start)
    eye = np.eye(d.shape[1])
    hessian, constraint = 2.0 * np.kron(eye, q), np.kron(eye, a)
    t1 = time.perf_counter()
    prog = MathematicalProgram()
    p = prog.NewContinuousVariables(hessian.shape[0], "p")
    prog.AddQuadraticCost(hessian, np.zeros(hessian.shape[0]), p, is_convex=True)
    prog.AddLinearEqualityConstraint(constraint, d.T.ravel(), p)
    t2 = time.perf_counter()
    result = Solve(prog, None, _SOLVER_OPTIONS) if solver is None else solver.Solve(prog)
    t3 = time.perf_counter()
    assert result.is_success()
    solution = result.GetSolution(p).reshape(d.shape[1], len(durations), -1).transpose(1, 0, 2)
    return np.array([t1 - t0, t2 - t1, t3 - t2]) * 1e3, hessian.shape[0], constraint.shape[0], solution


def _minsnap_trajectories(waypoints, durations, start):
    """The same problem with minsnap-trajectories; None when the package is not installed."""
    try:
        import minsnap_trajectories as ms
    except ImportError:
        return None
    times = np.concatenate([[0.0], np.cumsum(durations)])
    refs = [
        ms.Waypoint(
            time=float(times[0]),
            position=waypoints[0],
            velocity=start[0],
            acceleration=start[1],
            jerk=start[2],
        )
    ]
    refs += [
        ms.Waypoint(time=float(t), position=w) for t, w in zip(times[1:-1], waypoints[1:-1], strict=True)
    ]
    zero = np.zeros(waypoints.shape[1])
    refs.append(
        ms.Waypoint(
            time=float(times[-1]), position=waypoints[-1], velocity=zero, acceleration=zero, jerk=zero
        )
    )

    def run():
        return ms.generate_trajectory(refs, degree=7, idx_minimized_orders=4, num_continuous_orders=4)

    return ms, run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30, help="timed repeats per measurement")
    args = parser.parse_args()
    repeats = args.repeats

    waypoints, durations, start = _problem()
    print(f"problem: {len(durations)} segments (10 waypoints after the start), x y z yaw, degree 7, C4")
    print(f"segment times {np.round(durations, 2)} s, total {durations.sum():.2f} s")

    program_ms, (coefficients, cost, solver_name) = _median_ms(
        lambda: solve_min_snap(durations, waypoints, start), repeats
    )
    clarabel = ClarabelSolver()
    cached_ms, _ = _median_ms(lambda: solve_min_snap(durations, waypoints, start, solver=clarabel), repeats)
    fast_ms, (fast_coefficients, fast_cost) = _median_ms(
        lambda: solve_min_snap_kkt(durations, waypoints, start), repeats
    )
    parts = np.median(
        [_program_parts(waypoints, durations, start)[0] for _ in range(max(3, repeats // 3))], axis=0
    )
    _, num_vars, num_rows, full_solution = _program_parts(waypoints, durations, start)
    clarabel_ms = np.median(
        [_program_parts(waypoints, durations, start, clarabel)[0][2] for _ in range(repeats)]
    )
    # The planner's case: every request is new (here the swing varies by up to a degree), so the
    # cached program's costs are updated on every call.
    requests = [(_problem(150.0 + 0.1 * k)[0],) for k in range(-5, 6)]
    plan_ms, plan = _median_ms(lambda w: _flown(plan_min_snap(w, start, 0.0)), repeats, requests)
    plan_clarabel_ms, _ = _median_ms(
        lambda w: _flown(plan_min_snap(w, start, 0.0, solver="clarabel")), repeats, requests
    )
    plan_fast_ms, _ = _median_ms(
        lambda w: _flown(plan_min_snap(w, start, 0.0, solver="kkt")), repeats, requests
    )
    # A replan in flight: the drone already moving (0.6 m/s along, 0.3 m/s sideways, accelerating),
    # so each stretch of the feasibility loop needs a new solve.
    moving = np.array([[-0.1, 0.6, 0.3, 0.2], [0.3, 0.2, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    moving_ms, plan_moving = _median_ms(lambda w: _flown(plan_min_snap(w, moving, 0.0)), repeats, requests)

    # A tracking replan with the default follower timing (FollowerTiming): the drone cruising at
    # 1 m/s, its moving viewpoint 1 m ahead and 0.3 m aside at 1.1 m/s, a slightly new one each
    # call: the follower's 2 s path, then min-snap through its 4 knots and the braking segment.
    tracking = PlannerConfig(
        limits=KinematicLimits(max_speed=1.5, max_acceleration=1.0), follower=FollowerTiming()
    )
    cruising = np.zeros((4, 4))
    cruising[0, :3], cruising[1, :3] = [0.0, 0.0, 2.0], [1.0, 0.0, 0.0]
    viewpoints = [
        (
            ViewpointRequest(
                np.array([1.0, 0.3 + 0.01 * k, 2.0]),
                0.0,
                np.array([1.0, -3.5, 1.0]),
                k,
                0.0,
                np.array([1.1, 0.0, 0.0]),
                0.0,
            ),
        )
        for k in range(-5, 6)
    ]
    tracking_ms, plan_tracking = _median_ms(
        lambda r: _flown(plan_viewpoint(cruising, 0.0, r, tracking)), repeats, viewpoints
    )
    new_request = "a new request each call"
    rows = [
        (f"solve_min_snap: the knot-derivative MathematicalProgram + Solve -> {solver_name}", program_ms),
        ("solve_min_snap: the same program given to ClarabelSolver", cached_ms),
        ("solve_min_snap_kkt: the full form's numpy KKT (coefficients as unknowns)", fast_ms),
        (f"the full form in a fresh MathematicalProgram ({num_vars} vars, {num_rows} equalities):", np.nan),
        ("  numpy Q, A (min_snap_qp + kron)", parts[0]),
        ("  building the MathematicalProgram", parts[1]),
        ("  Solve -> EqConstrainedQP (null-space branch: Q is only semidefinite)", parts[2]),
        ("  or ClarabelSolver().Solve (sparse IPM)", clarabel_ms),
        (
            f"plan_min_snap, the planner's default (program), from rest ({plan.iterations} timings, one"
            f" solve: a stretch from rest keeps the solution; {new_request})",
            plan_ms,
        ),
        (f"plan_min_snap, program + Clarabel, from rest ({new_request})", plan_clarabel_ms),
        (f"plan_min_snap, full-form KKT, from rest ({new_request})", plan_fast_ms),
        (
            f"plan_min_snap, the planner's default, from a moving start ({plan_moving.iterations} timings,"
            f" a solve each; {new_request})",
            moving_ms,
        ),
        (
            f"plan_viewpoint, a tracking replan with the follower timing ({len(plan_tracking.segment_times)}"
            f" segments; {new_request})",
            tracking_ms,
        ),
    ]
    peer = _minsnap_trajectories(waypoints, durations, start)
    if peer is not None:
        ms, run = peer
        peer_ms, peer_traj = _median_ms(run, repeats)
        version = importlib.metadata.version("minsnap-trajectories")
        rows.append((f"minsnap-trajectories {version} generate_trajectory (closed-form)", peer_ms))

    print(f"\n{'measurement':<100} {'ours ms':>9} {'target':>7} {'paper':>7}")
    for label, value in rows:
        if np.isnan(value):
            print(label)
        else:
            print(f"{label:<100} {value:9.3f} {TARGET_MS:7.1f} {PAPER_MS:7.2f}")
    if peer is not None:
        for label, value in (
            ("from rest", plan_ms),
            ("from a moving start", moving_ms),
            ("tracking (follower timing)", tracking_ms),
        ):
            target = "meets" if value <= TARGET_MS else "misses"
            peer_verdict = "faster" if value < peer_ms else "slower"
            print(
                f"planner's full plan {label}: {value:.3f} ms: {target} the target {TARGET_MS} ms;"
                f" {peer_verdict} than the peer's single solve ({peer_ms:.3f} ms, x{peer_ms / value:.1f})"
            )

    ours = trajectory_from_coefficients(coefficients, durations)
    times = np.linspace(0.0, durations.sum(), 400)
    print(f"\nsolver picked by Solve: {solver_name}")
    print(
        "full-form KKT vs the program: max coefficient diff "
        f"{np.abs(fast_coefficients - coefficients).max():.2e}"
    )
    print(f"snap cost J: program {cost:.9g}, KKT {fast_cost:.9g}")
    print(
        "knot-derivative program vs the full form's program (EqConstrainedQP): max coefficient diff "
        f"{np.abs(full_solution - coefficients).max():.2e}"
    )
    print(
        f"plan: feasible={plan.feasible} iterations={plan.iterations} max speed {plan.max_speed:.3f} m/s, "
        f"max accel {plan.max_accel:.3f} m/s^2, duration {plan.segment_times.sum():.2f} s"
    )
    if peer is None:
        print(
            "\nminsnap-trajectories is NOT installed (pip install minsnap-trajectories):"
            " peer comparison skipped"
        )
        return
    peer_values = ms.compute_trajectory_derivatives(peer_traj, times, 1)[0]
    difference = np.abs(peer_values - ours.vector_values(times).T).max()
    peer_cost = _snap_cost(peer_traj.coefficients.transpose(0, 2, 1), peer_traj.durations)
    print(
        "\nminsnap-trajectories API: generate_trajectory("
        "[Waypoint(time, position, velocity=, acceleration=, jerk=)],"
        " degree=7, idx_minimized_orders=4, num_continuous_orders=4) -> PiecewisePolynomialTrajectory"
        "(time_reference, durations, coefficients[piece, power, dim] in local seconds);"
        " sampled with compute_trajectory_derivatives"
    )
    print(
        f"its J {peer_cost:.9g} vs ours {cost:.9g} (relative {peer_cost / cost - 1:+.2e}); "
        f"max position difference {difference:.2e} m"
    )
    print(
        "(it shares derivatives 0..3 at the knots and leaves 4..6 to the optimum, as our program does;"
        " the full form imposes 0..4: the snap optimum is C6 either way, so the trajectories coincide)"
    )


if __name__ == "__main__":
    main()
