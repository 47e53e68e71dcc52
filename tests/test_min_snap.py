"""Tests for ttl_drake.planning.min_snap and ttl_drake.planning.planner.

References are independent of the code under test: the min-snap QP rebuilt here in absolute
(seconds) time with numpy.polynomial integrals and solved as a KKT system, the closed-form
rest-to-rest septic, left/right limits of Drake's own Polynomial derivatives, and the analytic
peak speed / acceleration of that septic for the feasibility loop.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from numpy.polynomial import polynomial as npoly
from pydrake.systems.analysis import Simulator
from pydrake.trajectories import PiecewisePolynomial

from ttl_drake.control.tracking_controller import setpoint_from_trajectory
from ttl_drake.planning.messages import NO_REQUEST, PlanStatus, ViewpointRequest
from ttl_drake.planning.min_snap import (
    KKT_SOLVER_NAME,
    KinematicLimits,
    independent_rows,
    plan_min_snap,
    sample_kinematics,
    snap_hessian,
    solve_min_snap,
    solve_min_snap_kkt,
    trajectory_from_coefficients,
)
from ttl_drake.planning.planner import (
    FollowerTiming,
    PlannerConfig,
    TrajectoryPlanner,
    commanded_state,
    follower_waypoints,
    follower_yaws,
    hover_trajectory,
    nearest_yaw,
    plan_viewpoint,
    replan,
)

# The rest-to-rest min-snap septic on [0, 1] and its peak speed / acceleration (per unit length
# and unit time): s' peaks at tau = 1/2, s'' at the root (5 - sqrt 5) / 10 of s''' = 0.
SEPTIC = np.array([0, 0, 0, 0, 35, -84, 70, -20], dtype=float)
SEPTIC_PEAK_SPEED = npoly.polyval(0.5, npoly.polyder(SEPTIC))
SEPTIC_PEAK_ACCEL = npoly.polyval((5 - math.sqrt(5)) / 10, npoly.polyder(SEPTIC, 2))


def _reference_min_snap(
    durations, waypoints, start_derivatives, degree=7, continuity=4, knot_velocities=None
):
    """Independent min-snap: per dimension, monomials in seconds, Q by polynomial integration.

    Returns (coefficients list per segment of (dims, n + 1) in local seconds, cost J).
    """
    width = degree + 1
    num_segments = len(durations)
    waypoints = np.asarray(waypoints, dtype=float)
    dims = waypoints.shape[1]
    unit = np.eye(width)

    def row(k, t):
        return np.array(
            [npoly.polyval(t, npoly.polyder(unit[j], k)) if j >= k else 0.0 for j in range(width)]
        )

    q = np.zeros((num_segments * width,) * 2)
    for i, duration in enumerate(durations):
        for j in range(width):
            for m in range(width):
                integrand = npoly.polymul(npoly.polyder(unit[j], 4), npoly.polyder(unit[m], 4))
                q[i * width + j, i * width + m] = npoly.polyval(duration, npoly.polyint(integrand))
    rows, rhs = [], []

    def add(entries, value):
        full = np.zeros(num_segments * width)
        for segment, r in entries:
            full[segment * width : (segment + 1) * width] += r
        rows.append(full)
        rhs.append(value)

    free = ~np.isfinite(waypoints).all(axis=1)
    for i, duration in enumerate(durations):
        if not free[i]:
            add([(i, row(0, 0.0))], waypoints[i])
        if not free[i + 1]:
            add([(i, row(0, duration))], waypoints[i + 1])
    for i in range(num_segments - 1):
        for k in range(0 if free[i + 1] else 1, continuity + 1):
            add([(i, row(k, durations[i])), (i + 1, -row(k, 0.0))], np.zeros(dims))
    for k, value in enumerate(start_derivatives, start=1):
        add([(0, row(k, 0.0))], value)
    for k in range(1, 4):
        add([(num_segments - 1, row(k, durations[-1]))], np.zeros(dims))
    for knot, velocity in enumerate([] if knot_velocities is None else knot_velocities):
        if np.all(np.isfinite(velocity)):
            add([(knot - 1, row(1, durations[knot - 1]))], velocity)
    a, d = np.array(rows), np.array(rhs)
    n, m = q.shape[0], a.shape[0]
    kkt = np.block([[2 * q, a.T], [a, np.zeros((m, m))]])
    solution = np.linalg.solve(kkt, np.vstack([np.zeros((n, dims)), d]))[:n]
    cost = float(sum(solution[:, k] @ q @ solution[:, k] for k in range(dims)))
    return [solution[i * width : (i + 1) * width].T for i in range(num_segments)], cost


def _evaluate_reference(coefficients, durations, times):
    breaks = np.concatenate([[0.0], np.cumsum(durations)])
    out = []
    for t in times:
        i = min(np.searchsorted(breaks, t, side="right") - 1, len(durations) - 1)
        out.append([npoly.polyval(t - breaks[i], c) for c in coefficients[i]])
    return np.array(out)


def _random_problem(seed, num_segments):
    rng = np.random.default_rng(seed)
    durations = rng.uniform(0.6, 2.0, num_segments)
    waypoints = np.cumsum(rng.normal(scale=1.5, size=(num_segments + 1, 4)), axis=0)
    start = rng.normal(scale=[[1.0], [0.8], [0.5]], size=(3, 4))
    return durations, waypoints, start


@pytest.mark.parametrize("seed,num_segments", [(0, 1), (1, 2), (2, 5), (3, 10)])
def test_min_snap_matches_independent_kkt_solution(seed, num_segments):
    durations, waypoints, start = _random_problem(seed, num_segments)
    coefficients, cost, solver_name = solve_min_snap(durations, waypoints, start)
    reference, reference_cost = _reference_min_snap(durations, waypoints, start)
    assert solver_name == "EqConstrainedQP"
    trajectory = trajectory_from_coefficients(coefficients, durations, start_time=0.0)
    times = np.linspace(0.0, durations.sum(), 101)
    np.testing.assert_allclose(
        trajectory.vector_values(times).T, _evaluate_reference(reference, durations, times), atol=1e-7
    )
    assert cost == pytest.approx(reference_cost, rel=1e-7)


def test_kkt_fast_path_agrees_with_mathematical_program():
    durations, waypoints, start = _random_problem(4, 8)
    program, program_cost, _ = solve_min_snap(durations, waypoints, start)
    fast, fast_cost = solve_min_snap_kkt(durations, waypoints, start)
    np.testing.assert_allclose(fast, program, atol=1e-8)
    assert fast_cost == pytest.approx(program_cost, rel=1e-9)


def test_knot_without_waypoint_matches_reference():
    durations, waypoints, start = _random_problem(5, 4)
    waypoints[2] = np.nan
    coefficients, cost, _ = solve_min_snap(durations, waypoints, start)
    reference, reference_cost = _reference_min_snap(durations, waypoints, start)
    times = np.linspace(0.0, durations.sum(), 61)
    trajectory = trajectory_from_coefficients(coefficients, durations)
    np.testing.assert_allclose(
        trajectory.vector_values(times).T, _evaluate_reference(reference, durations, times), atol=1e-7
    )
    assert cost == pytest.approx(reference_cost, rel=1e-7)


def test_snap_hessian_is_the_integral_of_squared_snap():
    rng = np.random.default_rng(6)
    c = rng.normal(size=8)
    snap = npoly.polyder(c, 4)
    integral = npoly.polyval(1.0, npoly.polyint(npoly.polymul(snap, snap)))
    assert c @ snap_hessian(7) @ c == pytest.approx(integral, rel=1e-12)


@pytest.mark.parametrize("length,duration", [(1.0, 1.0), (3.0, 2.5)])
def test_single_segment_rest_to_rest_is_the_septic(length, duration):
    start = np.array([1.0, -2.0, 1.5, 0.3])
    end = start + length * np.array([0.6, 0.8, 0.0, 0.0])
    coefficients, cost, _ = solve_min_snap([duration], np.vstack([start, end]), np.zeros((3, 4)))
    trajectory = trajectory_from_coefficients(coefficients, [duration])
    tau = np.linspace(0.0, 1.0, 41)
    expected = start + np.outer(npoly.polyval(tau, SEPTIC), end - start)
    np.testing.assert_allclose(trajectory.vector_values(tau * duration).T, expected, atol=1e-10)
    # The normalized coefficients of the x row are those of the septic times the x travel.
    np.testing.assert_allclose(coefficients[0, 0, 1:], SEPTIC[1:] * (end - start)[0], atol=1e-9)
    snap = npoly.polyder(SEPTIC, 4)
    septic_cost = npoly.polyval(1.0, npoly.polyint(npoly.polymul(snap, snap)))
    assert cost == pytest.approx(length**2 * septic_cost / duration**7, rel=1e-9)


def _segment_derivative(trajectory, segment, order, local_time):
    """Drake's own Polynomial derivative of one segment, evaluated at a local time."""
    matrix = trajectory.getPolynomialMatrix(segment)
    return np.array([matrix[r, 0].Derivative(order).EvaluateUnivariate(local_time) for r in range(4)])


def test_continuity_at_interior_waypoints_and_waypoint_constraints():
    durations, waypoints, start = _random_problem(7, 6)
    coefficients, _, _ = solve_min_snap(durations, waypoints, start)
    trajectory = trajectory_from_coefficients(coefficients, durations, start_time=10.0)
    breaks = trajectory.get_segment_times()
    for i in range(len(durations) - 1):
        left = [_segment_derivative(trajectory, i, k, breaks[i + 1] - breaks[i]) for k in range(7)]
        right = [_segment_derivative(trajectory, i + 1, k, 0.0) for k in range(7)]
        scale = [max(1.0, np.abs(x).max()) for x in left]
        for k in range(5):  # C4: 0..3 shared by the program's unknowns, 4 as the full form imposes
            np.testing.assert_allclose(left[k], right[k], atol=1e-8 * scale[k])
        for k in (5, 6):  # never imposed: the optimum of the snap functional is C6 (degree 7)
            np.testing.assert_allclose(left[k], right[k], atol=1e-6 * scale[k])
        np.testing.assert_allclose(left[0], waypoints[i + 1], atol=1e-9)
    np.testing.assert_allclose(_segment_derivative(trajectory, 0, 0, 0.0), waypoints[0], atol=1e-9)
    for k in (1, 2, 3):
        np.testing.assert_allclose(_segment_derivative(trajectory, 0, k, 0.0), start[k - 1], atol=1e-8)
        np.testing.assert_allclose(
            _segment_derivative(trajectory, len(durations) - 1, k, durations[-1]), 0, atol=1e-8
        )
    np.testing.assert_allclose(trajectory.value(trajectory.end_time()).ravel(), waypoints[-1], atol=1e-9)


def test_imposing_c6_gives_the_same_trajectory():
    # The program shares derivatives 0..3 at the knots and leaves 4..6 to the optimum; the full
    # form's KKT imposes C4 or C6: all three must be the same trajectory.
    durations, waypoints, start = _random_problem(8, 5)
    program, cost, _ = solve_min_snap(durations, waypoints, start)
    c4, cost4 = solve_min_snap_kkt(durations, waypoints, start, continuity=4)
    c6, cost6 = solve_min_snap_kkt(durations, waypoints, start, continuity=6)
    np.testing.assert_allclose(c4, program, atol=1e-7)
    np.testing.assert_allclose(c6, program, atol=1e-7)
    assert cost4 == pytest.approx(cost, rel=1e-8) and cost6 == pytest.approx(cost, rel=1e-8)


def test_a_velocity_given_at_a_knot_matches_the_independent_solution():
    # A moving goal: the velocity at knot 3 of 5 is given; program, full-form KKT and the
    # independent reference must agree, and the trajectory must pass that knot at that velocity.
    durations, waypoints, start = _random_problem(11, 5)
    velocities = np.full(waypoints.shape, np.nan)
    velocities[3] = [0.8, -0.4, 0.2, 0.3]
    program, cost, _ = solve_min_snap(durations, waypoints, start, knot_velocities=velocities)
    full, full_cost = solve_min_snap_kkt(durations, waypoints, start, knot_velocities=velocities)
    reference, reference_cost = _reference_min_snap(durations, waypoints, start, knot_velocities=velocities)
    times = np.linspace(0.0, durations.sum(), 101)
    ours = trajectory_from_coefficients(program, durations)
    np.testing.assert_allclose(
        ours.vector_values(times).T, _evaluate_reference(reference, durations, times), atol=1e-7
    )
    np.testing.assert_allclose(full, program, atol=1e-7)
    assert cost == pytest.approx(reference_cost, rel=1e-7) and full_cost == pytest.approx(cost, rel=1e-8)
    knot_time = durations[:3].sum()
    np.testing.assert_allclose(ours.EvalDerivative(knot_time, 1).ravel(), velocities[3], atol=1e-8)
    # Without it the optimum passes there at another velocity (the constraint is not idle).
    free, _, _ = solve_min_snap(durations, waypoints, start)
    free_velocity = trajectory_from_coefficients(free, durations).EvalDerivative(knot_time, 1).ravel()
    assert np.abs(free_velocity - velocities[3]).max() > 0.1
    with pytest.raises(ValueError, match="knot_velocities"):
        bad = np.full(waypoints.shape, np.nan)
        bad[-1] = 1.0  # the end is at rest
        solve_min_snap(durations, waypoints, start, knot_velocities=bad)
    # At a knot with a given velocity the optimum is C5, not C6. Imposing C6 there leaves a
    # C6 septic spline through 6 waypoints with its start and end fixed: 12 conditions on its 12
    # degrees of freedom, and the velocity is a 13th that contradicts them. Both forms refuse
    # (the full form's KKT was singular here, and numpy returned a different answer per kernel).
    with pytest.raises(ValueError, match="contradict"):
        solve_min_snap_kkt(durations, waypoints, start, continuity=6, knot_velocities=velocities)
    with pytest.raises(ValueError, match="C5"):
        solve_min_snap(durations, waypoints, start, continuity=6, knot_velocities=velocities)


def test_a_dependent_constraint_is_left_out_not_solved_around():
    # The C6 spline of the same waypoints is determined by its constraints (40 rows, 40 unknowns).
    # Giving a knot exactly the velocity that spline has there adds a 41st row that the others
    # imply: the answer must be that same spline, not a singular KKT's noise.
    durations, waypoints, start = _random_problem(11, 5)
    c6, cost6 = solve_min_snap_kkt(durations, waypoints, start, continuity=6)
    knot_time = durations[:3].sum()
    velocities = np.full(waypoints.shape, np.nan)
    velocities[3] = trajectory_from_coefficients(c6, durations).EvalDerivative(knot_time, 1).ravel()
    again, cost = solve_min_snap_kkt(durations, waypoints, start, continuity=6, knot_velocities=velocities)
    np.testing.assert_allclose(again, c6, atol=1e-8)
    assert cost == pytest.approx(cost6, rel=1e-9)


def test_independent_rows_by_hand():
    # e1, e2, e1 + e2 (the sum of the first two), e3, 2 e3 (a multiple), e4: rows 2 and 4 go.
    rows = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [1, 1, 0, 0], [0, 0, 1, 0], [0, 0, 2, 0], [0, 0, 0, 1]])
    rows = rows / np.linalg.norm(rows, axis=1, keepdims=True)
    np.testing.assert_array_equal(independent_rows(rows), [0, 1, 3, 5])
    # More rows than columns: at most as many as the columns are independent.
    np.testing.assert_array_equal(
        independent_rows(np.vstack([np.eye(3), np.ones((1, 3)) / 3**0.5])), [0, 1, 2]
    )


def test_a_moving_goal_is_passed_at_its_velocity_then_braked_to_rest():
    # From a hover 4 m before the goal: pass the goal at 0.8 m/s along +y, then brake along +y
    # and stop at goal + v t / 2 with t = |v| / (0.5 a_max) (hand calculation: t = 0.64 s,
    # 0.256 m further), within the limits throughout.
    limits = KinematicLimits()
    waypoints = np.array([[0, 0, 2, 0], [0, 2, 2, 0], [0, 4, 2, 0]], float)
    velocity = np.array([0.0, 0.8, 0.0, 0.0])
    result = plan_min_snap(waypoints, np.zeros((3, 4)), goal_velocity=velocity)
    assert result.feasible, result.reason
    trajectory = result.trajectory
    braking = 0.8 / (limits.timing_acceleration_fraction * limits.max_acceleration)
    assert result.segment_times.size == 3 and result.segment_times[-1] >= braking - 1e-12
    goal_time = trajectory.end_time() - result.segment_times[-1]
    np.testing.assert_allclose(trajectory.value(goal_time).ravel(), waypoints[-1], atol=1e-7)
    np.testing.assert_allclose(trajectory.EvalDerivative(goal_time, 1).ravel(), velocity, atol=1e-7)
    stop = waypoints[-1] + 0.5 * braking * velocity
    np.testing.assert_allclose(trajectory.value(trajectory.end_time()).ravel(), stop, atol=1e-7)
    for k in (1, 2, 3):
        np.testing.assert_allclose(trajectory.EvalDerivative(trajectory.end_time(), k).ravel(), 0, atol=1e-7)
    samples = sample_kinematics(trajectory, 0.01)
    assert samples.speed.max() <= limits.max_speed + 1e-6
    assert samples.acceleration_norm.max() <= limits.max_acceleration + 1e-6
    # The same on the other paths.
    for solver in ("clarabel", "kkt"):
        other = plan_min_snap(waypoints, np.zeros((3, 4)), goal_velocity=velocity, solver=solver)
        times = np.linspace(0, trajectory.end_time(), 60)
        np.testing.assert_allclose(
            other.trajectory.vector_values(times), trajectory.vector_values(times), atol=1e-6
        )
    with pytest.raises(ValueError, match="goal velocity"):
        plan_min_snap(waypoints, goal_velocity=[np.nan, 0, 0, 0])


def test_the_programs_form_refuses_what_it_cannot_give():
    durations, waypoints, start = _random_problem(9, 3)
    with pytest.raises(ValueError, match="odd degree"):
        solve_min_snap(durations, waypoints, start, degree=8)
    with pytest.raises(ValueError, match="continuity 7"):
        solve_min_snap(durations, waypoints, start, degree=9, continuity=7)
    with pytest.raises(ValueError, match="start derivatives must be finite"):
        solve_min_snap(durations, waypoints, np.full((3, 4), np.nan))
    # Degree 9 (derivatives 0..4 shared) is the same min-snap problem with more freedom: the
    # full form's KKT at degree 9 agrees.
    ours, cost, _ = solve_min_snap(durations, waypoints, start, degree=9)
    full, full_cost = solve_min_snap_kkt(durations, waypoints, start, degree=9)
    np.testing.assert_allclose(ours, full, atol=1e-6)
    assert cost == pytest.approx(full_cost, rel=1e-7)


def _expected_iterations(length, duration, limits, scale=1.2, max_iterations=5):
    """First solve whose analytic septic peaks are within the limits (None: not within 5)."""
    for k in range(1, max_iterations + 1):
        t = duration * scale ** (k - 1)
        if (
            SEPTIC_PEAK_SPEED * length / t <= limits.max_speed
            and SEPTIC_PEAK_ACCEL * length / t**2 <= limits.max_acceleration
        ):
            return k
    return None


@pytest.mark.parametrize("duration", [1.5, 2.2, 4.0])
def test_feasibility_loop_stretches_time_by_1_2(duration):
    limits = KinematicLimits()
    length = 2.0
    waypoints = np.array([[0.0, 0.0, 2.0, 0.0], [length, 0.0, 2.0, 0.0]])
    expected = _expected_iterations(length, duration, limits)
    result = plan_min_snap(waypoints, np.zeros((3, 4)), 0.0, limits, segment_times=[duration])
    assert result.feasible and result.reason == "ok"
    assert result.iterations == expected
    assert result.segment_times[0] == pytest.approx(duration * 1.2 ** (expected - 1))
    assert result.max_speed == pytest.approx(SEPTIC_PEAK_SPEED * length / result.segment_times[0], rel=1e-3)
    assert result.trajectory.end_time() == pytest.approx(result.segment_times[0])


def test_feasibility_loop_gives_up_after_five_iterations():
    waypoints = np.array([[0.0, 0.0, 2.0, 0.0], [2.0, 0.0, 2.0, 0.0]])
    assert _expected_iterations(2.0, 1.0, KinematicLimits()) is None
    result = plan_min_snap(waypoints, np.zeros((3, 4)), 0.0, segment_times=[1.0])
    assert not result.feasible
    assert result.iterations == 5
    assert "speed" in result.reason
    assert result.segment_times[0] == pytest.approx(1.2**4)


def test_altitude_dip_and_subject_keep_out_are_infeasible():
    # Starting 0.3 m above the floor while descending at 1.5 m/s cannot avoid a dip.
    waypoints = np.array([[0.0, 0.0, 1.3, 0.0], [3.0, 0.0, 1.3, 0.0]])
    start = np.array([[0.0, 0.0, -1.5, 0.0]])
    result = plan_min_snap(waypoints, start, 0.0)
    assert not result.feasible and "altitude" in result.reason and result.min_altitude < 1.0
    # A straight pass through a subject standing on the line.
    through = plan_min_snap(
        np.array([[-3.0, 0.0, 2.0, 0.0], [3.0, 0.0, 2.0, 0.0]]),
        keep_out_center=[0.0, 0.0, 2.0],
        keep_out_radius=2.0,
    )
    assert not through.feasible and "subject distance" in through.reason


def test_a_plan_that_starts_below_the_floor_may_climb_but_never_sink_lower():
    """The rule for a start below the 1 m floor (e.g. just after takeoff at 0.5 m): the plan is
    feasible if it never goes lower than its start, and its waypoints are raised to the floor."""
    climb = plan_min_snap(np.array([[0.0, 0.0, 0.5, 0.0], [2.0, 0.0, 0.3, 0.0]]), np.zeros((1, 4)))
    assert climb.feasible, climb.reason
    end = climb.trajectory.value(climb.trajectory.end_time())[:3, 0]
    assert end[2] == pytest.approx(1.001)  # the 0.3 m waypoint raised to the floor (+1 mm)
    z = sample_kinematics(climb.trajectory, 0.01).position[:, 2]
    assert z.min() >= 0.5 - 1e-6
    # Descending at 1 m/s from 0.5 m: any trajectory goes below its start first (z' < 0 at t0).
    sink = plan_min_snap(
        np.array([[0.0, 0.0, 0.5, 0.0], [2.0, 0.0, 1.5, 0.0]]), np.array([[0.0, 0.0, -1.0, 0.0]])
    )
    assert not sink.feasible and "altitude" in sink.reason and "< 0.500 m" in sink.reason


def test_a_plan_that_starts_inside_the_keep_out_may_leave_but_never_come_closer():
    """Starting 1.0 m from the subject with a 2 m keep-out: moving away is feasible; starting with
    a velocity toward the subject comes closer than 1.0 m (the distance falls at t0) and is not."""
    subject = [0.0, 0.0, 2.0]
    hover = np.zeros((1, 4))
    leave = plan_min_snap(
        np.array([[1.0, 0.0, 2.0, 0.0], [4.0, 0.0, 2.0, 0.0]]),
        hover,
        keep_out_center=subject,
        keep_out_radius=2.0,
    )
    assert leave.feasible, leave.reason
    approach = plan_min_snap(
        np.array([[1.0, 0.0, 2.0, 0.0], [4.0, 0.0, 2.0, 0.0]]),
        np.array([[-1.0, 0.0, 0.0, 0.0]]),
        keep_out_center=subject,
        keep_out_radius=2.0,
    )
    assert not approach.feasible and "subject distance" in approach.reason and "< 1.000 m" in approach.reason


def test_waypoints_below_min_altitude_are_raised():
    result = plan_min_snap(np.array([[0.0, 0.0, 2.0, 0.0], [1.0, 0.0, 0.2, 0.0]]))
    # Raised to the 1 m floor plus the planner's 1 mm margin against solver round-off.
    assert result.trajectory.value(result.trajectory.end_time())[2, 0] == pytest.approx(1.001)


def test_sample_kinematics_matches_analytic_derivatives():
    duration, length = 2.0, 1.0
    coefficients, _, _ = solve_min_snap(
        [duration], np.array([[0.0, 0, 0, 0], [length, 0, 0, 0]]), np.zeros((3, 4))
    )
    samples = sample_kinematics(trajectory_from_coefficients(coefficients, [duration], 1.0), 0.1)
    tau = (samples.times - 1.0) / duration
    assert samples.times[0] == 1.0 and samples.times[-1] == pytest.approx(3.0)
    np.testing.assert_allclose(
        samples.velocity[:, 0], npoly.polyval(tau, npoly.polyder(SEPTIC)) / duration, atol=1e-9
    )
    np.testing.assert_allclose(
        samples.acceleration[:, 0], npoly.polyval(tau, npoly.polyder(SEPTIC, 2)) / duration**2, atol=1e-9
    )
    np.testing.assert_allclose(
        samples.jerk[:, 0], npoly.polyval(tau, npoly.polyder(SEPTIC, 3)) / duration**3, atol=1e-8
    )


# ---------------------------------------------------------------- planner: pure replan function

MIN_DISTANCE = 2.0
# The planner's default path (the MathematicalProgram through Solve); single-threaded (the numpy
# KKT path contends for BLAS threads on this shared machine).
FAST = PlannerConfig(min_distance=MIN_DISTANCE)


def _moving(position, velocity, yaw, t):
    """A straight-line trajectory through ``position`` at time ``t`` with ``velocity``."""
    p, v = np.asarray(position, dtype=float), np.asarray(velocity, dtype=float)
    knots = np.column_stack([np.append(p - 0.5 * v, yaw), np.append(p + 0.5 * v, yaw)])
    return PiecewisePolynomial.FirstOrderHold([t - 0.5, t + 0.5], knots)


def _spherical(center, radius, azimuth, elevation):
    return center + radius * np.array(
        [
            math.cos(elevation) * math.cos(azimuth),
            math.cos(elevation) * math.sin(azimuth),
            math.sin(elevation),
        ]
    )


@st.composite
def _scenarios(draw):
    f = st.floats
    subject = np.array([draw(f(-5, 5)), draw(f(-5, 5)), draw(f(0.8, 1.8))])
    current = _spherical(subject, draw(f(2.1, 8.0)), draw(f(-math.pi, math.pi)), draw(f(-0.1, 1.2)))
    current[2] = max(current[2], 1.05)
    # Desired: anywhere around the subject, including too close or below the floor (pushed out).
    desired = _spherical(subject, draw(f(1.0, 8.0)), draw(f(-math.pi, math.pi)), draw(f(-0.3, 1.4)))
    direction = np.array([draw(f(-1, 1)), draw(f(-1, 1)), draw(f(-1, 1))])
    norm = np.linalg.norm(direction)
    velocity = direction / norm * draw(f(0.0, 1.5)) if norm > 1e-3 else np.zeros(3)
    yaw_now, yaw_des = draw(f(-4.0, 4.0)), draw(f(-4.0, 4.0))
    return subject, current, desired, velocity, yaw_now, yaw_des


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_scenarios())
def test_property_feasible_plans_respect_limits_and_infeasible_ones_hold(scenario):
    """Plans on the default path (500 examples stay cheap); all solver paths agree (tests around)."""
    subject, current, desired, velocity, yaw_now, yaw_des = scenario
    t0 = 3.0
    old = _moving(current, velocity, yaw_now, t0)
    request = ViewpointRequest(desired, yaw_des, subject, 7, 2.9)
    new, status = replan(old, t0, request, FAST, active_request_id=6)
    assert status.last_request_id == 7
    if not status.feasible:
        event("infeasible")
        assert new is old and status.active_request_id == 6
        return
    event("feasible")
    assert status.active_request_id == 7
    # Starts from the commanded state: no jump in position, velocity, acceleration, jerk.
    np.testing.assert_allclose(commanded_state(new, t0), commanded_state(old, t0), atol=1e-6)
    samples = sample_kinematics(new, 0.01)
    limits = FAST.limits
    # Samples at other instants than the planner's check grid (1e-6 is the checker's own slack).
    assert samples.speed.max() <= limits.max_speed * (1 + 2e-6)
    assert samples.acceleration_norm.max() <= limits.max_acceleration * (1 + 2e-6)
    assert samples.position[:, 2].min() >= limits.min_altitude - 1e-6
    assert np.linalg.norm(samples.position[:, :3] - subject, axis=1).min() >= MIN_DISTANCE - 1e-6
    # Ends at rest at the (floored) viewpoint, yaw turned the short way.
    end = commanded_state(new, new.end_time())
    np.testing.assert_allclose(end[1:], 0.0, atol=1e-6)
    assert end[0, 3] == pytest.approx(nearest_yaw(yaw_des, yaw_now), abs=1e-6)
    assert abs(end[0, 3] - yaw_now) <= math.pi + 1e-9


@pytest.mark.parametrize("seed", range(4))
def test_all_solver_paths_plan_the_same(seed):
    rng = np.random.default_rng(seed)
    subject = np.array([0.0, 0.0, 1.2])
    current = _spherical(subject, 4.0, rng.uniform(-3, 3), 0.3)
    desired = _spherical(subject, 5.0, rng.uniform(-3, 3), 0.5)
    old = _moving(current, rng.normal(scale=0.5, size=3), 0.0, 1.0)
    request = ViewpointRequest(desired, 1.0, subject, 0, 1.0)
    plans = {
        solver: replan(old, 1.0, request, PlannerConfig(solver=solver))
        for solver in ("program", "clarabel", "kkt")
    }
    names = {solver: status.solver_name for solver, (_, status) in plans.items()}
    assert names == {"program": "EqConstrainedQP", "clarabel": "Clarabel", "kkt": KKT_SOLVER_NAME}
    program, program_status = plans["program"]
    times = np.linspace(program.start_time(), program.end_time(), 50)
    for solver in ("clarabel", "kkt"):
        trajectory, status = plans[solver]
        assert (status.feasible, status.iterations) == (program_status.feasible, program_status.iterations)
        np.testing.assert_allclose(trajectory.vector_values(times), program.vector_values(times), atol=1e-6)


def test_nearest_yaw_turns_the_short_way():
    assert nearest_yaw(-3.0, 3.0) == pytest.approx(2 * math.pi - 3.0)
    assert nearest_yaw(0.1 + 4 * math.pi, 0.0) == pytest.approx(0.1)
    assert nearest_yaw(math.radians(350), 0.0) == pytest.approx(math.radians(-10))


@pytest.mark.parametrize("latency", [0.2, 0.5, 1.5])
def test_replan_with_latency_keeps_the_old_trajectory_until_it_takes_effect(latency):
    # Two old segments with a break at 2.5 (latency 0.5 lands on it), ending at 3.0 (1.5: past it).
    old = PiecewisePolynomial.CubicHermite(
        [1.5, 2.5, 3.0],
        np.array([[4.0, 4.0, 4.0], [-0.5, 0.0, 0.2], [2.0, 2.0, 2.0], [0.0, 0.0, 0.0]]),
        np.array([[0.0, 0.0, 0.0], [0.5, 0.4, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
    )
    request = ViewpointRequest(np.array([0.0, 4.0, 2.5]), 1.0, np.array([0.0, 0.0, 1.0]), 0, 2.0)
    new, status = replan(old, 2.0, request, FAST, latency=latency)
    assert status.feasible
    switch = 2.0 + latency
    # Until the switch (exclusive) the old segments themselves; avoids the old end's own jump to rest.
    for t in np.linspace(2.0, switch, 8)[:-1]:
        np.testing.assert_allclose(
            setpoint_from_trajectory(new, t), setpoint_from_trajectory(old, t), atol=1e-12
        )
    np.testing.assert_allclose(commanded_state(new, switch + 1e-9), commanded_state(old, switch), atol=1e-6)


def test_a_request_with_a_velocity_is_passed_moving_capped_and_a_nan_one_refused():
    # Tracking a subject walking north: from a hover, pass the request at its 0.6 m/s (then
    # brake); a 3 m/s request is capped at the timing speed 0.9 x 1.5 m/s; a NaN one is refused.
    hover = PiecewisePolynomial.ZeroOrderHold([0.0, 1.0], np.array([[4.0, 4.0], [0, 0], [2, 2], [np.pi] * 2]))
    subject = np.array([0.0, 0.0, 1.0])
    for speed, expected in ((0.6, 0.6), (3.0, 0.9 * 1.5)):
        north = np.array([0.0, speed, 0.0])
        request = ViewpointRequest(np.array([4.0, 1.5, 2.0]), np.pi, subject, 0, 0.0, north)
        trajectory, status = replan(hover, 0.0, request, FAST)
        assert status.feasible, status.reason
        times = np.linspace(trajectory.start_time(), trajectory.end_time(), 2001)
        values = trajectory.vector_values(times)
        at = np.argmin(np.linalg.norm(values[:3].T - request.camera_position_W, axis=1))
        np.testing.assert_allclose(values[:3, at], request.camera_position_W, atol=2e-3)
        velocity = trajectory.EvalDerivative(times[at], 1).ravel()[:3]
        np.testing.assert_allclose(velocity, [0.0, expected, 0.0], atol=0.01)
        assert trajectory.value(trajectory.end_time())[1, 0] > 1.5  # brakes beyond it
    bad = ViewpointRequest(np.array([4.0, 1.5, 2.0]), np.pi, subject, 1, 0.0, np.array([np.nan, 0, 0]))
    kept, status = replan(hover, 0.0, bad, FAST, active_request_id=0)
    assert kept is hover and not status.feasible and "velocity" in status.reason


def test_an_intercept_reaches_the_goal_at_the_given_time_then_brakes():
    # Given segment times with a goal velocity: the goal at exactly t0 + 1.5 s with that velocity
    # (constraints), then the braking segment timed as without them, t = |v| / (0.5 a_max).
    limits = KinematicLimits()
    start = np.zeros((3, 4))
    start[0] = [0.5, 0.0, 0.0, 0.0]
    waypoints = np.array([[0, 0, 2, 0], [1.0, 0.6, 2, 0]], float)
    velocity = np.array([0.0, 0.8, 0.0, 0.0])
    result = plan_min_snap(waypoints, start, 3.0, limits, segment_times=[1.5], goal_velocity=velocity)
    assert result.feasible, result.reason
    braking = 0.8 / (limits.timing_acceleration_fraction * limits.max_acceleration)
    np.testing.assert_allclose(result.segment_times, [1.5, braking])
    np.testing.assert_allclose(result.trajectory.value(4.5).ravel(), waypoints[-1], atol=1e-7)
    np.testing.assert_allclose(result.trajectory.EvalDerivative(4.5, 1).ravel(), velocity, atol=1e-7)
    np.testing.assert_allclose(
        result.trajectory.value(4.5 + braking).ravel(), waypoints[-1] + 0.5 * braking * velocity, atol=1e-7
    )


def _cruising(speed):
    """The commanded trajectory of a drone cruising east at ``speed`` at 2 m (a line)."""
    return PiecewisePolynomial.FirstOrderHold(
        [0.0, 10.0], np.array([[0.0, 10.0 * speed], [0.0, 0.0], [2.0, 2.0], [0.0, 0.0]])
    )


def test_a_tracking_request_is_intercepted_in_the_shortest_feasible_horizon():
    # Cruising east at 1 m/s, asked to pass 0.5 m ahead at 1 m/s east: the cruise itself does it
    # in 0.5 s with no acceleration (zero snap: the min-snap answer), so the shortest horizon
    # (0.5 s) is feasible and flown (the braking after the goal, coupled through its free
    # acceleration and jerk, bends the line by under 1 mm), although 2 s is listed first.
    subject = np.array([0.5, -4.0, 1.0])
    request = ViewpointRequest(np.array([0.5, 0.0, 2.0]), 0.0, subject, 0, 0.0, np.array([1.0, 0.0, 0.0]))
    commanded = commanded_state(_cruising(1.0), 0.0)
    config = PlannerConfig(intercept_horizons=(2.0, 0.5, 1.0))
    result = plan_viewpoint(commanded, 0.0, request, config)
    assert result.feasible and result.iterations == 1
    assert result.segment_times[0] == pytest.approx(0.5)
    for t in (0.1, 0.25, 0.5):
        np.testing.assert_allclose(result.trajectory.value(t).ravel()[:3], [t, 0.0, 2.0], atol=1e-3)
    # 6 m ahead cannot be reached in 0.5 s, nor its five stretches (1.04 s): the limits' timing.
    far = ViewpointRequest(
        np.array([6.0, 0.0, 2.0]), 0.0, subject + [5.5, 0, 0], 1, 0.0, np.array([1.0, 0, 0])
    )
    fallback = plan_viewpoint(commanded, 0.0, far, PlannerConfig(intercept_horizons=(0.5,)))
    assert fallback.feasible and fallback.segment_times[:-1].sum() > 6.0 / 1.5  # the last: braking


PAPER_LIMITS = KinematicLimits(max_speed=1.5, max_acceleration=1.0)


def test_a_follower_shaped_plan_accelerates_at_once_towards_a_viewpoint_running_away():
    # Hovering, the viewpoint 6 m ahead running away at 0.8 m/s: the follower's acceleration is
    # saturated at a = 0.4 x 1.0 m/s^2 for the whole 2 s (its PD term stays above 14 m/s^2; 1.2
    # m/s, its speed cap, is reached only at 3 s), so by hand its knots are x = a h^2 n (n + 1) / 2
    # after n semi-implicit Euler steps of h = 20 ms (0.052 m at 0.5 s) and it ends at a t =
    # 0.8 m/s. The plan passes them at those times, and leaves faster than the limits' timing to
    # the same request. (From rest the min-snap ramps up the acceleration the follower takes at
    # once and overshoots it about 2x: at 0.5 a_max this plan peaks at 1.05 m/s^2 and the
    # planner falls back to the limits' timing.)
    commanded = np.zeros((4, 4))
    commanded[0, :3] = [0.0, 0.0, 2.0]
    request = ViewpointRequest(
        np.array([6.0, 0.0, 2.0]), 0.0, np.array([6.0, -4.0, 1.0]), 0, 0.0, np.array([0.8, 0.0, 0.0]), 0.0
    )
    timing = FollowerTiming(acceleration_fractions=(0.4,))
    knots, end_velocity = follower_waypoints(commanded, 0.0, request, PAPER_LIMITS, timing, 0.4)
    t = np.array([0.0, 0.5, 1.0, 1.5, 2.0])
    n = np.round(t / timing.step)
    np.testing.assert_allclose(knots[:, 0], 0.4 * timing.step**2 * n * (n + 1) / 2, atol=1e-9)
    np.testing.assert_allclose(knots[:, 1:], np.tile([0.0, 2.0], (5, 1)), atol=1e-12)
    np.testing.assert_allclose(end_velocity, [0.8, 0.0, 0.0], atol=1e-9)
    config = PlannerConfig(limits=PAPER_LIMITS, follower=timing)
    result = plan_viewpoint(commanded, 0.0, request, config)
    assert result.feasible, result.reason
    np.testing.assert_allclose(result.segment_times[:4], 0.5)
    for k in range(5):
        np.testing.assert_allclose(result.trajectory.value(t[k]).ravel()[:3], knots[k], atol=1e-7)
    timed = plan_viewpoint(commanded, 0.0, request, PlannerConfig(limits=PAPER_LIMITS))
    assert timed.feasible
    assert result.trajectory.value(1.0)[0, 0] > 2 * timed.trajectory.value(1.0)[0, 0]


def test_the_follower_tries_its_acceleration_fractions_in_order_and_flies_the_first_feasible():
    # The chase of the test above. At 0.8 a_max the min-snap through the follower's knots peaks
    # at 1.53 m/s^2 (from a hover the polynomial must ramp up what the follower takes at once) and
    # is refused; at 0.4 a_max (0.985 m/s^2) it is flown, with the knots a h^2 n (n + 1) / 2 of
    # the test above. A ladder is tried in order: (0.8, 0.4) flies 0.4; (0.4, 0.35) flies 0.4
    # too, not 0.35; (0.8,) alone falls back to the limits' timing.
    commanded = np.zeros((4, 4))
    commanded[0, :3] = [0.0, 0.0, 2.0]
    request = ViewpointRequest(
        np.array([6.0, 0.0, 2.0]), 0.0, np.array([6.0, -4.0, 1.0]), 0, 0.0, np.array([0.8, 0.0, 0.0]), 0.0
    )
    t = np.array([0.5, 1.0, 1.5, 2.0])
    n = np.round(t / FollowerTiming().step)
    flown = 0.4 * FollowerTiming().step ** 2 * n * (n + 1) / 2
    for fractions, follower_flown in (((0.8, 0.4), True), ((0.4, 0.35), True), ((0.8,), False)):
        config = PlannerConfig(limits=PAPER_LIMITS, follower=FollowerTiming(acceleration_fractions=fractions))
        result = plan_viewpoint(commanded, 0.0, request, config)
        assert result.feasible, (fractions, result.reason)
        assert bool(np.allclose(result.segment_times[:4], 0.5)) == follower_flown, (
            fractions,
            result.segment_times,
        )
        if follower_flown:
            x = [result.trajectory.value(tk)[0, 0] for tk in t]
            np.testing.assert_allclose(x, flown, atol=1e-7)
            assert result.max_accel <= PAPER_LIMITS.max_acceleration


def test_the_follower_chases_a_viewpoint_no_faster_than_the_goal_velocity_cap():
    # A heading estimate that jumps gives the viewpoint a finite-difference velocity of metres per
    # second. Cruising east at 1.35 m/s (0.9 vmax, the goal velocity's cap) on a viewpoint said to
    # run east at 7 m/s: chased at the capped 1.35 m/s the follower's error is zero, so it rides
    # the cruise line exactly (its own speed limit here vmax, above the cap); chased at 7 m/s it
    # would speed up to 1.5 m/s.
    commanded = commanded_state(_cruising(1.35), 2.0)
    request = ViewpointRequest(
        np.array([2.7, 0.0, 2.0]), 0.0, np.array([2.7, -4.0, 1.0]), 0, 2.0, np.array([7.0, 0, 0]), 2.0
    )
    timing = FollowerTiming(speed_fraction=1.0)
    knots, end_velocity = follower_waypoints(commanded, 2.0, request, PAPER_LIMITS, timing, 0.8)
    expected = np.column_stack([2.7 + 1.35 * np.arange(5) * 0.5, np.zeros(5), np.full(5, 2.0)])
    np.testing.assert_allclose(knots, expected, atol=1e-9)
    np.testing.assert_allclose(end_velocity, [1.35, 0.0, 0.0], atol=1e-12)


def test_the_followers_knots_keep_the_requests_yaw_relative_to_the_subject():
    # The subject at the origin; the request 3.5 m east with the nose 0.1 rad left of the subject
    # (yaw pi + 0.1). Knots a quarter circle around the subject (east, north-east, north): the nose
    # keeps pointing 0.1 rad left of the subject at each, pi + 0.1, -3/4 pi + 0.1, -pi/2 + 0.1
    # (unwrapped: 5/4 pi + 0.1, 3/2 pi + 0.1), not a line from the commanded yaw to the
    # request's. A commanded yaw 0.3 rad off at the start is taken out linearly: +0.3, +0.15, 0.
    r = 3.5
    knots = np.array([[r, 0, 2], [r / math.sqrt(2), r / math.sqrt(2), 2], [0, r, 2]])
    request_position, subject, yaw_des = np.array([r, 0, 2]), np.zeros(3), math.pi + 0.1
    expected = np.array([math.pi, 1.25 * math.pi, 1.5 * math.pi]) + 0.1
    np.testing.assert_allclose(
        follower_yaws(knots, math.pi + 0.1, yaw_des, request_position, subject), expected
    )
    np.testing.assert_allclose(
        follower_yaws(knots, math.pi + 0.4, yaw_des, request_position, subject), expected + [0.3, 0.15, 0.0]
    )


def test_a_follower_plan_passes_its_goal_still_turning_at_the_knots_yaw_rate():
    # Riding east with the viewpoint (the test below), the subject 4 m to the side: the bearing
    # to it turns as the drone passes, so the knots' yaws (tested above) turn. The goal is passed
    # turning at their last slope, (yaw_4 - yaw_3) / 0.5 s, as it is passed moving: brought to
    # rest there, a steady turn overshot max_yaw_rate between the knots.
    commanded = commanded_state(_cruising(1.0), 2.0)
    subject = np.array([2.0, -4.0, 1.0])
    request = ViewpointRequest(np.array([2.6, 0.0, 2.0]), 0.0, subject, 0, 2.0, np.array([1.0, 0, 0]), 2.6)
    result = plan_viewpoint(
        commanded, 2.0, request, PlannerConfig(limits=PAPER_LIMITS, follower=FollowerTiming())
    )
    assert result.feasible, result.reason
    # By hand: the knots are the cruise line x = 2, 2.5, ..., 4 (y = 0). The request's yaw 0 at
    # x = 2.6 is d = -atan2(-4, -0.6) from its bearing to the subject; each knot's yaw is its
    # bearing atan2(-4, 2 - x) plus d, plus the commanded yaw's offset from that at x = 2,
    # c = 0 - (-pi/2 + d), times 1 - k/4. Between the last two knots: the bearing's step from
    # x = 3.5 to 4 less c / 4, over 0.5 s.
    c = math.pi / 2 + math.atan2(-4.0, -0.6)
    step = math.atan2(-4.0, -2.0) - math.atan2(-4.0, -1.5) - c / 4
    assert abs(step) > 0.05  # a turn worth checking
    yaw_rate_at_goal = result.trajectory.EvalDerivative(4.0, 1)[3, 0]
    assert yaw_rate_at_goal == pytest.approx(step / 0.5, abs=1e-6)


def test_a_follower_riding_with_its_viewpoint_flies_the_viewpoints_line():
    # Cruising east at 1 m/s on the viewpoint, which moves east at 1 m/s: the follower's error is
    # zero throughout, so its knots are the cruise line and so is the plan (within 1 mm, as the
    # intercept's: the braking after the goal bends it slightly).
    commanded = commanded_state(_cruising(1.0), 2.0)
    request = ViewpointRequest(
        np.array([2.6, 0.0, 2.0]), 0.0, np.array([2.0, -4.0, 1.0]), 0, 2.0, np.array([1.0, 0, 0]), 2.6
    )
    config = PlannerConfig(limits=PAPER_LIMITS, follower=FollowerTiming())
    result = plan_viewpoint(commanded, 2.0, request, config)
    assert result.feasible, result.reason
    for t in (2.25, 2.5, 3.0, 4.0):
        np.testing.assert_allclose(result.trajectory.value(t).ravel()[:3], [t, 0.0, 2.0], atol=1e-3)


def test_a_follower_plan_that_would_spin_the_yaw_too_fast_falls_back_to_the_limits_timing():
    # The follower's times ignore yaw. Asked to turn 2 rad during its 2 s (1 rad/s on average,
    # the limit itself, so the polynomial's peak is above it), its plan is refused and the limits'
    # timing, which times the yaw by the yaw profile, is tried instead (here it brakes harder
    # than a_max and is refused too: the planner then keeps its old plan); a 0.2 rad turn keeps
    # the follower's plan (its 0.5 s knots).
    commanded = commanded_state(_cruising(1.0), 2.0)
    config = PlannerConfig(limits=PAPER_LIMITS, follower=FollowerTiming())
    for turn, follower_used in ((0.2, True), (2.0, False)):
        request = ViewpointRequest(
            np.array([2.6, 0.0, 2.0]), turn, np.array([2.0, -4.0, 1.0]), 0, 2.0, np.array([1.0, 0, 0]), 2.6
        )
        result = plan_viewpoint(commanded, 2.0, request, config)
        assert result.feasible == follower_used, result.reason
        assert bool(np.allclose(result.segment_times[:4], 0.5)) == follower_used, result.segment_times
        if follower_used:
            yaw_rate = sample_kinematics(result.trajectory, 0.01).velocity[:, 3]
            assert np.abs(yaw_rate).max() <= PAPER_LIMITS.max_yaw_rate


# ---------------------------------------------------------------- planner: LeafSystem in isolation

SUBJECT = np.array([0.0, 0.0, 1.0])
PERIOD = 0.05


def _planner(config=None, start=(4.0, 0.0, 2.0), yaw=math.pi):
    dut = TrajectoryPlanner(period=PERIOD, config=config)
    context = dut.CreateDefaultContext()
    state = np.zeros(12)
    state[0:3], state[5] = start, yaw
    dut.GetInputPort("vehicle_state").FixValue(context, state)
    dut.GetInputPort("viewpoint_request").FixValue(context, ViewpointRequest())
    simulator = Simulator(dut, context)
    simulator.Initialize()
    return dut, context, simulator


def _request(position, yaw, request_id):
    return ViewpointRequest(np.asarray(position, dtype=float), yaw, SUBJECT, request_id, 0.0)


def test_planner_starts_hovering_at_the_vehicle():
    dut, context, simulator = _planner(start=(1.0, 2.0, 3.0), yaw=0.5)
    simulator.AdvanceTo(0.3)
    trajectory = dut.GetOutputPort("trajectory").Eval(context)
    np.testing.assert_allclose(setpoint_from_trajectory(trajectory, 0.3)[:3], [1.0, 2.0, 3.0])
    assert setpoint_from_trajectory(trajectory, 0.3)[12] == 0.5
    assert dut.GetOutputPort("plan_status").Eval(context) == PlanStatus()


def test_planner_flies_to_the_viewpoint_and_replans_mid_flight_without_a_jump():
    dut, context, simulator = _planner()
    first = np.array([-1.0, 4.0, 2.5])
    dut.GetInputPort("viewpoint_request").FixValue(context, _request(first, -2.0, 0))
    simulator.AdvanceTo(0.02)
    trajectory = dut.GetOutputPort("trajectory").Eval(context)
    status = dut.GetOutputPort("plan_status").Eval(context)
    assert status.feasible and status.active_request_id == 0 and status.solver_name == "EqConstrainedQP"
    assert trajectory.start_time() == 0.0
    np.testing.assert_allclose(trajectory.value(0.0).ravel()[:3], [4.0, 0.0, 2.0], atol=1e-9)
    # Yaw pi -> -2 turns the short way (to 2 pi - 2 = 4.28), not -5.14 rad.
    np.testing.assert_allclose(
        trajectory.value(trajectory.end_time()).ravel(), [*first, 2 * math.pi - 2.0], atol=1e-9
    )

    # Mid-flight, at a period boundary, a second request.
    switch = 40 * PERIOD
    assert switch < trajectory.end_time()
    simulator.AdvanceTo(switch)  # leaves the update at `switch` pending
    old = trajectory.Clone()
    second = np.array([0.0, -4.5, 3.0])
    dut.GetInputPort("viewpoint_request").FixValue(context, _request(second, 0.0, 1))
    simulator.AdvanceTo(switch + 0.01)
    new = dut.GetOutputPort("trajectory").Eval(context)
    assert dut.GetOutputPort("plan_status").Eval(context).active_request_id == 1
    assert new.start_time() == pytest.approx(switch)
    np.testing.assert_allclose(
        setpoint_from_trajectory(new, switch), setpoint_from_trajectory(old, switch), atol=1e-8
    )
    assert np.linalg.norm(setpoint_from_trajectory(old, switch)[3:6]) > 0.3  # it was really moving
    np.testing.assert_allclose(new.value(new.end_time()).ravel()[:3], second, atol=1e-9)
    # Same request id again (even with other content): no replanning.
    dut.GetInputPort("viewpoint_request").FixValue(context, _request(first, 0.0, 1))
    simulator.AdvanceTo(switch + 0.2)
    assert dut.GetOutputPort("trajectory").Eval(context).end_time() == new.end_time()


def test_planner_holds_when_the_request_is_infeasible():
    # Segment times planned at 4x the limits: 1.2^4 = 2.07 of stretch cannot bring them back.
    rushed = PlannerConfig(
        limits=KinematicLimits(timing_speed_fraction=4.0, timing_acceleration_fraction=4.0)
    )
    dut, context, simulator = _planner(config=rushed)
    dut.GetInputPort("viewpoint_request").FixValue(context, _request([-4.0, 0.5, 2.5], 0.0, 0))
    simulator.AdvanceTo(1.0)
    status = dut.GetOutputPort("plan_status").Eval(context)
    assert not status.feasible and status.iterations == 5 and "speed" in status.reason
    assert status.active_request_id == NO_REQUEST and status.last_request_id == 0
    trajectory = dut.GetOutputPort("trajectory").Eval(context)
    for t in (0.0, 0.5, 1.0, 10.0):
        np.testing.assert_allclose(setpoint_from_trajectory(trajectory, t)[:3], [4.0, 0.0, 2.0])
    np.testing.assert_allclose(
        trajectory.value(0.0).ravel(), hover_trajectory([4.0, 0.0, 2.0], math.pi, 0.0).value(0.0).ravel()
    )


def _coefficients_at(durations, waypoints, start):
    return solve_min_snap_kkt(durations, waypoints, start)


def test_cached_programs_answer_each_layout_like_a_fresh_solve():
    # One program per layout, updated per call: alternating layouts (10 segments from rest, 3
    # segments from a moving start, a knot without a waypoint) and numbers must never leak from
    # one call into the next. The reference is the independent numpy KKT solve.
    from pydrake.solvers import ClarabelSolver

    rng = np.random.default_rng(4)
    for trial in range(6):
        m = (10, 3, 4)[trial % 3]
        waypoints = np.cumsum(rng.normal(0, 1.0, (m + 1, 4)), axis=0)
        start = np.zeros((3, 4)) if m == 10 else rng.normal(0, 0.5, (3, 4))
        if m == 4:
            waypoints[2] = np.nan
        durations = rng.uniform(0.5, 2.0, m)
        ours, cost, _ = solve_min_snap(durations, waypoints, start, solver=ClarabelSolver())
        reference, reference_cost = _coefficients_at(durations, waypoints, start)
        np.testing.assert_allclose(ours, reference, atol=1e-6 * np.abs(reference).max())
        assert cost == pytest.approx(reference_cost, rel=1e-6)


@pytest.mark.parametrize("solver", ["program", "kkt"])
def test_a_turn_on_the_spot_is_stretched_until_its_yaw_rate_is_within_the_limit(solver):
    # A 1 rad turn on the spot, from rest to rest. The yaw trapezoid (1 rad/s, 2 rad/s^2) times
    # it 0.5 + 0.5 + 0.5 = 1.5 s. One segment at rest at both ends is the septic, whose peak rate
    # is 35/16 of the average: 2.1875 / 1.5 = 1.458 rad/s, over the limit. Stretched by 1.2:
    # 1.215, then 1.013 (still over), then 0.844 at 1.5 * 1.2^3 = 2.592 s: the fourth solve.
    waypoints = np.array([[1.0, 2.0, 3.0, 0.2], [1.0, 2.0, 3.0, 1.2]])
    limits = KinematicLimits(max_yaw_rate=1.0, max_yaw_acceleration=2.0)
    result = plan_min_snap(waypoints, np.zeros((3, 4)), limits=limits, solver=solver)
    assert result.feasible, result.reason
    assert result.iterations == 4
    np.testing.assert_allclose(result.segment_times, [1.5 * 1.2**3])
    assert result.max_yaw_rate == pytest.approx(35.0 / 16.0 / 2.592, rel=1e-4)
    sampled = sample_kinematics(result.trajectory, 0.001).velocity[:, 3]
    assert sampled.max() == pytest.approx(result.max_yaw_rate, rel=1e-4)
    # Three solves only: still over the limit, and the reason names it.
    short = plan_min_snap(waypoints, np.zeros((3, 4)), limits=limits, solver=solver, max_iterations=3)
    assert not short.feasible
    assert short.reason == "yaw rate 1.013 > 1.000 rad/s"


def test_a_start_turning_faster_than_the_yaw_limit_may_slow_down_but_not_speed_up():
    # At 1.5 rad/s (over the 1 rad/s limit, e.g. after the limit was lowered) the plan is judged
    # against the start's own rate, as the altitude against a start below the floor: a plan that
    # brakes the turn is flown, one that would turn faster still is refused.
    start = np.zeros((3, 4))
    start[0, 3] = 1.5
    ahead = np.array([[0.0, 0.0, 2.0, 0.0], [0.0, 0.0, 2.0, 1.0]])
    result = plan_min_snap(ahead, start, limits=KinematicLimits(), segment_times=[2.0], max_iterations=1)
    assert result.feasible, result.reason
    assert result.max_yaw_rate == pytest.approx(1.5, rel=1e-6)
    rushed = plan_min_snap(ahead, start, limits=KinematicLimits(), segment_times=[0.5], max_iterations=1)
    assert not rushed.feasible and rushed.reason.startswith("yaw rate")
    assert "> 1.500 rad/s" in rushed.reason


def test_a_stretch_from_rest_reuses_the_first_solution_exactly():
    # From rest the stretched problem's solution in normalized time is the first one (Q, A and
    # the right-hand side are unchanged): the plan must equal a solve at its final times.
    waypoints = np.array([[0, 0, 2, 0], [3, 0, 2, 0], [6, 1, 3, 0.5]], float)
    result = plan_min_snap(waypoints, np.zeros((3, 4)), solver="clarabel")
    assert result.iterations > 1  # the case needs stretching
    reference, reference_cost = solve_min_snap_kkt(result.segment_times, waypoints, np.zeros((3, 4)))
    expected = trajectory_from_coefficients(reference, result.segment_times)
    times = np.linspace(0, result.segment_times.sum(), 50)
    np.testing.assert_allclose(
        result.trajectory.vector_values(times), expected.vector_values(times), atol=1e-6
    )
    assert result.cost == pytest.approx(reference_cost, rel=1e-6)
