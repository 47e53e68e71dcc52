"""Minimum-snap trajectories through waypoints (paper Sec. IV-C, Eq. 11-15).

Formulation (the choices the paper leaves open):

* Each of the four dimensions ``x, y, z, yaw`` is a piecewise polynomial of ``degree`` 7 (Eq. 11),
  one segment between consecutive waypoints. A segment is written in its own **normalized time**
  ``tau = (t - t_i) / T_i`` in [0, 1], ``f(t) = sum_j c_j tau^j``, so every coefficient is O(size
  of the motion) whatever the segment's duration; ``d^k f/dt^k = T_i^-k d^k f/dtau^k``. The
  returned PiecewisePolynomial is in Drake's local seconds (``c_j / T_i^j``).
* Cost (Eq. 12, k = 4): ``J = sum_mu sum_i int (d^4 f/dt^4)^2 dt = sum T_i^-7 c^T Qhat c`` with the
  exact closed-form Hessian ``Qhat_jl = j!/(j-4)! l!/(l-4)! / (j + l - 7)`` (``snap_hessian``). The
  program's cost is ``J`` times the constant ``T_mean^7`` (same minimizer, O(1) entries).
* Constraints ``A p = d`` (Eq. 13-15): the position at both ends of every segment (Eq. 13);
  continuity of derivatives 1..``continuity`` (default 4, i.e. C4) at interior waypoints (Eq. 14);
  the current velocity, acceleration and jerk at the start; rest (v = a = j = 0) at the end.
  For degree 7 the optimum is C6 whatever is imposed from C3 up (the natural conditions of the
  snap functional make the jumps of derivatives 4..6 vanish; 4..5 at a knot whose velocity is
  given), which the tests check. An interior
  waypoint row of NaN is a knot without a waypoint (Eq. 13's "if there exists a waypoint"): only
  continuity holds there.
* Two forms of that QP, the same minimizer (the tests check they agree):
  - the full form ``min_snap_qp`` (coefficients as unknowns, ``A p = d`` as written; derivative
    rows in units of ``T_mean^k``, every row scaled to unit norm), solved by
    ``solve_min_snap_kkt`` (numpy, one KKT factorization for the four dimensions, ~0.6 ms);
  - the knot-derivative form (``_KnotLayout``): a degree-7 segment is fixed by derivatives 0..3
    at its two ends, so the unknowns are the derivatives at the knots. Sharing them is Eq. 14
    (C3) by construction; the waypoints, the start state and the rest at the end fix some of
    them, and the QP over the others has no constraints and a positive-definite Hessian
    (4 x 27 unknowns for 10 segments instead of 320 unknowns and 248 equalities).
    ``solve_min_snap`` gives it to ONE ``MathematicalProgram`` for all four dimensions (the
    paper's single equation), built once per layout and updated per request, solved by
    ``pydrake.solvers.Solve``, which picks Drake's ``EqConstrainedQP`` (a Cholesky solve):
    ~0.35 ms. The full form in a program takes ``EqConstrainedQP``'s null-space branch (its Q is
    only semidefinite), a dense JacobiSVD of ``A``: ~60 ms.
  ``plan_min_snap(solver=...)`` selects ``"program"`` (the default), ``"clarabel"`` (the same
  program given to ``ClarabelSolver``) or ``"kkt"``.
* Times (paper ref. [18]): a trapezoidal speed profile over the whole path gives the time at
  which each waypoint is reached, from the current speed along the path to rest; the same for yaw
  with yaw limits; each segment takes the larger. The profile uses 90 % of ``max_speed`` and 50 %
  of ``max_acceleration`` (a polynomial cannot follow a trapezoid's corners; see
  ``KinematicLimits``). A start velocity off the path (sideways or backward) first gets a braking
  segment ending at a knot without a waypoint (``_initial_timing``).
* Feasibility (paper): sample speed and acceleration norms densely (64 per segment, peaks refined
  by a parabola), and the yaw rate (ours: the paper checks only the translation, but the
  polynomial overshoots the yaw trapezoid up to 2x and plans with given times are not timed by
  it); if above ``max_speed`` / ``max_acceleration`` / ``max_yaw_rate``, scale all segment times
  by 1.2 and re-solve, at most 5 solves in all; still infeasible is reported (``feasible`` False) and the
  planner does not move. Waypoints below ``min_altitude`` are raised to it; a sampled dip below it
  (or closer than ``keep_out_radius`` to ``keep_out_center``, the subject) makes the trajectory
  infeasible like a speed violation; they are not added as inequality constraints, which keeps
  the QP equality-constrained. A trajectory that *starts* lower (or closer) than the floor, or
  turning faster than the yaw limit, is only required not to make it worse than its start.
"""

from __future__ import annotations

import functools
import math
import threading
from dataclasses import dataclass, replace

import numpy as np
from pydrake.polynomial import Polynomial
from pydrake.solvers import ClarabelSolver, MathematicalProgram, Solve, SolverId, SolverOptions
from pydrake.trajectories import PiecewisePolynomial

# Rows of every trajectory here: x, y, z, yaw.
NUM_DIMS = 4
SNAP_ORDER = 4
# Derivatives fixed at the ends: velocity, acceleration, jerk.
BOUNDARY_ORDER = 3
# Relative slack on the limit checks, so that a trajectory exactly at a limit passes.
_LIMIT_TOL = 1e-6
_LENGTH_TOL = 1e-9
_ALTITUDE_MARGIN = 1e-3
KKT_SOLVER_NAME = "numpy KKT"
# A unit-norm constraint row closer than this to the span of the others is dependent on them; a
# dependent row the solution misses by more than this (relative to the data) contradicts them.
_DEPENDENT_ROW_TOL = 1e-9
_CONSISTENCY_TOL = 1e-7
# The choices of plan_min_snap's ``solver``.
SOLVERS = ("program", "clarabel", "kkt")
# EqConstrainedQP accepts a solution when ||A x - b|| <= tol ||b||; its default (Eigen's dummy
# precision, 1e-12) rejects exact solutions of the full form's square (unique-solution) cases at
# cond(A) ~ 1e3 (the benchmark's program of the full form; the knot form has no constraint).
_SOLVER_OPTIONS = SolverOptions()
_SOLVER_OPTIONS.SetOption(SolverId("EqConstrainedQP"), "FeasibilityTol", 1e-9)
# Clarabel's default tolerances (1e-8) left ~1e-6 errors in the full form's start constraints'
# higher derivatives (the knot form fixes them exactly) and leave ~1e-8 relative in its optimum:
# tighten them so the solver paths agree.
for _name in ("tol_feas", "tol_gap_abs", "tol_gap_rel"):
    _SOLVER_OPTIONS.SetOption(ClarabelSolver.id(), _name, 1e-12)


@dataclass(frozen=True)
class KinematicLimits:
    """Physical limits of the camera drone (paper Sec. IV-C defaults).

    Attributes:
        max_speed: translational speed limit, m/s (checked on the trajectory).
        max_acceleration: translational acceleration limit, m/s^2 (checked on the trajectory).
        max_yaw_rate: yaw rate limit, rad/s (times the segments and is checked on the trajectory:
            a min-snap polynomial overshoots its trapezoid, and plans with given segment times
            are not timed by it at all).
        max_yaw_acceleration: yaw acceleration used only to time the segments, rad/s^2.
        min_altitude: lowest allowed z, m (waypoints raised to it; trajectory checked).
        min_segment_time: shortest segment duration, s.
        timing_speed_fraction, timing_acceleration_fraction: the segment-time profile uses these
            fractions of ``max_speed`` / ``max_acceleration``. A min-snap polynomial does not
            follow a trapezoid's corners: its speed overshoots the cruise by a few percent and it
            needs about twice the ramp time, so with the full limits the first solve is almost
            always infeasible and needs 3-4 stretches. With 0.9 / 0.5 the first or second solve is
            feasible in most cases, as the paper reports.
        brake_knot_speed: a start velocity component off the path direction (sideways or
            backward) above this adds a braking segment whose end has no waypoint, m/s.
        max_jerk: translational jerk limit, m/s^3 (checked on the trajectory; the paper checks
            none: inf). A real autopilot shapes its targets at its own jerk limit (ArduCopter
            5 m/s^3) and overshoots the speed of a plan that changes acceleration faster.
    """

    max_speed: float = 1.5
    max_acceleration: float = 2.5
    max_yaw_rate: float = 1.0
    max_yaw_acceleration: float = 2.0
    min_altitude: float = 1.0
    min_segment_time: float = 0.2
    timing_speed_fraction: float = 0.9
    timing_acceleration_fraction: float = 0.5
    brake_knot_speed: float = 0.05
    max_jerk: float = math.inf


@dataclass(frozen=True, eq=False)
class MinSnapResult:
    """The outcome of ``plan_min_snap``.

    Attributes:
        coefficients: (M, 4, n + 1) the last solve's polynomial coefficients in normalized time
            (``trajectory_from_coefficients``), even if infeasible.
        start_time: absolute time of the first waypoint, s.
        feasible: within the speed, acceleration, yaw-rate, altitude and keep-out limits.
        iterations: timings tried (1 = the first was feasible); each stretch re-solves the QP
            unless the start is at rest, whose stretched solution is the first one (plan_min_snap).
        reason: "ok", or why the last iteration is infeasible.
        solver_name: the solver ``Solve`` picked.
        max_speed: sampled maximum speed of ``trajectory``, m/s.
        max_accel: sampled maximum acceleration norm, m/s^2.
        segment_times: (M,) durations of the segments of ``trajectory``, s.
        cost: the snap cost J (Eq. 12, physical units) of ``trajectory``.
        min_altitude: sampled minimum z, m.
        min_keep_out_distance: sampled minimum distance to the keep-out centre (inf without one).
        max_yaw_rate: sampled maximum |yaw rate|, rad/s.

    ``trajectory`` (rows x, y, z, yaw over absolute time) is built on first use: a refused plan
    is usually dropped unread, and building the PiecewisePolynomial was a fifth of a tracking
    rung's time.
    """

    coefficients: np.ndarray
    start_time: float
    feasible: bool
    iterations: int
    reason: str
    solver_name: str
    max_speed: float
    max_accel: float
    segment_times: np.ndarray
    cost: float = float("nan")
    min_altitude: float = float("nan")
    min_keep_out_distance: float = float("inf")
    max_yaw_rate: float = float("nan")

    @functools.cached_property
    def trajectory(self) -> PiecewisePolynomial:
        return trajectory_from_coefficients(self.coefficients, self.segment_times, self.start_time)


@dataclass(frozen=True, eq=False)
class KinematicSamples:
    """A trajectory sampled on a time grid; every array is (N, 4) with columns x, y, z, yaw."""

    times: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray

    @property
    def speed(self) -> np.ndarray:
        """Translational speed, (N,)."""
        return np.linalg.norm(self.velocity[:, :3], axis=1)

    @property
    def acceleration_norm(self) -> np.ndarray:
        """Translational acceleration norm, (N,)."""
        return np.linalg.norm(self.acceleration[:, :3], axis=1)


def sample_kinematics(trajectory: PiecewisePolynomial, dt: float) -> KinematicSamples:
    """Samples a 4-row trajectory and its first three derivatives every ``dt`` (end time included)."""
    start, end = trajectory.start_time(), trajectory.end_time()
    times = np.arange(start, end, dt)
    times = np.append(times, end) if times.size == 0 or times[-1] < end else times
    columns = [trajectory.vector_values(times)]
    derivative = trajectory
    for _ in range(3):
        derivative = derivative.derivative(1)
        columns.append(derivative.vector_values(times))
    return KinematicSamples(times, *(c.T for c in columns))


def _falling_factorial(j: np.ndarray, k: int) -> np.ndarray:
    """``j! / (j - k)!`` elementwise (0 where j < k)."""
    out = np.ones_like(j, dtype=float)
    for m in range(k):
        out *= j - m
    return np.where(j >= k, out, 0.0)


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)  # cached: shared by every caller
    return array


@functools.cache
def snap_hessian(degree: int = 7, order: int = SNAP_ORDER) -> np.ndarray:
    """``Qhat`` with ``int_0^1 (d^order f / dtau^order)^2 dtau = c^T Qhat c`` for ``f = sum c_j tau^j``."""
    j = np.arange(degree + 1)
    factor = _falling_factorial(j, order)
    power = j[:, None] + j[None, :] - 2 * order + 1
    with np.errstate(divide="ignore", invalid="ignore"):
        hessian = np.outer(factor, factor) / power
    return _read_only(np.where((j[:, None] >= order) & (j[None, :] >= order), hessian, 0.0))


@functools.cache
def _derivative_row(degree: int, order: int, tau: float) -> np.ndarray:
    """Row ``r`` with ``d^order/dtau^order sum c_j tau^j = r . c`` at ``tau`` (0 or 1)."""
    j = np.arange(degree + 1)
    factor = _falling_factorial(j, order)
    exponent = np.maximum(j - order, 0)
    return _read_only(factor * float(tau) ** exponent)


def _check_layout(durations, waypoints, start_derivatives, degree, continuity, knot_velocities=None):
    """The arguments as arrays, checked; ``knot_velocities`` as (M + 1, dims), NaN where free."""
    durations = np.asarray(durations, dtype=float)
    waypoints = np.asarray(waypoints, dtype=float)
    if waypoints.ndim != 2 or waypoints.shape[0] != durations.size + 1:
        raise ValueError(
            f"need M + 1 waypoint rows for M = {durations.size} durations, got {waypoints.shape}"
        )
    if not np.all(durations > 0.0):
        raise ValueError(f"segment durations must be positive, got {durations}")
    if degree < 2 * BOUNDARY_ORDER + 1:
        raise ValueError(
            f"degree must be >= {2 * BOUNDARY_ORDER + 1} to meet the end conditions, got {degree}"
        )
    if not SNAP_ORDER <= continuity <= degree - 1:
        raise ValueError(f"continuity must be in [{SNAP_ORDER}, {degree - 1}], got {continuity}")
    finite = np.isfinite(waypoints)
    if not (finite[0].all() and finite[-1].all()) or not np.all(finite.all(axis=1) | ~finite.any(axis=1)):
        raise ValueError("waypoints must be finite at both ends; an interior row is either finite or all NaN")
    dims = waypoints.shape[1]
    if start_derivatives is None:
        start_derivatives = np.zeros((0, dims))
    start_derivatives = np.asarray(start_derivatives, dtype=float).reshape(-1, dims)
    if start_derivatives.shape[0] > BOUNDARY_ORDER:
        raise ValueError(
            f"at most {BOUNDARY_ORDER} start derivatives (v, a, j), got {start_derivatives.shape[0]}"
        )
    if not np.all(np.isfinite(start_derivatives)):
        raise ValueError(f"start derivatives must be finite, got {start_derivatives.tolist()}")
    if knot_velocities is None:
        return durations, waypoints, start_derivatives, np.full(waypoints.shape, np.nan)
    knot_velocities = np.asarray(knot_velocities, dtype=float)
    given = np.isfinite(knot_velocities)
    if (
        knot_velocities.shape != waypoints.shape
        or not np.all(given.all(axis=1) | ~given.any(axis=1))
        or given[0].any()
        or given[-1].any()
    ):
        raise ValueError(
            "knot_velocities must be (M + 1, dims) like the waypoints, each interior row finite or all"
            " NaN, the first and last all NaN (the start's velocity is a start derivative; the end is"
            " at rest)"
        )
    return durations, waypoints, start_derivatives, knot_velocities


def _row_flags(rows: np.ndarray) -> tuple:
    """Which rows are all-NaN (a layout key: knots without a waypoint, or without a velocity;
    checked rows are all finite or all NaN, so the first column tells)."""
    return tuple((~np.isfinite(rows[:, 0])).tolist())


@dataclass(frozen=True, eq=False)
class _Layout:
    """Everything of Eq. 13-15's QP that depends only on its shape (segments, knots without a
    waypoint, start derivatives, degree, continuity, knots with a given velocity), so a request
    only fills in numbers.

    Every row of ``A`` is a derivative row of some order ``k`` at a segment end; in normalized time
    it carries ``ratio_i^k`` of the segment ``i`` its column belongs to:
    ``A = A0 * (ratio^k)[power_index]`` (a table of powers per order and segment, gathered)
    before the rows are normalized."""

    a0: np.ndarray  # (rows, M (n + 1)) derivative rows at ratio 1, signs included
    orders: np.ndarray  # (continuity + 1, 1) derivative orders 0..continuity
    power_index: np.ndarray  # (rows, M (n + 1)) flat index of (row's order, column's segment)
    position_rows: np.ndarray  # rows fixed by a waypoint (Eq. 13) ...
    position_waypoints: np.ndarray  # ... and that waypoint's index
    start_rows: np.ndarray  # rows of the start's velocity, acceleration, jerk
    velocity_rows: np.ndarray  # rows fixing a knot's velocity ...
    velocity_knots: np.ndarray  # ... and that knot's index
    width: int  # n + 1


@functools.cache
def _layout(
    num_segments: int, free: tuple, num_start: int, degree: int, continuity: int, no_velocity: tuple
) -> _Layout:
    width = degree + 1
    at = {(k, tau): _derivative_row(degree, k, tau) for k in range(continuity + 1) for tau in (0, 1)}
    rows, orders, position_rows, position_waypoints, start_rows = [], [], [], [], []
    velocity_rows, velocity_knots = [], []

    def add(order, *blocks):
        row = np.zeros(num_segments * width)
        for segment, values in blocks:
            row[segment * width : (segment + 1) * width] = values
        rows.append(row)
        orders.append(order)
        return len(rows) - 1

    for i in range(num_segments):  # Eq. 13: both ends of every segment that has a waypoint there
        for tau in (0, 1):
            if not free[i + tau]:
                position_rows.append(add(0, (i, at[(0, tau)])))
                position_waypoints.append(i + tau)
    for i in range(num_segments - 1):  # Eq. 14: derivatives 1..continuity (and 0 at a free knot)
        for k in range(0 if free[i + 1] else 1, continuity + 1):
            add(k, (i, at[(k, 1)]), (i + 1, -at[(k, 0)]))
    for k in range(1, num_start + 1):  # start = current state
        start_rows.append(add(k, (0, at[(k, 0)])))
    for k in range(1, BOUNDARY_ORDER + 1):  # end at rest
        add(k, (num_segments - 1, at[(k, 1)]))
    for knot in range(1, num_segments):  # a velocity given at an interior knot
        if not no_velocity[knot]:
            velocity_rows.append(add(1, (knot - 1, at[(1, 1)])))
            velocity_knots.append(knot)
    column_segment = np.repeat(np.arange(num_segments), width)
    return _Layout(
        a0=_read_only(np.array(rows)),
        orders=_read_only(np.arange(continuity + 1, dtype=float)[:, None]),
        power_index=_read_only(np.array(orders)[:, None] * num_segments + column_segment[None, :]),
        position_rows=_read_only(np.array(position_rows, dtype=int)),
        position_waypoints=_read_only(np.array(position_waypoints, dtype=int)),
        start_rows=_read_only(np.array(start_rows, dtype=int)),
        velocity_rows=_read_only(np.array(velocity_rows, dtype=int)),
        velocity_knots=_read_only(np.array(velocity_knots, dtype=int)),
        width=width,
    )


def min_snap_qp(
    durations,
    waypoints,
    start_derivatives=None,
    *,
    degree: int = 7,
    continuity: int = SNAP_ORDER,
    knot_velocities=None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The QP of Eq. 15 for ONE dimension in normalized time: ``(Q, A, D, scale)``.

    ``Q`` (M(n+1) square) and ``A`` are shared by the dimensions; ``D`` has one column per
    dimension. The coefficient vector of a dimension is segment-major (segment i's ``c_0..c_n``).
    The physical cost is ``J = p^T Q p / scale``.

    Args:
        durations: (M,) segment durations, s.
        waypoints: (M + 1, dims) positions at the segment ends (the start included); an
            all-NaN interior row is a knot without a waypoint (Eq. 13 "if there exists a
            waypoint"): only continuity (derivatives 0..``continuity``) holds there.
        start_derivatives: (r, dims), r <= 3: velocity, acceleration, jerk at the start (higher
            ones left free when omitted). The end is at rest.
        degree: polynomial degree n (>= 7).
        continuity: highest derivative continuous at interior waypoints (4..n-1).
        knot_velocities: (M + 1, dims), NaN but at interior knots whose velocity is given (a
            moving goal: ``plan_min_snap(goal_velocity=...)``).
    """
    durations, waypoints, start_derivatives, knot_velocities = _check_layout(
        durations, waypoints, start_derivatives, degree, continuity, knot_velocities
    )
    layout = _layout(
        durations.size,
        _row_flags(waypoints),
        start_derivatives.shape[0],
        degree,
        continuity,
        _row_flags(knot_velocities),
    )
    num_segments, width = durations.size, layout.width
    t_ref = float(np.mean(durations))
    scale = t_ref ** (2 * SNAP_ORDER - 1)
    ratio = t_ref / durations  # converts d/dtau on a segment into t_ref * d/dt
    q = np.zeros((num_segments, width, num_segments, width))
    segments = np.arange(num_segments)
    q[segments, :, segments, :] = (
        snap_hessian(degree)[None] * (scale / durations ** (2 * SNAP_ORDER - 1))[:, None, None]
    )
    a = layout.a0 * np.take(ratio[None, :] ** layout.orders, layout.power_index)
    d = np.zeros((a.shape[0], waypoints.shape[1]))
    d[layout.position_rows] = waypoints[layout.position_waypoints]
    orders = np.arange(1, start_derivatives.shape[0] + 1)[:, None]
    d[layout.start_rows] = start_derivatives * t_ref**orders
    d[layout.velocity_rows] = knot_velocities[layout.velocity_knots] * t_ref
    # Unit rows (same feasible set): the derivative rows carry factors up to 7!/1! otherwise.
    norms = np.linalg.norm(a, axis=1)
    return q.reshape(num_segments * width, -1), a / norms[:, None], d / norms[:, None], scale


@dataclass(frozen=True, eq=False)
class _KnotLayout:
    """Eq. 15 in its knot-derivative form, for one layout (segments, knots without a waypoint,
    start derivatives, degree, knots with a given velocity): everything but the numbers of a
    request.

    A segment of odd degree n = 2r + 1 is fixed by its derivatives 0..r at both ends, so the
    unknowns of a dimension are the derivatives 0..r at every knot (``per_knot`` = r + 1 of them;
    entry ``j per_knot + k`` is derivative k at knot j, in units of ``t_ref^k``). Sharing them makes
    the trajectory C^r by construction (Eq. 14); the optimum of the snap functional is C6 anyway
    (its natural conditions at a knot whose derivatives 1..3 are free). Positions at waypoints
    (Eq. 13), the start's derivatives, velocities given at knots (a moving goal) and the rest at
    the end are fixed; the QP chooses the rest, without constraints. Segment ``i``'s end values
    are the entries ``segment_entries[i]`` (contiguous); in normalized time they are
    ``e * ratio_i^-k`` and its coefficients ``end_to_coefficients @ e`` (the inverse of the
    end-derivative rows)."""

    per_knot: int
    end_to_coefficients: np.ndarray  # (n + 1, 2 per_knot)
    segment_hessian: np.ndarray  # (2 per_knot,) * 2: the snap Hessian of end values, ratio 1
    end_orders: np.ndarray  # (2 per_knot,) derivative order of each end value
    segment_entries: np.ndarray  # (M, 2 per_knot) unknowns at each segment's two ends
    free: np.ndarray  # unknowns the QP chooses
    fixed: np.ndarray  # unknowns a request fixes: ...
    fixed_by_waypoint: np.ndarray  # ... positions (index into fixed) ...
    waypoint_of: np.ndarray  # ... of these waypoints ...
    fixed_by_start: np.ndarray  # ... the start's derivatives (index into fixed) ...
    start_orders: np.ndarray  # (r_start, 1) their orders ...
    fixed_by_velocity: np.ndarray  # ... velocities given at knots (index into fixed) ...
    velocity_of: np.ndarray  # ... of these knots (the rest are 0: the end at rest)
    num_unknowns: int
    # Flat indices into the (unknowns x unknowns) Hessian: of each segment's block (M, 2 per_knot,
    # 2 per_knot; consecutive segments' blocks overlap at their shared knot), and of its
    # free-free, free-fixed and fixed-fixed parts.
    block_index: np.ndarray
    free_free: np.ndarray
    free_fixed: np.ndarray
    fixed_fixed: np.ndarray


@functools.cache
def _knot_layout(
    num_segments: int, free_knots: tuple, num_start: int, degree: int, no_velocity: tuple
) -> _KnotLayout:
    per_knot = (degree + 1) // 2
    ends = [_derivative_row(degree, k, tau) for tau in (0, 1) for k in range(per_knot)]
    end_to_coefficients = np.linalg.inv(np.array(ends))
    segment_hessian = end_to_coefficients.T @ snap_hessian(degree) @ end_to_coefficients
    free, fixed, by_waypoint, waypoint_of, by_start, by_velocity, velocity_of = [], [], [], [], [], [], []
    for knot in range(num_segments + 1):
        for k in range(per_knot):
            entry = knot * per_knot + k
            if k == 0 and not free_knots[knot]:
                by_waypoint.append(len(fixed))
                waypoint_of.append(knot)
            elif knot == 0 and 1 <= k <= num_start:
                by_start.append(len(fixed))
            elif k == 1 and not no_velocity[knot]:
                by_velocity.append(len(fixed))
                velocity_of.append(knot)
            elif not (knot == num_segments and 1 <= k <= BOUNDARY_ORDER):  # the end at rest
                free.append(entry)
                continue
            fixed.append(entry)
    first = np.arange(num_segments)[:, None] * per_knot
    size = (num_segments + 1) * per_knot
    free, fixed = np.array(free, dtype=int), np.array(fixed, dtype=int)
    return _KnotLayout(
        per_knot=per_knot,
        end_to_coefficients=_read_only(end_to_coefficients),
        segment_hessian=_read_only(0.5 * (segment_hessian + segment_hessian.T)),
        end_orders=_read_only(np.tile(np.arange(per_knot, dtype=float), 2)),
        segment_entries=_read_only(first + np.arange(2 * per_knot)[None, :]),
        free=_read_only(free),
        fixed=_read_only(fixed),
        fixed_by_waypoint=_read_only(np.array(by_waypoint, dtype=int)),
        waypoint_of=_read_only(np.array(waypoint_of, dtype=int)),
        fixed_by_start=_read_only(np.array(by_start, dtype=int)),
        start_orders=_read_only(np.arange(1, num_start + 1, dtype=float)[:, None]),
        fixed_by_velocity=_read_only(np.array(by_velocity, dtype=int)),
        velocity_of=_read_only(np.array(velocity_of, dtype=int)),
        num_unknowns=size,
        block_index=_read_only(
            (first + np.arange(2 * per_knot)[None, :])[:, :, None] * size
            + (first + np.arange(2 * per_knot)[None, :])[:, None, :]
        ),
        free_free=_read_only(free[:, None] * size + free[None, :]),
        free_fixed=_read_only(free[:, None] * size + fixed[None, :]),
        fixed_fixed=_read_only(fixed[:, None] * size + fixed[None, :]),
    )


def _knot_hessian_parts(layout: _KnotLayout, ratio: np.ndarray, to_normalized: np.ndarray):
    """(2 R_free, R_free,fixed, R_fixed) of the snap cost ``u^T R u`` over the unknowns (program
    scale): segment i contributes ``ratio_i^7 (s s^T) * H`` on its end values, ``s = ratio_i^-k``."""
    blocks = (ratio ** (2 * SNAP_ORDER - 1))[:, None, None] * (
        to_normalized[:, :, None] * to_normalized[:, None, :] * layout.segment_hessian
    )
    flat = np.bincount(
        layout.block_index.ravel(), weights=blocks.ravel(), minlength=layout.num_unknowns**2
    )  # the blocks summed where they overlap
    size = layout.free.size, layout.fixed.size
    return (
        2.0 * np.take(flat, layout.free_free),
        np.take(flat, layout.free_fixed).reshape(size),
        np.take(flat, layout.fixed_fixed),
    )


class _CachedProgram:
    """The MathematicalProgram of one knot layout, built once and updated per request.

    One cost binding per dimension over its block of the free unknowns (the dimensions share the
    Hessian, not the linear term); no constraints. Updating costs ~0.04 ms where building the
    program cost 1.6-2 ms. The cost's convexity is known (a sum of squares), so the update skips
    Drake's check."""

    def __init__(self, num_free: int, dims: int):
        self.prog = MathematicalProgram()
        self.x = self.prog.NewContinuousVariables(dims * num_free, "x")
        self.costs = [
            self.prog.AddQuadraticCost(
                np.eye(num_free), np.zeros(num_free), 0.0, self.x[k * num_free : (k + 1) * num_free], True
            ).evaluator()
            for k in range(dims)
        ]
        self.lock = threading.Lock()
        # The Hessian's parts for the last duration ratios: the feasibility loop's stretches
        # scale every segment alike, which leaves them as they are.
        self.ratio: np.ndarray | None = None
        self.parts: tuple[np.ndarray, ...] = ()


_PROGRAMS: dict[tuple, _CachedProgram] = {}
_PROGRAMS_LOCK = threading.Lock()


def _program_for(key: tuple, num_free: int, dims: int) -> _CachedProgram:
    with _PROGRAMS_LOCK:
        program = _PROGRAMS.get((key, dims))
        if program is None:
            program = _PROGRAMS[(key, dims)] = _CachedProgram(num_free, dims)
        return program


def solve_min_snap(
    durations,
    waypoints,
    start_derivatives=None,
    *,
    degree: int = 7,
    continuity: int = SNAP_ORDER,
    solver=None,
    knot_velocities=None,
) -> tuple[np.ndarray, float, str]:
    """Solves Eq. 15 for all dimensions in one MathematicalProgram (the knot-derivative form,
    ``_KnotLayout``: the same minimizer as ``min_snap_qp``'s, which ``solve_min_snap_kkt``
    solves; the tests check they agree).

    The program of each layout is built once and its costs updated per call. ``solver`` None lets
    ``pydrake.solvers.Solve`` choose: for this unconstrained convex QP it picks
    ``EqConstrainedQP`` (a Cholesky solve). Any pydrake solver can be passed instead (e.g.
    ``ClarabelSolver()``).

    Args: as ``min_snap_qp``'s; ``continuity`` at most 6 (the optimum's own smoothness) or
        (degree - 1) / 2 (the form's).
    Returns:
        ``(coefficients, cost, solver_name)``: coefficients (M, dims, n + 1) in normalized time,
        the physical snap cost J summed over dimensions, and the name of the solver used.
    Raises:
        ValueError: an even degree, or a continuity this form does not give.
        RuntimeError: if the solver fails.
    """
    checked = _check_layout(durations, waypoints, start_derivatives, degree, continuity, knot_velocities)
    _check_knot_form(degree, continuity, checked[3])
    return _solve_knot_form(*checked, degree, solver)


def _check_knot_form(degree: int, continuity: int, knot_velocities: np.ndarray) -> None:
    if degree % 2 == 0:
        raise ValueError(f"the program's knot-derivative form needs an odd degree, got {degree}")
    # The optimum's own smoothness: C6 where the knot's derivatives 1..3 are free, C5 where its
    # velocity is given (the natural condition of derivative 6 pairs with the velocity's).
    natural = 2 * SNAP_ORDER - (3 if np.isfinite(knot_velocities).any() else 2)
    if continuity > max(natural, (degree - 1) // 2):
        raise ValueError(
            f"continuity {continuity} is above what the snap optimum gives (C{natural}) for degree {degree}"
        )


def _solve_knot_form(durations, waypoints, start_derivatives, knot_velocities, degree: int, solver):
    """``solve_min_snap`` on arguments ``_check_layout`` checked (the feasibility loop checks
    them once for all its solves)."""
    key = (
        durations.size,
        _row_flags(waypoints),
        start_derivatives.shape[0],
        degree,
        _row_flags(knot_velocities),
    )
    layout = _knot_layout(*key)
    dims = waypoints.shape[1]
    t_ref = float(np.mean(durations))
    scale = t_ref ** (2 * SNAP_ORDER - 1)
    ratio = t_ref / durations
    to_normalized = ratio[:, None] ** -layout.end_orders[None, :]
    fixed_values = np.zeros((layout.fixed.size, dims))
    fixed_values[layout.fixed_by_waypoint] = waypoints[layout.waypoint_of]
    fixed_values[layout.fixed_by_start] = start_derivatives * t_ref**layout.start_orders
    fixed_values[layout.fixed_by_velocity] = knot_velocities[layout.velocity_of] * t_ref
    program = _program_for(key, layout.free.size, dims)
    with program.lock:
        # (Stretched durations give the same ratios up to rounding.)
        if program.ratio is None or np.abs(ratio - program.ratio).max() > 1e-12 * ratio.max():
            program.ratio, program.parts = ratio, _knot_hessian_parts(layout, ratio, to_normalized)
        h_free, h_free_fixed, h_fixed = program.parts
        linear = 2.0 * h_free_fixed @ fixed_values
        constant = np.einsum("fd,fg,gd->d", fixed_values, h_fixed, fixed_values)
        # Drake's quadratic cost is 0.5 x^T H x + b^T x + c: H = 2 R for the cost x^T R x.
        for k, cost in enumerate(program.costs):
            cost.UpdateCoefficients(h_free, linear[:, k], float(constant[k]), True)
        # With no free unknown (one segment from a full start state) the program has no variable
        # and its cost is the constant: Solve still answers (EqConstrainedQP, success), where
        # Drake 1.51's ClarabelSolver crashes the process (segmentation fault), so it is not asked.
        solve = Solve if solver is None or not layout.free.size else solver.Solve
        result = solve(program.prog, None, _SOLVER_OPTIONS)
        solver_name = result.get_solver_id().name()
        if not result.is_success():
            raise RuntimeError(f"min-snap QP failed with {solver_name}: {result.get_solution_result()}")
        free_values = result.get_x_val().reshape(dims, layout.free.size).T
        cost = result.get_optimal_cost() / scale
    unknowns = np.empty((layout.num_unknowns, dims))
    unknowns[layout.fixed] = fixed_values
    unknowns[layout.free] = free_values
    ends = unknowns[layout.segment_entries] * to_normalized[:, :, None]  # (M, 2 per_knot, dims)
    coefficients = np.einsum("jl,mld->mdj", layout.end_to_coefficients, ends)
    return coefficients, cost, solver_name


def independent_rows(a: np.ndarray, tol: float = _DEPENDENT_ROW_TOL) -> np.ndarray:
    """Indices of a maximal set of linearly independent rows of ``a`` (unit-norm rows), in order.

    A row whose distance from the span of the rows kept before it is below ``tol`` is dropped.
    That distance is ``|R_ii|`` of the QR factorization of the kept rows' transpose (Householder:
    backward stable, so an exact dependency shows as ~1e-15 on every BLAS kernel). After a drop
    the factorization is redone without that row: past a near-zero pivot an unpivoted QR's later
    pivots are computed from a reflector of rounding noise, which is what made ``np.linalg.solve``
    on the singular KKT return a different trajectory under each OpenBLAS kernel. Min-snap layouts
    have at most a few dependent rows, so the loop runs once or twice.
    """
    rows = np.arange(a.shape[0])
    while True:
        limit = min(rows.size, a.shape[1])  # more rows than columns: the surplus is dependent
        r = np.linalg.qr(a[rows].T, mode="r")
        pivots = np.abs(np.diagonal(r))[:limit]
        small = np.flatnonzero(pivots < tol)
        if small.size:
            rows = np.delete(rows, small[0])
        elif rows.size > limit:
            rows = rows[:limit]
        else:
            return rows


def solve_min_snap_kkt(
    durations,
    waypoints,
    start_derivatives=None,
    *,
    degree: int = 7,
    continuity: int = SNAP_ORDER,
    knot_velocities=None,
) -> tuple[np.ndarray, float]:
    """The full form of the QP (``min_snap_qp``: the same minimizer as ``solve_min_snap``'s
    knot-derivative program) solved by one numpy KKT solve.

    The four dimensions share ``Q`` and ``A``, so one factorization of ``[[2Q, A^T], [A, 0]]``
    serves all right-hand sides. The independent check of the program (tests), the benchmark,
    and ``plan_min_snap(solver="kkt")``; the default is ``solve_min_snap``. Returns
    ``(coefficients, cost)`` as it does. (numpy's OpenBLAS threads can slow this 10x on a busy
    2-core machine; ``OPENBLAS_NUM_THREADS=1`` avoids that.)

    Rows that depend on the others (``independent_rows``) are left out before the solve, so the
    KKT matrix is never singular and the answer does not depend on the BLAS kernel.

    Raises:
        ValueError: if the constraints contradict each other (e.g. C6 imposed at a knot whose
            velocity is given: a C6 septic spline through the waypoints has no freedom left).
    """
    q, a, d, scale = min_snap_qp(
        durations,
        waypoints,
        start_derivatives,
        degree=degree,
        continuity=continuity,
        knot_velocities=knot_velocities,
    )
    independent = independent_rows(a)
    kept_a, kept_d = a[independent], d[independent]
    n, m = q.shape[0], kept_a.shape[0]
    kkt = np.zeros((n + m, n + m))
    kkt[:n, :n] = 2.0 * q
    kkt[:n, n:] = kept_a.T
    kkt[n:, :n] = kept_a
    rhs = np.zeros((n + m, d.shape[1]))
    rhs[n:] = kept_d
    solution = np.linalg.solve(kkt, rhs)[:n]
    if independent.size < a.shape[0]:
        # A dropped row is implied by the kept ones only if the solution meets it too; else the
        # constraints contradict each other and no trajectory meets them all.
        residual = np.abs(a @ solution - d).max(initial=0.0)
        if residual > _CONSISTENCY_TOL * max(1.0, np.abs(d).max()):
            raise ValueError(
                f"the min-snap constraints contradict each other ({a.shape[0] - independent.size} of "
                f"{a.shape[0]} rows depend on the others, residual {residual:.3g}): with continuity "
                f"C{continuity} and these waypoints and velocities no trajectory meets them all"
            )
    cost = float(np.einsum("id,ij,jd->", solution, q, solution)) / scale
    coefficients = solution.T.reshape(d.shape[1], len(durations), -1).transpose(1, 0, 2)
    return coefficients, cost


def trajectory_from_coefficients(coefficients, durations, start_time: float = 0.0) -> PiecewisePolynomial:
    """A PiecewisePolynomial from normalized-time coefficients (M, dims, n + 1).

    PiecewisePolynomial segments are polynomials in local time ``t - t_i`` (seconds), so
    ``c_j tau^j = (c_j / T_i^j) (t - t_i)^j``.
    """
    coefficients = np.asarray(coefficients, dtype=float)
    durations = np.asarray(durations, dtype=float)
    local = coefficients / durations[:, None, None] ** np.arange(coefficients.shape[2])
    matrices = [np.array([[Polynomial(row)] for row in segment], dtype=object) for segment in local]
    breaks = start_time + np.concatenate([[0.0], np.cumsum(durations)])
    return PiecewisePolynomial(matrices, breaks.tolist())


def _profile_times(lengths: np.ndarray, v_max: float, a_max: float, v_start: float) -> np.ndarray:
    """Times at which a trapezoidal speed profile from ``v_start`` to rest covers cumulative lengths.

    Accelerate (or decelerate) at ``a_max`` from ``v_start`` toward ``v_max``, cruise, decelerate to
    rest at the end of the total length. When the path is too short to stop from ``v_start`` the
    profile stops, overshoots and comes back; segment times then split that time by length.
    """
    total = float(np.sum(lengths))
    if total <= _LENGTH_TOL:
        return np.zeros(lengths.size)
    v0 = min(max(v_start, 0.0), v_max)
    if v0 * v0 / (2 * a_max) >= total:
        overshoot = v0 * v0 / (2 * a_max) - total
        duration = v0 / a_max + 2.0 * math.sqrt(overshoot / a_max)
        return duration * lengths / total
    d_acc = (v_max * v_max - v0 * v0) / (2 * a_max)
    d_dec = v_max * v_max / (2 * a_max)
    v_peak = v_max if d_acc + d_dec <= total else math.sqrt(a_max * total + 0.5 * v0 * v0)
    d_acc = (v_peak * v_peak - v0 * v0) / (2 * a_max)
    d_dec = v_peak * v_peak / (2 * a_max)
    t_acc = (v_peak - v0) / a_max
    t_cruise = (total - d_acc - d_dec) / v_peak

    def time_at(s: float) -> float:
        if s <= d_acc:
            return (math.sqrt(v0 * v0 + 2 * a_max * s) - v0) / a_max
        if s <= total - d_dec:
            return t_acc + (s - d_acc) / v_peak
        remaining = max(total - s, 0.0)
        return t_acc + t_cruise + (v_peak - math.sqrt(2 * a_max * remaining)) / a_max

    reached = np.array([time_at(s) for s in np.cumsum(lengths)])
    return np.diff(np.concatenate([[0.0], reached]))


def _first_direction(waypoints: np.ndarray) -> np.ndarray | None:
    """Unit direction of the first segment with a length, or None for a path that stays put."""
    for step in np.diff(waypoints[:, :3], axis=0):
        norm = np.linalg.norm(step)
        if norm > _LENGTH_TOL:
            return step / norm
    return None


def trapezoidal_segment_times(
    waypoints, limits: KinematicLimits, start_speed: float = 0.0, start_yaw_rate: float = 0.0
) -> np.ndarray:
    """Segment durations from trapezoidal profiles along the path (paper ref. [18]).

    Position: one profile over the whole path length, from ``start_speed`` along the path to rest,
    with the timing fractions of ``max_speed`` / ``max_acceleration`` (see ``KinematicLimits``);
    each segment lasts the time the profile takes over its length. Yaw: the same over the
    accumulated yaw angle with the yaw limits. Each segment takes the larger of the two, and at
    least ``min_segment_time``.

    Args:
        waypoints: (M + 1, 4) rows x, y, z, yaw, the start first (all finite).
        start_speed: current speed along the path, m/s (negative values count as 0).
        start_yaw_rate: current yaw rate, rad/s.
    """
    steps = np.diff(np.asarray(waypoints, dtype=float), axis=0)
    position_times = _profile_times(
        np.linalg.norm(steps[:, :3], axis=1),
        limits.timing_speed_fraction * limits.max_speed,
        limits.timing_acceleration_fraction * limits.max_acceleration,
        start_speed,
    )
    yaw_times = _profile_times(
        np.abs(steps[:, 3]),
        limits.max_yaw_rate,
        limits.max_yaw_acceleration,
        start_yaw_rate * float(np.sign(steps[0, 3])),
    )
    return np.maximum(np.maximum(position_times, yaw_times), limits.min_segment_time)


@functools.cache
def _basis(degree: int, samples: int) -> np.ndarray:
    """(n + 1, 4 samples): tau^j and its first three tau-derivatives on a grid of [0, 1], side by
    side (transposed, to multiply coefficient rows; one matrix product samples all four)."""
    tau = np.linspace(0.0, 1.0, samples)
    j = np.arange(degree + 1)
    blocks = [_falling_factorial(j, k) * tau[:, None] ** np.maximum(j - k, 0) for k in range(4)]
    return _read_only(np.ascontiguousarray(np.concatenate(blocks).T))


def _peaks(values: np.ndarray) -> np.ndarray:
    """Maxima of smooth per-segment samples (C, M, K), one per leading index: the largest sample,
    refined by a parabola through the samples around each segment's largest interior one, so a
    peak between grid points is not missed."""
    kinds, segments, samples = values.shape
    flat = values.reshape(kinds * segments, samples)
    best = np.argmax(flat, axis=1)
    k = np.clip(best, 1, samples - 2)
    rows = np.arange(flat.shape[0])
    y0, y1, y2 = flat[rows, k - 1], flat[rows, k], flat[rows, k + 1]
    curvature = 0.5 * (y0 + y2) - y1
    slope = 0.5 * (y2 - y0)
    # y1 is the largest of the three at an interior maximum, so the vertex lies within +-1 sample.
    interior = (best == k) & (curvature < 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        vertex = np.where(interior, y1 - slope * slope / (4.0 * curvature), -np.inf)
    return np.maximum(flat.max(axis=1), vertex).reshape(kinds, segments).max(axis=1)


@dataclass(frozen=True)
class _Check:
    reason: str
    max_speed: float
    max_accel: float
    min_altitude: float
    min_distance: float
    altitude_floor: float
    distance_floor: float
    max_yaw_rate: float
    yaw_rate_ceiling: float
    max_jerk: float = 0.0


def _limit_reasons(
    max_speed: float,
    max_accel: float,
    min_z: float,
    altitude_floor: float,
    min_distance,
    distance_floor,
    max_yaw_rate: float,
    yaw_rate_ceiling: float,
    limits,
    max_jerk: float = 0.0,
) -> str:
    reasons = []
    if max_speed > limits.max_speed * (1 + _LIMIT_TOL):
        reasons.append(f"speed {max_speed:.3f} > {limits.max_speed} m/s")
    if max_accel > limits.max_acceleration * (1 + _LIMIT_TOL):
        reasons.append(f"acceleration {max_accel:.3f} > {limits.max_acceleration} m/s^2")
    if max_jerk > limits.max_jerk * (1 + _LIMIT_TOL):
        reasons.append(f"jerk {max_jerk:.3f} > {limits.max_jerk} m/s^3")
    if max_yaw_rate > yaw_rate_ceiling * (1 + _LIMIT_TOL):
        reasons.append(f"yaw rate {max_yaw_rate:.3f} > {yaw_rate_ceiling:.3f} rad/s")
    if min_z < altitude_floor - _LIMIT_TOL:
        reasons.append(f"altitude {min_z:.3f} < {altitude_floor:.3f} m")
    if min_distance < distance_floor - _LIMIT_TOL:
        reasons.append(f"subject distance {min_distance:.3f} < {distance_floor:.3f} m")
    return "; ".join(reasons) or "ok"


def _rescaled_check(check: _Check, limits: KinematicLimits, time_scale: float) -> _Check:
    """``check`` of a trajectory after every segment was stretched by ``time_scale``, the path
    itself unchanged (the stretch from rest): the same samples, slower."""
    max_speed, max_accel = check.max_speed / time_scale, check.max_accel / time_scale**2
    max_yaw_rate, max_jerk = check.max_yaw_rate / time_scale, check.max_jerk / time_scale**3
    reason = _limit_reasons(
        max_speed,
        max_accel,
        check.min_altitude,
        check.altitude_floor,
        check.min_distance,
        check.distance_floor,
        max_yaw_rate,
        check.yaw_rate_ceiling,
        limits,
        max_jerk,
    )
    return replace(
        check,
        reason=reason,
        max_speed=max_speed,
        max_accel=max_accel,
        max_yaw_rate=max_yaw_rate,
        max_jerk=max_jerk,
    )


def _check_limits(
    coefficients: np.ndarray,
    durations: np.ndarray,
    limits: KinematicLimits,
    keep_out_center,
    keep_out_radius: float,
    samples_per_segment: int,
) -> _Check:
    """Samples every segment on a tau grid (both ends included) and checks the limits."""
    k = samples_per_segment
    # (M, 4, n + 1) @ (n + 1, 4K) -> (M, 4, 4K): positions, tau-velocities, -accelerations, -jerks.
    samples = coefficients @ _basis(coefficients.shape[2] - 1, k)
    position = samples[:, :3, :k]
    xyz_derivatives = samples[:, :3, k:]
    # Norms in tau units, then per second: d/dt = d/dtau / T.
    norms = np.sqrt(np.einsum("mdk,mdk->mk", xyz_derivatives, xyz_derivatives))
    per_second = 1.0 / durations[:, None]
    keep_out = keep_out_center is not None and keep_out_radius > 0.0
    # Peaks of speed, acceleration norm, jerk norm, -z, +-yaw rate and -distance to the keep-out.
    kinds = np.empty((7 if keep_out else 6, *position[:, 0].shape))
    np.multiply(norms[:, :k], per_second, out=kinds[0])
    np.multiply(norms[:, k : 2 * k], per_second**2, out=kinds[1])
    np.multiply(norms[:, 2 * k :], per_second**3, out=kinds[5])
    np.negative(position[:, 2], out=kinds[2])
    np.multiply(samples[:, 3, k : 2 * k], per_second, out=kinds[3])
    np.negative(kinds[3], out=kinds[4])
    start = coefficients[0, :3, 0]
    if keep_out:
        offset = position - np.asarray(keep_out_center, dtype=float)[None, :, None]
        np.negative(np.sqrt(np.einsum("mdk,mdk->mk", offset, offset)), out=kinds[6])
    peaks = _peaks(kinds)
    max_speed, max_accel, min_z = float(peaks[0]), float(peaks[1]), -float(peaks[2])
    max_yaw_rate, max_jerk = max(float(peaks[3]), float(peaks[4])), float(peaks[5])
    # A start already beyond a limit (low, close, turning fast) cannot be refused for it: the
    # plan may not make it worse.
    altitude_floor = min(limits.min_altitude, float(start[2]))
    yaw_rate_ceiling = max(limits.max_yaw_rate, abs(float(samples[0, 3, k] * per_second[0, 0])))
    jerk_ceiling = max(limits.max_jerk, float(kinds[5, 0, 0]))
    min_distance, distance_floor = float("inf"), 0.0
    if keep_out:
        min_distance = -float(peaks[6])
        distance_floor = min(keep_out_radius, float(np.linalg.norm(start - keep_out_center)))
    reason = _limit_reasons(
        max_speed,
        max_accel,
        min_z,
        altitude_floor,
        min_distance,
        distance_floor,
        max_yaw_rate,
        yaw_rate_ceiling,
        limits,
        max_jerk if max_jerk > jerk_ceiling * (1 + _LIMIT_TOL) else 0.0,
    )
    return _Check(
        reason,
        max_speed,
        max_accel,
        min_z,
        min_distance,
        altitude_floor,
        distance_floor,
        max_yaw_rate,
        yaw_rate_ceiling,
        max_jerk,
    )


def _initial_timing(waypoints: np.ndarray, start_derivatives, limits: KinematicLimits):
    """Waypoints (maybe with a braking knot) and their segment times from the trapezoids.

    A start velocity with a component ``v_off`` off the first segment's direction (sideways, or
    backward) is first braked: a segment of ``|v_off| / a`` (``a`` the timing acceleration) ends at
    a knot without a waypoint, where the optimizer chooses the position; the following segments are
    timed from the estimated stopping point ``p0 + v_off t / 2``. Without it a min-snap trajectory
    must reverse inside a long first segment and overshoots the speed limit whatever its time.
    """
    velocity = np.zeros(NUM_DIMS)
    if start_derivatives is not None and len(start_derivatives):
        velocity = start_derivatives[0]
    v = velocity[:3]
    direction = _first_direction(waypoints)
    v_along = float(v @ direction) if direction is not None else 0.0
    v_off = v - max(v_along, 0.0) * direction if direction is not None else v
    off = float(np.linalg.norm(v_off))
    yaw_rate = float(velocity[3])
    if off <= limits.brake_knot_speed:
        return waypoints, trapezoidal_segment_times(waypoints, limits, max(v_along, 0.0), yaw_rate)
    brake_time = max(
        off / (limits.timing_acceleration_fraction * limits.max_acceleration), limits.min_segment_time
    )
    stop = waypoints[0].copy()
    stop[:3] += 0.5 * brake_time * v_off
    rest = trapezoidal_segment_times(np.vstack([stop, waypoints[1:]]), limits, max(v_along, 0.0), yaw_rate)
    knot = np.full((1, NUM_DIMS), np.nan)
    return np.vstack([waypoints[:1], knot, waypoints[1:]]), np.concatenate([[brake_time], rest])


def plan_min_snap(
    waypoints,
    start_derivatives=None,
    start_time: float = 0.0,
    limits: KinematicLimits | None = None,
    *,
    segment_times=None,
    degree: int = 7,
    continuity: int = SNAP_ORDER,
    keep_out_center=None,
    keep_out_radius: float = 0.0,
    max_iterations: int = 5,
    time_scale: float = 1.2,
    samples_per_segment: int = 64,
    solver: str = "program",
    goal_velocity=None,
) -> MinSnapResult:
    """Min-snap trajectory through ``waypoints`` with the paper's feasibility loop.

    Args:
        waypoints: (M + 1, 4) rows x, y, z, yaw; the first is the current state. Later rows below
            ``limits.min_altitude`` are raised to it.
        start_derivatives: (r, 4), r <= 3: current velocity, acceleration, jerk (x, y, z, yaw
            rates). Omitted ones are free; the end is always at rest.
        start_time: absolute time of the first waypoint, s.
        limits: ``KinematicLimits()`` when None.
        segment_times: (M,) initial durations. When None they come from
            ``trapezoidal_segment_times``, after a braking knot without a waypoint is inserted for
            a start velocity off the path (see ``_initial_timing``).
        degree, continuity: see ``min_snap_qp``.
        keep_out_center, keep_out_radius: a ball (e.g. around the subject) the samples must stay
            out of; ignored when the radius is 0.
        max_iterations: QP solves at most (the paper: 5), each after scaling times by ``time_scale``.
        samples_per_segment: samples per segment for the limit check.
        solver: "program" (the documented path: ``solve_min_snap``, one MathematicalProgram
            solved by ``Solve``), "clarabel" (the same program given to ClarabelSolver) or "kkt"
            (the numpy fast path ``solve_min_snap_kkt``); same QP, same answer.
        goal_velocity: (4,) x, y, z, yaw rate at the last waypoint: a moving goal (tracking). The
            trajectory passes the last waypoint with this velocity (its acceleration and jerk
            free), then brakes to rest along it: one more segment to ``goal + v t / 2``, the
            braking distance at ``t = |v| / a`` (``a`` the timing acceleration; the segment is
            timed with the others, so it lasts about t, longer after stretches). It still ends at rest,
            a plan nobody replaces stops by itself, and every limit is checked over the braking
            too. None or zero: arrive at rest. With ``segment_times`` (which then time the segments
            up to the goal: an intercept, the goal reached at a chosen time) the braking segment's
            time is appended to them.
    """
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    limits = limits if limits is not None else KinematicLimits()
    waypoints = np.array(waypoints, dtype=float)
    if waypoints.ndim != 2 or waypoints.shape[1] != NUM_DIMS or waypoints.shape[0] < 2:
        raise ValueError(f"waypoints must be (M + 1, 4) with M >= 1, got {waypoints.shape}")
    if start_derivatives is not None:
        start_derivatives = np.asarray(start_derivatives, dtype=float).reshape(-1, NUM_DIMS)
    moving_goal = goal_velocity is not None and bool(np.any(goal_velocity))
    if moving_goal:
        goal_velocity = np.asarray(goal_velocity, dtype=float).reshape(NUM_DIMS)
        if not np.all(np.isfinite(goal_velocity)):
            raise ValueError(f"a goal velocity must be finite, got {goal_velocity}")
        braking = max(
            float(np.linalg.norm(goal_velocity[:3]))
            / (limits.timing_acceleration_fraction * limits.max_acceleration),
            limits.min_segment_time,
        )
        waypoints = np.vstack([waypoints, waypoints[-1] + 0.5 * braking * goal_velocity])
        if segment_times is not None:  # the given times reach the goal; the braking is timed here
            segment_times = np.append(np.asarray(segment_times, dtype=float), braking)
    # A millimetre above the floor: the solver's ~1e-6 m errors must not dip a waypoint below it.
    waypoints[1:, 2] = np.maximum(waypoints[1:, 2], limits.min_altitude + _ALTITUDE_MARGIN)
    if segment_times is None:
        if not np.all(np.isfinite(waypoints)):
            raise ValueError("knots without a waypoint (NaN rows) need explicit segment_times")
        waypoints, segment_times = _initial_timing(waypoints, start_derivatives, limits)
    durations = np.asarray(segment_times, dtype=float).copy()
    knot_velocities = None
    if moving_goal:  # the goal is the knot before the stop (after any braking knot at the start)
        knot_velocities = np.full(waypoints.shape, np.nan)
        knot_velocities[-2] = goal_velocity
    # Stretching every segment by the same factor leaves the normalized-time QP's Q and A as they
    # are (they depend on the durations' ratios) and its right-hand side too unless the start
    # moves (its rows carry v t_ref, a t_ref^2, j t_ref^3): from rest the first solution is the
    # solution of every stretch, in normalized time; only its cost scales, by t_ref^-7.
    # (A goal velocity's rows carry v t_ref too.)
    stretch_keeps_solution = not moving_goal and (start_derivatives is None or not np.any(start_derivatives))
    durations, waypoints, start_derivatives, knot_velocities = _check_layout(
        durations, waypoints, start_derivatives, degree, continuity, knot_velocities
    )
    if solver != "kkt":
        _check_knot_form(degree, continuity, knot_velocities)
    cost, check = float("nan"), None
    for iteration in range(1, max_iterations + 1):
        if iteration > 1 and stretch_keeps_solution:
            cost /= time_scale ** (2 * SNAP_ORDER - 1)
        elif solver != "kkt":
            coefficients, cost, solver_name = _solve_knot_form(
                durations,
                waypoints,
                start_derivatives,
                knot_velocities,
                degree,
                ClarabelSolver() if solver == "clarabel" else None,
            )
        else:
            coefficients, cost = solve_min_snap_kkt(
                durations,
                waypoints,
                start_derivatives,
                degree=degree,
                continuity=continuity,
                knot_velocities=knot_velocities,
            )
            solver_name = KKT_SOLVER_NAME
        if iteration > 1 and stretch_keeps_solution:
            # The same path in normalized time, every segment slower by time_scale: speeds scale
            # by 1 / time_scale, accelerations by its square, positions not at all (exactly).
            check = _rescaled_check(check, limits, time_scale)
        else:
            check = _check_limits(
                coefficients, durations, limits, keep_out_center, keep_out_radius, samples_per_segment
            )
        if check.reason == "ok" or iteration == max_iterations:
            break
        durations = durations * time_scale
    return MinSnapResult(
        # Read-only: the trajectory, built from them on first read, cannot drift from them.
        coefficients=_read_only(coefficients),
        start_time=start_time,
        feasible=check.reason == "ok",
        iterations=iteration,
        reason=check.reason,
        solver_name=solver_name,
        max_speed=check.max_speed,
        max_accel=check.max_accel,
        cost=cost,
        segment_times=_read_only(durations),
        min_altitude=check.min_altitude,
        min_keep_out_distance=check.min_distance,
        max_yaw_rate=check.max_yaw_rate,
    )
