"""TrajectoryPlanner: viewpoint requests to a min-snap camera trajectory (paper Sec. IV-C).

A new request is planned from the **commanded** state (the planner's own trajectory and its first
three derivatives at the current time, exactly what the controller is being fed), through slerp
waypoints around the subject (Eq. 10, ``waypoints.py``) with a min-snap trajectory (Eq. 11-15,
``min_snap.py``). If the plan is infeasible after the paper's 5 iterations the old trajectory is
kept ("we do not move the camera") and ``plan_status`` says why.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem
from pydrake.trajectories import PiecewisePolynomial

from ttl_drake.control.tracking_controller import STATE_SIZE, TRAJECTORY_ROWS
from ttl_drake.planning.commands import engagement_of
from ttl_drake.planning.follower import follow_moving_point
from ttl_drake.planning.messages import NO_REQUEST, PlanStatus, ViewpointRequest
from ttl_drake.planning.min_snap import BOUNDARY_ORDER, KinematicLimits, MinSnapResult, plan_min_snap
from ttl_drake.planning.waypoints import slerp_waypoints, waypoint_count

# Initial hover trajectory length; after its end the setpoint holds the end point anyway.
_HOVER_DURATION = 1.0


@dataclass(frozen=True)
class FollowerTiming:
    """Tracking plans shaped by a saturated PD follower (``PlannerConfig.follower``).

    A moving-goal request that says when its viewpoint is where (``position_time``) is planned
    through the path a follower would fly over the next ``horizon`` seconds from the commanded
    state: acceleration ``w^2 (point - p) + 2 zeta w (velocity - v)`` towards the viewpoint
    extrapolated at its velocity, within a fraction of a_max and ``speed_fraction`` of vmax
    (margins for the min-snap polynomial through its samples). The follower's position every
    ``knot_spacing`` seconds is a waypoint at that time, its final velocity the goal velocity.
    Why: it accelerates at once towards a viewpoint that runs away, where the limits' trapezoid
    timing to a far goal starts slowly on every replan and a steady orbit is never caught up
    (Table II's Indian dance 13, a 1 m/s orbit: 3.16 m -> 0.70 m in the full loop).

    ``acceleration_fractions`` are tried in order, one min-snap solve each, the first feasible
    plan flown: the polynomial overshoots the follower's acceleration by up to about 2x (most
    when the follower's acceleration jumps, as from a hover), so one fixed margin is either too
    timid for a viewpoint that swings (0.5 alone: the slow dance 0.35 m, 0.26 with the ladder)
    or infeasible where it jumps. Attributes are in the units their names say.
    """

    horizon: float = 2.0
    knot_spacing: float = 0.5
    natural_frequency: float = 2.0  # rad/s
    damping: float = 1.0
    speed_fraction: float = 0.8
    acceleration_fractions: tuple[float, ...] = (0.8, 0.65, 0.5)
    step: float = 0.02  # s: the follower's integration step


@dataclass(frozen=True)
class PlannerConfig:
    """Parameters of the through-the-lens trajectory planner.

    Attributes:
        limits: speed / acceleration / altitude limits (paper: 1.5 m/s, 2.5 m/s^2, 1 m).
        min_distance: closest the camera may come to the subject, m (waypoints and trajectory).
        distance_margin: waypoints are pushed out to ``min_distance * (1 + margin)`` so the
            polynomial between two of them (slightly inside their arc) still clears
            ``min_distance``.
        max_step_deg: largest angle around the subject between consecutive waypoints, deg.
        max_segment_length: longest path between consecutive waypoints, m. Short segments keep
            a min-snap trajectory that starts with a velocity from swinging wide (its excursion
            grows with the segment duration).
        degree: polynomial degree.
        continuity: highest derivative continuous at interior waypoints.
        max_iterations: QP solves at most (paper: 5).
        time_scale: factor on all segment times per infeasible iteration (paper: 1.2).
        solver: "program" (the default: the MathematicalProgram through Solve, which picks
            EqConstrainedQP, a Cholesky solve), "clarabel" (the same program given to
            ClarabelSolver: as fast) or "kkt" (the numpy KKT of the full form; the tests check all
            three agree).
        intercept_horizons: for a moving goal, the times [s] to reach it in, tried shortest
            first (each with its ``max_iterations`` stretches); the first feasible one is flown,
            and if none is, the limits' own timing. Empty: always the limits' timing. Why: a
            tracking plan is replaced a frame later, so only its first fraction of a second is
            ever flown; timed by the trapezoids to a goal metres away, that fraction is the slow
            start of a long bell-shaped profile, and the drone never speeds up. Off by default:
            on Table II, (0.5, 1, 2) s tracked the walk and the slow dance better (0.09 -> 0.08,
            0.34 -> 0.31 m) but the dance worse (1.26 -> 1.44 m: its viewpoint reverses, and a
            plan passing the request at speed carries the drone past).
        follower: for a moving goal with a ``position_time``, the plan first tried is shaped by
            this follower (``FollowerTiming``); if infeasible, the intercept horizons, then the
            limits' timing. None: off.
    """

    limits: KinematicLimits = field(default_factory=KinematicLimits)
    min_distance: float = 2.0
    distance_margin: float = 0.03
    max_step_deg: float = 30.0
    max_segment_length: float = 2.0
    degree: int = 7
    continuity: int = 4
    max_iterations: int = 5
    time_scale: float = 1.2
    solver: str = "program"
    intercept_horizons: tuple[float, ...] = ()
    follower: FollowerTiming | None = None


def capped_viewpoint_velocity(request: ViewpointRequest, limits: KinematicLimits) -> np.ndarray:
    """The request's viewpoint velocity, at most ``timing_speed_fraction`` of vmax: a viewpoint
    faster than the drone may fly can only be followed that fast."""
    velocity = np.asarray(request.camera_velocity_W, dtype=float)
    cap = limits.timing_speed_fraction * limits.max_speed
    speed = float(np.linalg.norm(velocity))
    return velocity * (cap / speed) if speed > cap else velocity


def follower_waypoints(
    commanded: np.ndarray,
    t: float,
    request: ViewpointRequest,
    limits: KinematicLimits,
    timing: FollowerTiming,
    acceleration_fraction: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Positions (K + 1, 3) every ``knot_spacing`` s from the commanded one, and the final
    velocity (3,), of the ``FollowerTiming`` follower chasing the request's moving viewpoint.

    The viewpoint's velocity is capped as the goal velocity is (``timing_speed_fraction`` of
    vmax): a heading estimate that jumps (a left/right flip accepted after three frames) gives
    the viewpoint a finite-difference velocity of several m/s for a second or two, and chasing a
    point extrapolated at 7 m/s made every follower plan infeasible (CMU salsa 17: 15 requests
    without a plan in 40 s)."""
    p, v = commanded[0, :3], commanded[1, :3]
    velocity = capped_viewpoint_velocity(request, limits)
    point = np.asarray(request.camera_position_W, dtype=float) + velocity * (t - request.position_time)
    w, zeta, spacing = timing.natural_frequency, timing.damping, timing.knot_spacing
    knots = [p]
    for k in range(max(int(round(timing.horizon / spacing)), 1)):
        p, v = follow_moving_point(
            p,
            v,
            point + velocity * (k * spacing),
            velocity,
            spacing,
            w**2,
            2.0 * zeta * w,
            acceleration_fraction * limits.max_acceleration,
            timing.speed_fraction * limits.max_speed,
            timing.step,
        )
        knots.append(p)
    return np.array(knots), v


def hover_trajectory(position, yaw: float, start_time: float) -> PiecewisePolynomial:
    """A constant ``[x, y, z, yaw]`` trajectory starting at ``start_time``."""
    value = np.append(np.asarray(position, dtype=float).reshape(3), yaw).reshape(TRAJECTORY_ROWS, 1)
    return PiecewisePolynomial.ZeroOrderHold(
        [start_time, start_time + _HOVER_DURATION], np.hstack([value, value])
    )


def commanded_state(trajectory: PiecewisePolynomial, t: float) -> np.ndarray:
    """(4, 4): rows value, 1st, 2nd, 3rd derivative; columns x, y, z, yaw.

    Matches ``setpoint_from_trajectory``: outside the time range the nearest end is held at rest.
    """
    start, end = trajectory.start_time(), trajectory.end_time()
    out = np.zeros((BOUNDARY_ORDER + 1, TRAJECTORY_ROWS))
    if start <= t <= end:
        out[0] = trajectory.value(t).ravel()
        for order in range(1, BOUNDARY_ORDER + 1):
            out[order] = trajectory.EvalDerivative(t, order).ravel()
    else:
        out[0] = trajectory.value(min(max(t, start), end)).ravel()
    return out


def nearest_yaw(yaw: float, reference: float) -> float:
    """``yaw + 2 pi k`` closest to ``reference`` (turn the short way, never a 350 deg spin)."""
    return reference + math.remainder(yaw - reference, 2.0 * math.pi)


def _bearing(frm: np.ndarray, to: np.ndarray) -> float:
    return math.atan2(float(to[1] - frm[1]), float(to[0] - frm[0]))


def follower_yaws(knots: np.ndarray, yaw_now: float, yaw_des: float, p_des, p_subject) -> np.ndarray:
    """Yaw at the follower's knots: the request's yaw relative to the bearing to the subject
    (``yaw_des`` at ``p_des``), kept at every knot's own bearing, plus the commanded yaw's
    difference from it at the start, taken out linearly over the knots. The knots trail or lead
    the request, often by a large angle around the subject; the yaw the request has at its own
    position, interpolated to them, turned the drone faster than ``max_yaw_rate`` (most follower
    plans refused in a salsa's spins) and pointed the nose off the subject on the way."""
    offset = yaw_des - _bearing(p_des, p_subject)
    yaws = [yaw_now]
    correction = yaw_now - nearest_yaw(_bearing(knots[0], p_subject) + offset, yaw_now)
    for k in range(1, len(knots)):
        aim = _bearing(knots[k], p_subject) + offset + correction * (1.0 - k / (len(knots) - 1))
        yaws.append(nearest_yaw(aim, yaws[-1]))
    return np.array(yaws)


def plan_viewpoint(
    commanded: np.ndarray, t: float, request: ViewpointRequest, config: PlannerConfig
) -> MinSnapResult:
    """Slerp waypoints (Eq. 10) and a min-snap trajectory (Eq. 11-15) from ``commanded`` at ``t``.

    Yaw goes linearly in the waypoints' arc fraction from the commanded yaw to the request's yaw
    unwrapped to be nearest it (a follower-shaped plan: ``follower_yaws``). A request with a
    velocity (a moving goal) is passed at that velocity, capped at the timing speed
    (``timing_speed_fraction`` of ``max_speed``: a viewpoint faster than the drone may fly can
    only be followed that fast), then braked to rest; with ``config.intercept_horizons`` it is
    reached in the shortest of them that is feasible.
    """
    p_now, yaw_now = commanded[0, :3], float(commanded[0, 3])
    p_des = np.asarray(request.camera_position_W, dtype=float)
    p_subject = np.asarray(request.subject_position_W, dtype=float)
    yaw_des = nearest_yaw(float(request.camera_yaw), yaw_now)
    velocity = capped_viewpoint_velocity(request, config.limits)
    speed = float(np.linalg.norm(velocity))
    options = dict(
        goal_velocity=np.append(velocity, 0.0) if speed > 0.0 else None,
        degree=config.degree,
        continuity=config.continuity,
        keep_out_center=p_subject,
        keep_out_radius=config.min_distance,
        max_iterations=config.max_iterations,
        time_scale=config.time_scale,
        solver=config.solver,
    )
    if speed > 0.0 and config.follower is not None and np.isfinite(request.position_time):
        for fraction in config.follower.acceleration_fractions:
            knots, end_velocity = follower_waypoints(
                commanded, t, request, config.limits, config.follower, fraction
            )
            yaws = follower_yaws(knots, yaw_now, yaw_des, p_des, p_subject)
            follower_rows = np.column_stack([knots, yaws])
            moving = bool(np.linalg.norm(end_velocity) > 0.0)
            # The goal keeps turning at the knots' last yaw rate, as it keeps moving: brought to
            # rest at the goal, a steady turn overshot max_yaw_rate between the knots.
            yaw_rate = (yaws[-1] - yaws[-2]) / config.follower.knot_spacing
            result = plan_min_snap(
                follower_rows,
                commanded[1:],
                t,
                config.limits,
                segment_times=np.full(len(knots) - 1, config.follower.knot_spacing),
                # One solve: stretched, the knots would no longer be the follower's path in time.
                **{
                    **options,
                    "goal_velocity": np.append(end_velocity, yaw_rate) if moving else None,
                    "max_iterations": 1,
                },
            )
            if result.feasible:
                return result
    # The slerp waypoints (Eq. 10), after the follower: a flown follower plan does not use them.
    n = waypoint_count(p_now, p_des, p_subject, math.radians(config.max_step_deg), config.max_segment_length)
    positions = slerp_waypoints(
        p_now,
        p_des,
        p_subject,
        n,
        min_distance=config.min_distance * (1.0 + config.distance_margin),
        min_altitude=config.limits.min_altitude,
    )
    fraction = np.arange(1, len(positions) + 1) / len(positions)
    waypoints = np.vstack(
        [np.append(p_now, yaw_now), np.column_stack([positions, yaw_now + (yaw_des - yaw_now) * fraction])]
    )
    if speed > 0.0 and config.intercept_horizons:
        lengths = np.linalg.norm(np.diff(waypoints[:, :3], axis=0), axis=1)
        share = lengths / lengths.sum() if lengths.sum() > 1e-9 else np.full(len(lengths), 1.0 / len(lengths))
        for horizon in sorted(config.intercept_horizons):
            times = np.maximum(horizon * share, config.limits.min_segment_time)
            result = plan_min_snap(waypoints, commanded[1:], t, config.limits, segment_times=times, **options)
            if result.feasible:
                return result
    return plan_min_snap(waypoints, commanded[1:], t, config.limits, **options)


def _prefix(trajectory: PiecewisePolynomial, t: float, t_switch: float) -> PiecewisePolynomial:
    """The segments of ``trajectory`` from the one containing ``t`` up to ``t_switch`` (the end
    point held past the trajectory's end)."""
    end = trajectory.end_time()
    if t >= end:
        value = trajectory.value(end)
        return PiecewisePolynomial.ZeroOrderHold([t, t_switch], np.hstack([value, value]))
    first = trajectory.get_segment_index(t)
    # Segment polynomials are in t - start_time(i): keep the first segment's own start.
    matrices, breaks = [], [trajectory.start_time(first)]
    i = first
    while i < trajectory.get_number_of_segments() and trajectory.start_time(i) < t_switch:
        matrices.append(trajectory.getPolynomialMatrix(i))
        breaks.append(min(trajectory.end_time(i), t_switch))
        i += 1
    prefix = PiecewisePolynomial(matrices, breaks)
    if t_switch > end:
        value = trajectory.value(end)
        prefix.ConcatenateInTime(
            PiecewisePolynomial.ZeroOrderHold([end, t_switch], np.hstack([value, value]))
        )
    return prefix


def replan(
    trajectory: PiecewisePolynomial,
    t: float,
    request: ViewpointRequest,
    config: PlannerConfig,
    latency: float = 0.0,
    active_request_id: int = NO_REQUEST,
) -> tuple[PiecewisePolynomial, PlanStatus]:
    """The planner's update for a new request: the trajectory to command next, and the status.

    With ``latency`` > 0 the plan starts at ``t + latency`` from the state the old trajectory
    commands then, and the old trajectory is kept until then (the result computed from inputs at
    t is in effect from t + latency). An infeasible or invalid request returns ``trajectory``
    unchanged and a status that keeps ``active_request_id`` (the request it flies to).
    """
    values = np.concatenate(
        [
            request.camera_position_W,
            [request.camera_yaw],
            request.subject_position_W,
            request.camera_velocity_W,
        ]
    )
    if not np.all(np.isfinite(values)):
        reason = "invalid request (non-finite camera position, yaw, subject position or velocity)"
        return trajectory, _rejected(active_request_id, request, reason)
    t_start = t + latency
    commanded = commanded_state(trajectory, t_start)
    result = plan_viewpoint(commanded, t_start, request, config)
    if not result.feasible:
        return trajectory, _rejected(active_request_id, request, result.reason, result)
    new = result.trajectory
    if latency > 0.0:
        spliced = _prefix(trajectory, t, t_start)
        spliced.ConcatenateInTime(new)
        new = spliced
    status = PlanStatus(
        active_request_id=request.request_id,
        last_request_id=request.request_id,
        feasible=True,
        iterations=result.iterations,
        reason="ok",
        solver_name=result.solver_name,
        start_time=t_start,
    )
    return new, status


def _rejected(
    active_request_id: int, request, reason: str, result: MinSnapResult | None = None
) -> PlanStatus:
    return PlanStatus(
        active_request_id=active_request_id,
        last_request_id=request.request_id,
        feasible=False,
        iterations=0 if result is None else result.iterations,
        reason=reason,
        solver_name="" if result is None else result.solver_name,
    )


class TrajectoryPlanner(LeafSystem):
    """Plans the camera trajectory to each new viewpoint request (paper Sec. IV-C).

    Every ``period`` s the request is read; a ``request_id`` not seen before is planned from the
    currently commanded setpoint (no jump in position, velocity, acceleration or jerk) via
    ``replan``; an infeasible plan keeps the old trajectory. The trajectory starts as a hover at
    the vehicle's initial position and yaw (initialization event). Both outputs are state outputs
    (no direct feedthrough).

    Engagement (a real vehicle is ours to fly only from its engagement, after any takeoff): while
    ``engagement`` says not engaged, the trajectory is a hover at the vehicle's *measured* state,
    renewed every update, and requests are not planned (their status says so); at each new
    engagement the plan starts again from the measured state. Never from a state seeded before a
    takeoff: that once flew a real copter from 2.7 m down to the floor.

    .. pydrake_system::

        name: TrajectoryPlanner
        input_ports:
        - viewpoint_request
        - vehicle_state
        - engagement (optional)
        output_ports:
        - trajectory
        - plan_status

    ``trajectory`` is a PiecewisePolynomial with rows x, y, z, yaw over absolute time (held at its
    end point afterwards, see ``setpoint_from_trajectory``); ``plan_status`` a ``PlanStatus``.
    """

    def __init__(
        self,
        period: float = 0.05,
        config: PlannerConfig | None = None,
        latency: float = 0.0,
        offset: float = 0.0,
    ):
        """
        Args:
            period: how often requests are checked, s.
            config: planner parameters; ``PlannerConfig()`` when None.
            latency: modelled planning time, s: a plan computed at t takes effect at t + latency.
            offset: time of the first update, s (stages of a pipeline sample after their input arrives).
        Raises:
            ValueError: if ``period`` is not positive or ``latency`` is negative.
        """
        super().__init__()
        if not period > 0.0:
            raise ValueError(f"period must be positive, got {period}")
        if not latency >= 0.0:
            raise ValueError(f"latency must be non-negative, got {latency}")
        self._config = config if config is not None else PlannerConfig()
        self._period = float(period)
        self._latency = float(latency)

        self._request_port = self.DeclareAbstractInputPort(
            "viewpoint_request", AbstractValue.Make(ViewpointRequest())
        )
        self._vehicle_state_port = self.DeclareVectorInputPort("vehicle_state", STATE_SIZE)
        self._engagement_port = self.DeclareVectorInputPort("engagement", 2)
        # The engaged_since the trajectory was last seeded for (NaN: none yet).
        self._seeded_for = self.DeclareDiscreteState(np.array([np.nan]))
        self._trajectory_index = self.DeclareAbstractState(
            AbstractValue.Make(hover_trajectory(np.zeros(3), 0.0, 0.0))
        )
        self._status_index = self.DeclareAbstractState(AbstractValue.Make(PlanStatus()))
        self.DeclareInitializationUnrestrictedUpdateEvent(self._initialize)
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._period, offset, self._update)
        self._trajectory_port = self.DeclareStateOutputPort("trajectory", self._trajectory_index)
        self._status_port = self.DeclareStateOutputPort("plan_status", self._status_index)

    @property
    def config(self) -> PlannerConfig:
        return self._config

    @property
    def period(self) -> float:
        return self._period

    def get_viewpoint_request_input_port(self):
        return self._request_port

    def get_vehicle_state_input_port(self):
        return self._vehicle_state_port

    def get_trajectory_output_port(self):
        return self._trajectory_port

    def get_plan_status_output_port(self):
        return self._status_port

    def _initialize(self, context, state):
        x = self._vehicle_state_port.Eval(context)
        hover = hover_trajectory(x[0:3], float(x[5]), context.get_time())
        state.get_mutable_abstract_state(self._trajectory_index).set_value(hover)
        state.get_mutable_abstract_state(self._status_index).set_value(PlanStatus())

    def _update(self, context, state):
        request = self._request_port.Eval(context)
        status = context.get_abstract_state(self._status_index).get_value()
        trajectory = context.get_abstract_state(self._trajectory_index).get_value()
        t = context.get_time()
        engaged, since = engagement_of(self._engagement_port, context)
        x = self._vehicle_state_port.Eval(context)
        measured = bool(np.all(np.isfinite(x[0:3])) and np.isfinite(x[5]))
        seeded_for = context.get_discrete_state(self._seeded_for).get_value()[0]
        fresh = not engaged or since != seeded_for
        if (fresh or not np.all(np.isfinite(trajectory.value(trajectory.end_time())))) and measured:
            # Not ours to fly yet, just engaged, or no finite state at initialization: hover where
            # the vehicle is measured to be.
            trajectory = hover_trajectory(x[0:3], float(x[5]), t)
            state.get_mutable_abstract_state(self._trajectory_index).set_value(trajectory)
            if engaged:
                state.get_mutable_discrete_state(self._seeded_for).set_value([since])
        if not np.all(np.isfinite(trajectory.value(trajectory.end_time()))):
            return
        if request.request_id == NO_REQUEST or request.request_id == status.last_request_id:
            return
        if not engaged:
            ignored = _rejected(
                status.active_request_id, request, "not engaged: the vehicle is not ours to fly; ignored"
            )
            state.get_mutable_abstract_state(self._status_index).set_value(ignored)
            return
        new, new_status = replan(
            trajectory, t, request, self._config, self._latency, status.active_request_id
        )
        state.get_mutable_abstract_state(self._trajectory_index).set_value(new)
        state.get_mutable_abstract_state(self._status_index).set_value(new_status)
